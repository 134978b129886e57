"""A one-line progress display for long runs (stderr, throttled to a few updates a second)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """``label  42%  25.2/60.0 s simulated  3.1x real time`` on one refreshed line.

    Silent when ``enabled`` is False (tests, Monte Carlo workers).
    """

    def __init__(self, label: str, total: float, unit: str = "s simulated", enabled: bool = True,
                 stream: TextIO | None = None, interval_s: float = 0.25) -> None:
        self._label, self._total, self._unit = label, total, unit
        self._enabled = enabled
        self._stream = stream or sys.stderr
        self._interval = interval_s
        self._start = time.monotonic()
        self._last = 0.0
        self._tty = self._enabled and self._stream.isatty()

    def update(self, done: float, detail: str = "") -> None:
        """Show ``done`` (and ``detail`` after the figures, e.g. each host's share of a fleet)."""
        if not self._enabled:
            return
        now = time.monotonic()
        if now - self._last < self._interval and done < self._total:
            return
        if not self._tty and now - self._last < max(self._interval, 5.0) and done < self._total:
            return  # into a log: a line every few seconds
        self._last = now
        elapsed = now - self._start
        pct = 100.0 * done / self._total if self._total else 100.0
        rate = f"  {done / elapsed:.1f}x real time" if self._unit == "s simulated" and elapsed > 0 else ""
        text = f"{self._label} {pct:5.1f}%  {done:.1f}/{self._total:.1f} {self._unit}{rate}"
        if detail:
            text += f"  {detail}"
        self._stream.write(("\r" + text) if self._tty else (text + "\n"))
        self._stream.flush()

    def close(self) -> None:
        if self._enabled and self._tty:
            self._stream.write("\n")
            self._stream.flush()
