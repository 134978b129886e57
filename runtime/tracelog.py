"""Writing and reading the firmware traces of a run directory (``trace/robot<K>.trace``).

The format is ``protocols.firmware_trace``. :class:`TraceWriter` is the
I/O around it: the firmware process (and the in-process runner) hands it
the core after each step; it appends that tick's records to the file with
one ``os.write`` on an ``O_APPEND`` descriptor (no user-space buffer), so
a firmware killed at any moment leaves every tick it completed in the
file, at worst followed by a partial record the reader drops.

Cost per tick: one ``struct.pack`` of 128 bytes, a comparison of the
neighbour states' stamps, one clock read and one ``write`` system call
(measured in the README, "Looking at a run").
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path

from firmware_py.firmware import FirmwareCore, FirmwareOutput
from protocols.firmware_trace import (
    FirmwareTrace,
    TickFlags,
    TraceError,
    decode_trace,
    encode_header,
    encode_neighbours,
    encode_published,
    encode_tick,
)
from protocols.neighbour import NeighbourState
from runtime.clock import wall_clock_ns

__all__ = ["TRACE_DIR", "TraceError", "TraceWriter", "read_trace", "read_traces", "trace_path"]

TRACE_DIR = "trace"
_NAN = math.nan
# The flags as plain ints: an IntFlag's "|" costs microseconds (enum machinery), an int's nanoseconds.
_ARMED, _HOLD = int(TickFlags.ARMED), int(TickFlags.HOLD)
_RIGHT_SATURATED, _LEFT_SATURATED = int(TickFlags.RIGHT_SATURATED), int(TickFlags.LEFT_SATURATED)
_NEIGHBOUR_LOST = int(TickFlags.NEIGHBOUR_LOST)


def trace_path(run_dir: Path, robot: int) -> Path:
    """Where robot ``robot``'s firmware writes its trace in ``run_dir``."""
    return Path(run_dir) / TRACE_DIR / f"robot{robot}.trace"


class TraceWriter:
    """Appends one robot's trace, a tick at a time (see the module docstring).

    Raises
    ------
    OSError
        If the file cannot be created (it is created anew: an earlier file is replaced).
    """

    def __init__(self, path: Path, robot: int, period_ns: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._robot = robot
        self._last_key: tuple[tuple[int, int], ...] | None = None
        os.write(self._fd, encode_header(robot, period_ns))

    def tick(self, core: FirmwareCore, tick: int, t_ns: int, out: FirmwareOutput,
             neighbours: Mapping[int, NeighbourState]) -> None:
        """Record the step the core just made at ``tick`` [sample time ``t_ns``, simulated] from
        ``neighbours`` (what it was handed), in one write."""
        if self._fd is None:
            return
        robot = self._robot  # a runner that hands the core its own state too (in-process): left out
        key = tuple([(j, s.stamp_ns) for j, s in neighbours.items() if j != robot])
        head = b""
        if key != self._last_key:
            self._last_key = key
            head = encode_neighbours(tick, [s for j, s in neighbours.items() if j != robot])
        own = core.own
        est, point = own.estimate, own.point
        errors = core.formation_errors()
        flags = ((_ARMED if core.armed else 0) | (_HOLD if core.hold else 0)
                 | (_RIGHT_SATURATED if out.right_saturated else 0) | (_LEFT_SATURATED if out.left_saturated else 0)
                 | (_NEIGHBOUR_LOST if core.lost_neighbours else 0))
        record = encode_tick(tick, t_ns, wall_clock_ns(), flags, (
            est.x_m, est.y_m, est.theta_rad, est.v_right_rad_s, est.v_left_rad_s,
            point.hx_m, point.hy_m, point.hvx_m_s, point.hvy_m_s,
            errors.get("e_l", _NAN), errors.get("e_phi", _NAN), out.right_v, out.left_v))
        os.write(self._fd, head + record)

    def published(self, tick: int, state: NeighbourState) -> None:
        """Record the state published after ``tick``."""
        if self._fd is not None:
            os.write(self._fd, encode_published(tick, state))

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def read_trace(path: Path) -> FirmwareTrace:
    """Read and decode one trace file.

    Raises
    ------
    OSError
        If it cannot be read.
    TraceError
        If it is not a trace (see ``protocols.firmware_trace.decode_trace``).
    """
    return decode_trace(Path(path).read_bytes())


def read_traces(run_dir: Path, robots: int) -> tuple[dict[int, FirmwareTrace], dict[Path, str]]:
    """Every firmware trace of robots ``0..robots-1`` that ``run_dir`` holds, by robot, and the files
    that are there but could not be used, each with why (unreadable, not a trace, another robot's).
    A robot without a file is in neither (its firmware never started, or another host ran it)."""
    found: dict[int, FirmwareTrace] = {}
    problems: dict[Path, str] = {}
    for k in range(robots):
        path = trace_path(run_dir, k)
        if not path.is_file():
            continue
        try:
            trace = read_trace(path)
        except (OSError, TraceError) as exc:
            problems[path] = f"cannot be read: {exc}"
            continue
        if trace.robot != k:
            problems[path] = f"the trace of robot {trace.robot}, not robot {k}"
            continue
        found[k] = trace
    return found, problems
