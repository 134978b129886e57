"""Timing statistics of the rig: latency and period-jitter samples, bounded memory.

Pure code: numpy only, no clock and no I/O. Callers measure with
:mod:`runtime.clock` and pass integer nanoseconds in; summaries are in
microseconds, ready for ``summary.json``.

- :class:`LatencyStats`: integer ns samples (encoder-to-voltage latency,
  wake-up lateness, ...) in a preallocated numpy buffer that grows up to a
  fixed capacity and then becomes a ring of the latest samples. Count, sum,
  minimum and maximum stay exact over every sample ever added; percentiles
  are over the retained samples (the latest ``capacity``).
- :class:`JitterRecorder`: per cycle of a periodic loop, the wake-up
  lateness (``wake - deadline``) and the absolute deviation of each wake-up
  interval from the period it should have lasted.
- :func:`period_jitter`: the signed interval deviations of a recorded
  sequence of wake-up times.
- :func:`machine_stalls`: the stretches of a real-time run in which no
  firmware recorded a tick at all, from every firmware's trace stamps.

>>> stats = LatencyStats(capacity=4)
>>> stats.extend([1_000, 2_000, 3_000, 4_000, 5_000])   # ns; the first falls out of the ring
>>> stats.summary()["count"], stats.summary()["max_us"], stats.summary()["p50_us"]
(5, 5.0, 3.5)
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

__all__ = ["DEFAULT_CAPACITY", "CpuSections", "JitterRecorder", "LatencyStats", "TimingError", "cpu_per_tick_us",
           "machine_stalls", "period_jitter"]

DEFAULT_CAPACITY = 1_000_000
"""Samples retained per recorder by default (8 MB of int64 when full)."""

_INITIAL_SIZE = 1024
_NS_PER_US = 1_000.0


class TimingError(ValueError):
    """Invalid argument to a timing helper (capacity, period, array shape)."""


class LatencyStats:
    """Integer nanosecond samples with bounded memory and a summary in microseconds.

    Parameters
    ----------
    capacity : int
        Most samples retained [1]; beyond it the oldest are overwritten (a
        ring). Memory is at most ``8 * capacity`` bytes; the buffer starts
        small and doubles up to ``capacity``.

    Attributes
    ----------
    count : int
        Samples ever added (exact, not bounded by ``capacity``).

    Raises
    ------
    TimingError
        If ``capacity`` is not a positive integer.
    """

    __slots__ = ("capacity", "count", "_buffer", "_sum_ns", "_min_ns", "_max_ns")

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity <= 0:
            raise TimingError(f"capacity must be a positive integer [samples], got {capacity!r}")
        self.capacity = capacity
        self.count = 0
        self._buffer = np.empty(min(capacity, _INITIAL_SIZE), dtype=np.int64)
        self._sum_ns = 0
        self._min_ns: int | None = None
        self._max_ns: int | None = None

    def add(self, sample_ns: int) -> None:
        """Record one sample [ns] (an integer, may be negative)."""
        sample_ns = int(sample_ns)
        index = self.count
        if index < self.capacity:
            if index == len(self._buffer):
                grown = np.empty(min(self.capacity, 2 * len(self._buffer)), dtype=np.int64)
                grown[:index] = self._buffer
                self._buffer = grown
            self._buffer[index] = sample_ns
        else:
            self._buffer[index % self.capacity] = sample_ns
        self.count = index + 1
        self._sum_ns += sample_ns
        if self._max_ns is None or sample_ns > self._max_ns:
            self._max_ns = sample_ns
        if self._min_ns is None or sample_ns < self._min_ns:
            self._min_ns = sample_ns

    def extend(self, samples_ns: Iterable[int]) -> None:
        """Record several samples [ns], in order."""
        for sample in samples_ns:
            self.add(sample)

    @property
    def retained(self) -> int:
        """Samples currently held (``min(count, capacity)``)."""
        return min(self.count, self.capacity)

    @property
    def max_ns(self) -> int | None:
        """Largest sample ever added [ns], None before the first."""
        return self._max_ns

    @property
    def min_ns(self) -> int | None:
        """Smallest sample ever added [ns], None before the first."""
        return self._min_ns

    def samples(self) -> np.ndarray:
        """Copy of the retained samples [ns], oldest first, shape ``(retained,)``, int64."""
        if self.count <= self.capacity:
            return self._buffer[: self.count].copy()
        split = self.count % self.capacity
        return np.concatenate((self._buffer[split:], self._buffer[:split]))

    def summary(self) -> dict[str, Any]:
        """``{count, mean_us, p50_us, p99_us, max_us}``; figures None when empty.

        ``count``, ``mean_us`` and ``max_us`` are exact over every sample;
        ``p50_us`` and ``p99_us`` are numpy's (linear) percentiles of the
        retained samples.
        """
        if self.count == 0:
            return {"count": 0, "mean_us": None, "p50_us": None, "p99_us": None, "max_us": None}
        retained = self._buffer[: self.retained]
        p50, p99 = np.percentile(retained, [50.0, 99.0])
        assert self._max_ns is not None
        return {
            "count": self.count,
            "mean_us": self._sum_ns / self.count / _NS_PER_US,
            "p50_us": float(p50) / _NS_PER_US,
            "p99_us": float(p99) / _NS_PER_US,
            "max_us": self._max_ns / _NS_PER_US,
        }


def period_jitter(
    wake_times_ns: Iterable[int] | np.ndarray,
    period_ns: int,
    cycle_indices: Iterable[int] | np.ndarray | None = None,
) -> np.ndarray:
    """Signed deviations of consecutive wake-up intervals from the period [ns].

    Parameters
    ----------
    wake_times_ns : array_like of int, shape (n,)
        Wake-up times of successive cycles [ns], any monotonic clock.
    period_ns : int
        Nominal period [ns], positive.
    cycle_indices : array_like of int, shape (n,), optional
        Cycle index of each wake-up; where cycles were skipped an interval
        should last ``(index difference) * period``. Default: consecutive.

    Returns
    -------
    numpy.ndarray of int64, shape (max(n - 1, 0),)
        ``diff(wake) - diff(index) * period``: positive when an interval was
        longer than it should have been.

    Raises
    ------
    TimingError
        If ``period_ns`` is not positive or the shapes differ.

    >>> period_jitter([0, 1_000, 2_100, 2_950], 1_000).tolist()
    [0, 100, -150]
    """
    if period_ns <= 0:
        raise TimingError(f"period_ns must be positive [ns], got {period_ns}")
    wake = np.asarray(wake_times_ns, dtype=np.int64)
    if wake.ndim != 1:
        raise TimingError(f"wake_times_ns must be one-dimensional, got shape {wake.shape}")
    if cycle_indices is None:
        return np.diff(wake) - np.int64(period_ns)
    index = np.asarray(cycle_indices, dtype=np.int64)
    if index.shape != wake.shape:
        raise TimingError(f"cycle_indices has shape {index.shape}, wake_times_ns {wake.shape}")
    return np.diff(wake) - np.diff(index) * np.int64(period_ns)


class JitterRecorder:
    """Wake-up lateness and period jitter of one periodic loop.

    Parameters
    ----------
    period_ns : int
        Nominal period of the loop [ns].
    capacity : int
        Samples retained per statistic (see :class:`LatencyStats`).

    Attributes
    ----------
    lateness : LatencyStats
        ``wake_ns - deadline_ns`` of every cycle [ns].
    period_jitter : LatencyStats
        ``|interval - (index difference) * period|`` between consecutive
        recorded wake-ups [ns] (one sample fewer than ``lateness``).
    """

    __slots__ = ("period_ns", "lateness", "period_jitter", "_last_index", "_last_wake_ns")

    def __init__(self, period_ns: int, capacity: int = DEFAULT_CAPACITY) -> None:
        if period_ns <= 0:
            raise TimingError(f"period_ns must be positive [ns], got {period_ns}")
        self.period_ns = period_ns
        self.lateness = LatencyStats(capacity)
        self.period_jitter = LatencyStats(capacity)
        self._last_index: int | None = None
        self._last_wake_ns = 0

    def record(self, cycle_index: int, deadline_ns: int, wake_ns: int) -> None:
        """Record the wake-up of cycle ``cycle_index`` (indices increase)."""
        self.lateness.add(wake_ns - deadline_ns)
        if self._last_index is not None:
            expected_ns = (cycle_index - self._last_index) * self.period_ns
            self.period_jitter.add(abs(wake_ns - self._last_wake_ns - expected_ns))
        self._last_index, self._last_wake_ns = cycle_index, wake_ns

    def summary(self) -> dict[str, Any]:
        """``{"lateness": {...}, "period_jitter": {...}}``, each as :meth:`LatencyStats.summary`."""
        return {"lateness": self.lateness.summary(), "period_jitter": self.period_jitter.summary()}


class CpuSections:
    """Where a loop's CPU time goes: ``clock`` (the thread's CPU time [ns], ``runtime.clock.thread_cpu_ns``)
    summed per named section.

    ``mark(name)`` charges the CPU time since the previous mark (or since
    construction, or :meth:`restart`) to ``name``; ``summary(cycles)`` gives
    each section's mean per cycle [us]. CPU time, not wall time: a section
    that waits for a core or sleeps is not charged for it. Each mark reads
    the clock once (the thread's CPU clock: a system call of about a
    microsecond).
    """

    __slots__ = ("totals_ns", "_clock", "_last")

    def __init__(self, names: Sequence[str], clock: Callable[[], int]) -> None:
        self.totals_ns = dict.fromkeys(names, 0)
        self._clock = clock
        self._last = clock()

    def restart(self) -> None:
        """Charge nothing for the time since the last mark (a wait that is not a section's)."""
        self._last = self._clock()

    def mark(self, name: str) -> int:
        """Charge the CPU time since the previous mark to ``name``; returns it [ns]."""
        now = self._clock()
        spent = now - self._last
        self.totals_ns[name] += spent
        self._last = now
        return spent

    def summary(self, cycles: int) -> dict[str, float]:
        """``{section: mean CPU per cycle [us]}`` over ``cycles`` (none: zeros)."""
        return {name: round(total / cycles / 1000, 2) if cycles else 0.0 for name, total in self.totals_ns.items()}


def cpu_per_tick_us(timing: dict[str, Any]) -> list[tuple[str, float]]:
    """``(process, CPU time per plant tick [us])`` of a rig run's processes, from the ``timing``
    section of ``summary.json`` (each process's ``cpu_s`` while the rig ran, all its threads):
    the CAN medium, the plant, every firmware, the launcher (its Zenoh and MAVLink routers).
    Processes without a figure are left out; empty for an in-process run."""
    plant = timing.get("plant") or {}
    ticks = plant.get("ticks")
    if not ticks:
        return []
    rows = [("CAN medium", (timing.get("medium") or {}).get("cpu_s")), ("plant", plant.get("cpu_s"))]
    rows += [(f"firmware robot {r['robot']}", r.get("cpu_s")) for r in timing.get("robots") or []]
    rows.append(("launcher (Zenoh + MAVLink routers)", (timing.get("launcher") or {}).get("cpu_s")))
    return [(label, cpu * 1e6 / ticks) for label, cpu in rows if cpu is not None]


def machine_stalls(wall_ns: Sequence[np.ndarray], t_ns: Sequence[np.ndarray], period_ns: int,
                   threshold_periods: float = 2.0, worst: int = 5, from_t_s: float = 0.1) -> dict[str, Any]:
    """Where a real-time run stalled as a whole: gaps in the union of every firmware's tick records.

    ``wall_ns[k]`` and ``t_ns[k]`` are robot k's trace records, the wall
    clock when recorded and the tick's sample time [ns]. In a run on time
    some firmware records a tick every fraction of a period (five robots:
    every 0.4 ms); a gap of more than ``threshold_periods`` periods in which
    none did means every firmware was held off at once (the machine, or a
    plant that sent nothing, since a firmware records nothing on stale
    feedback), not one firmware's own slowness. Gaps that follow a tick
    before ``from_t_s`` [s, sample time] are left out: at the start every
    firmware declares its Zenoh subscriptions after its first state, all
    at once (about 20 ms here), its own work rather than a stall.

    Returns ``{"threshold_us", "count", "longest_us", "total_us", "worst": [{"gap_us", "after_t_s"}]}``
    (``after_t_s``: the sample time of the last tick recorded before the gap;
    ``worst`` longest first).

    >>> r = machine_stalls([np.array([0, 1_000_000, 9_000_000])], [np.array([0, 2_000_000, 4_000_000])], 2_000_000,
    ...                    from_t_s=0.0)
    >>> r["count"], r["longest_us"], r["worst"][0]["after_t_s"]
    (1, 8000.0, 0.002)
    """
    walls = [np.asarray(w, dtype=np.int64) for w in wall_ns]
    times = [np.asarray(t, dtype=np.int64) for t in t_ns]
    threshold = threshold_periods * period_ns
    if not walls or sum(len(w) for w in walls) < 2:
        return {"threshold_us": threshold / _NS_PER_US, "count": 0, "longest_us": None, "total_us": 0.0, "worst": []}
    wall = np.concatenate(walls)
    sample = np.concatenate(times)
    order = np.argsort(wall, kind="stable")
    wall, sample = wall[order], sample[order]
    gaps = np.diff(wall)
    stalled = np.flatnonzero((gaps > threshold) & (sample[:-1] >= round(from_t_s * 1e9)))
    longest = stalled[np.argsort(-gaps[stalled], kind="stable")][:worst]
    return {"threshold_us": threshold / _NS_PER_US, "count": int(len(stalled)),
            "longest_us": float(gaps[stalled].max()) / _NS_PER_US if len(stalled) else None,
            "total_us": float(gaps[stalled].sum()) / _NS_PER_US,
            "worst": [{"gap_us": float(gaps[i]) / _NS_PER_US, "after_t_s": float(sample[i]) * 1e-9} for i in longest]}
