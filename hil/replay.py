"""Play a run's candump logs back onto CAN buses, at the pace they were recorded.

    python -m hil.replay RUN_DIR --can medium|socketcan [--speed 1.0] [--bus vcanK ...]
        [--can-port PORT] [--host 127.0.0.1] [--wait S] [--quiet]

Each ``RUN_DIR/can/BUS.log`` (or only the ``--bus`` ones) is read with
python-can's ``LogReader``; the frames of all the buses are merged by
timestamp and paced by python-can's ``MessageSync`` (absolute deadlines from
the start of playback, so no drift; frames that share a timestamp, a
tick's burst, go out back to back), each sent on a stock python-can bus
of its own channel's name:

- ``--can socketcan``: the kernel's interfaces of those names (``vcan0``,
  ...; see the README for creating them); a missing one is an error;
- ``--can medium``: the userspace medium (:mod:`hil.vcan_medium`), through
  python-can's ``socketcand`` client as the rig's processes use it
  (:class:`runtime.canbus.BusConfig`): a running one at ``--host``/``--can-port``,
  or, without ``--can-port``, one started here for the replay (its port is
  printed; ``--wait`` seconds, default 3, leave time to attach listeners).

``--speed`` scales the pace (2: twice as fast); ``MessageSync`` also skips
any silence longer than 60 s. The timestamps are the recorded ones: in the
rig, the wall clock at which the medium (or the kernel recorder) received
each frame, so a lockstep run replays at the pace the rig ran, not at
simulated time. Progress goes to stderr once a second.

Exit status: 0 played; 2 bad input (no run directory, no logs, a ``--bus``
without a log, a missing SocketCAN interface, a medium that cannot be
reached, a bad option), one line naming it; 128 + the signal when stopped
(SIGINT, SIGTERM, SIGHUP).
"""

from __future__ import annotations

import argparse
import heapq
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import can

from hil.vcan_medium import NonLoopbackHostError, check_loopback_host
from runtime.canbus import BusConfig, BusConfigError, open_bus, vcan_available
from runtime.lifeline import Interrupted, Lifeline, interrupt_on_signals

__all__ = ["ReplayError", "ReplayStats", "bus_configs", "find_logs", "main", "paced", "replay"]

MEDIUM_START_TIMEOUT_S = 30.0
PROGRESS_PERIOD_S = 1.0
DEFAULT_WAIT_S = 3.0


class ReplayError(ValueError):
    """The replay cannot run as asked (a run directory, a bus, a medium); the message names it."""


@dataclass(frozen=True)
class ReplayStats:
    """What a replay sent: frames per channel, the recorded span and the wall time it took [s]."""

    frames: dict[str, int]
    recorded_span_s: float
    wall_s: float


def find_logs(run_dir: Path, buses: Sequence[str] | None = None) -> dict[str, Path]:
    """The candump logs to play: ``{bus: path}`` for ``run_dir/can/BUS.log``, all or ``buses``.

    Raises
    ------
    ReplayError
        If ``run_dir`` or its ``can/`` is missing, it holds no log, or a bus of ``buses`` has none.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReplayError(f"{run_dir}: no such run directory")
    can_dir = run_dir / "can"
    logs = {path.stem: path for path in sorted(can_dir.glob("*.log"))} if can_dir.is_dir() else {}
    if not logs:
        raise ReplayError(f"{run_dir}: no candump logs in {can_dir} (an in-process run has none: replay a rig run)")
    if not buses:
        return logs
    unknown = [bus for bus in buses if bus not in logs]
    if unknown:
        raise ReplayError(f"--bus {unknown[0]}: no log {can_dir / (unknown[0] + '.log')} "
                          f"(the run has {', '.join(logs)})")
    return {bus: logs[bus] for bus in dict.fromkeys(buses)}


def bus_configs(channels: Iterable[str], can_kind: str, host: str = "127.0.0.1",
                port: int | None = None) -> dict[str, BusConfig]:
    """One bus configuration per channel: SocketCAN of that name, or the medium at ``host:port``.

    Raises
    ------
    ReplayError
        For ``socketcan``, if the kernel has no such interface; for a bad channel name or port; an
        unknown ``can_kind``.
    """
    configs = {}
    for channel in channels:
        try:
            if can_kind == "socketcan":
                if not vcan_available(channel):
                    raise ReplayError(f"--can socketcan: the kernel has no SocketCAN interface {channel} "
                                      "(see the README for creating vcan interfaces; --can medium works without)")
                configs[channel] = BusConfig("socketcan", channel)
            elif can_kind == "medium":
                configs[channel] = BusConfig("socketcand", channel, host=host, port=port)
            else:
                raise ReplayError(f"--can must be medium or socketcan, got {can_kind!r}")
        except BusConfigError as exc:
            raise ReplayError(f"bus {channel}: {exc}") from None
    return configs


def _read(bus: str, path: Path) -> Iterator[can.Message]:
    """The frames of one log, in file order, each with ``channel`` set to its bus."""
    try:
        with can.LogReader(path) as reader:
            for message in reader:
                message.channel = bus
                yield message
    except (ValueError, IndexError) as exc:
        raise ReplayError(f"{path}: not a candump log ({exc})") from None


def paced(logs: dict[str, Path], speed: float = 1.0) -> Iterator[can.Message]:
    """Every frame of ``logs`` merged by timestamp, timestamps divided by ``speed``, paced by ``MessageSync``.

    Yields each frame when it is due (absolute deadlines from the first frame).

    Raises
    ------
    ValueError
        If ``speed`` is not positive.
    ReplayError
        If a log cannot be parsed.
    """
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    merged = heapq.merge(*(_read(bus, path) for bus, path in logs.items()), key=lambda m: m.timestamp)

    def scaled() -> Iterator[can.Message]:
        for message in merged:
            message.timestamp /= speed  # MessageSync paces on the differences only
            yield message

    yield from can.MessageSync(scaled())


class _Progress:
    """One stderr line a second: frames sent and the recorded time reached."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.next = time.monotonic() + PROGRESS_PERIOD_S

    def tick(self, frames: int, recorded_s: float) -> None:
        now = time.monotonic()
        if self.enabled and now >= self.next:
            self.next = now + PROGRESS_PERIOD_S
            print(f"replay: {frames} frames, {recorded_s:.1f} s of the recording", file=sys.stderr, flush=True)


def replay(logs: dict[str, Path], configs: dict[str, BusConfig], *, speed: float = 1.0,
           progress: bool = False) -> ReplayStats:
    """Play ``logs`` (bus -> candump log) onto the buses ``configs`` describes; every bus is shut down after.

    Raises
    ------
    ReplayError
        If a bus cannot be opened (no medium at the address, no interface) or a log cannot be parsed.
    """
    buses: dict[str, can.BusABC] = {}
    try:
        for channel, config in configs.items():
            try:
                buses[channel] = open_bus(config)
            except (can.CanError, OSError) as exc:
                where = f"{config.host}:{config.port}" if config.interface == "socketcand" else config.channel
                raise ReplayError(f"cannot open {config.interface} bus {channel} ({where}): {exc}") from None
        counts = dict.fromkeys(logs, 0)
        meter = _Progress(progress)
        start = time.monotonic()
        first = last = None
        sent = 0
        for message in paced(logs, speed):
            bus_name = str(message.channel)
            buses[bus_name].send(message)
            counts[bus_name] += 1
            sent += 1
            first = message.timestamp if first is None else first
            last = message.timestamp
            if sent % 256 == 0:
                meter.tick(sent, (last - first) * speed)
        span = 0.0 if first is None or last is None else (last - first) * speed
        return ReplayStats(counts, span, time.monotonic() - start)
    finally:
        for bus in buses.values():
            bus.shutdown()


class _StartedMedium:
    """A ``python -m hil.vcan_medium`` process for the replay (stopped by pid; it follows our lifeline)."""

    def __init__(self) -> None:
        self._lifeline = Lifeline()
        self._ready_dir = tempfile.TemporaryDirectory(prefix="replay-medium-")
        ready = Path(self._ready_dir.name) / "port"
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "hil.vcan_medium", "--host", "127.0.0.1", "--port", "0",
             "--ready-file", str(ready)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            start_new_session=True, env={**os.environ, **self._lifeline.env()}, pass_fds=(self._lifeline.read_fd,))
        try:
            deadline = time.monotonic() + MEDIUM_START_TIMEOUT_S
            while not (ready.exists() and ready.read_text().strip()):
                if self.popen.poll() is not None:
                    raise ReplayError(f"the CAN medium exited at start (code {self.popen.returncode})")
                if time.monotonic() > deadline:
                    raise ReplayError(f"the CAN medium did not start within {MEDIUM_START_TIMEOUT_S:g} s")
                time.sleep(0.02)
            self.port = int(ready.read_text().strip())
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._lifeline.close()
        self._ready_dir.cleanup()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hil.replay",
                                     description="Play a run's candump logs back onto CAN buses in real time.")
    parser.add_argument("run_dir", type=Path, help="a rig run directory (with can/*.log)")
    parser.add_argument("--can", required=True, choices=("medium", "socketcan"),
                        help="the userspace medium (socketcand protocol) or kernel SocketCAN interfaces")
    parser.add_argument("--speed", type=float, default=1.0, help="pace factor (default 1: as recorded)")
    parser.add_argument("--bus", action="append", metavar="vcanK", help="replay only this bus (repeatable)")
    parser.add_argument("--can-port", type=int, help="a running medium's TCP port (default: start one here)")
    parser.add_argument("--host", default="127.0.0.1", help="the medium's loopback address (default 127.0.0.1)")
    parser.add_argument("--wait", type=float, help="seconds to wait before playing (default 3 with a medium "
                                                   "started here, else 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the replay; return the exit status (0, 2 bad input, 128 + signal when stopped)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if not args.speed > 0:
        parser.error(f"--speed must be > 0, got {args.speed}")
    if args.wait is not None and args.wait < 0:
        parser.error(f"--wait must be >= 0 s, got {args.wait}")
    if args.can_port is not None and args.can != "medium":
        parser.error("--can-port needs --can medium")
    if args.can == "medium":
        try:
            args.host = check_loopback_host(args.host)
        except NonLoopbackHostError as exc:
            parser.error(str(exc))
    medium: _StartedMedium | None = None
    try:
        with interrupt_on_signals():
            try:
                logs = find_logs(args.run_dir, args.bus)
                port = args.can_port
                if args.can == "medium" and port is None:
                    bus_configs(logs, "medium", args.host, 1)  # channel names checked before starting anything
                    medium = _StartedMedium()
                    port = medium.port
                    print(f"replay: CAN medium listening on 127.0.0.1:{port} (channels {', '.join(logs)})",
                          file=sys.stderr, flush=True)
                configs = bus_configs(logs, args.can, args.host, port)
                wait = args.wait if args.wait is not None else (DEFAULT_WAIT_S if medium is not None else 0.0)
                if wait:
                    time.sleep(wait)
                stats = replay(logs, configs, speed=args.speed, progress=not args.quiet)
            except ReplayError as exc:
                print(f"replay: {exc}", file=sys.stderr)
                return 2
            finally:
                if medium is not None:
                    medium.stop()
    except Interrupted as exc:
        print(f"replay: stopped by {exc.name}", file=sys.stderr)
        return exc.exit_status
    if not args.quiet:
        print(f"replay: sent {sum(stats.frames.values())} frames on {len(stats.frames)} buses, "
              f"{stats.recorded_span_s:.2f} s recorded in {stats.wall_s:.2f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
