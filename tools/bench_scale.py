"""Benchmark: does a firmware's neighbour traffic grow with its neighbours or with the fleet?

    python -m tools.bench_scale [--fleets 4,8,16] [--seconds 4] [--spacing 1.8]

For each fleet size N this process hosts the router (as the launcher does)
and starts N robot processes, each with a :class:`NeighbourLink` on its own
client session, standing in a chain ``--spacing`` metres apart (cells of
``L_max`` = 2 m, as in the rig). Each publishes a state at the rig's
exchange rate (50 Hz, wall clock) for ``--seconds``, twice: first watching
the whole fleet (as a firmware does at the start), then with the spatial
subscriptions a firmware uses after the start (the 5x5 cells around its
own and its chain neighbours as partners). It prints, per fleet size and
mode, the states received per robot and exchange and the CPU time per robot
and exchange (the link, its session's threads and the unpacking; no law).
Fleet-wide both grow with N; spatially they should stay flat once the chain
is longer than the watched area. A row where the fleet-wide count falls short
of N - 1 is flagged: the machine could not keep up (on 2 cores, 32 robot
processes at 50 Hz are too many) and the row measures the overload.
"""

from __future__ import annotations

import argparse
import os
import select
import statistics
import subprocess
import sys
import time

from firmware_py.neighbour_link import NeighbourLink, wait_ready
from protocols.neighbour import NeighbourState, cells_around
from runtime.zenoh_setup import ZenohRouter, open_client
from tools.children import end_children, process_cpu_s, start_robot_processes

CELL_M = 2.0
EXCHANGE_S = 0.02  # 50 Hz, the rig's default exchange rate
SETTLE_S = 0.5  # after narrowing, before counting
CHILD_TIMEOUT_S = 300.0


def _state(robot_id: int, tick: int, spacing_m: float) -> NeighbourState:
    y = -spacing_m * robot_id + 0.05
    return NeighbourState(robot_id, tick, tick * 20_000_000, 0.5, y, 1.5708, 0.5, y, 0.0, 0.0, 0.0, 0.0, 0.0)


def _publish_for(link: NeighbourLink, robot_id: int, spacing_m: float, seconds: float, tick: int) -> tuple[int, int]:
    """Publish on absolute 50 Hz deadlines for ``seconds``, draining the link; (exchanges, states received)."""
    start, received, k = time.monotonic(), 0, 0
    while time.monotonic() < start + seconds:
        link.publish(_state(robot_id, tick + k, spacing_m))
        k += 1
        deadline = start + k * EXCHANGE_S
        while (remaining := deadline - time.monotonic()) > 0:
            received += len(link.wait(remaining))
    return k, received


def _robot(port: int, robot_id: int, robots: int, seconds: float, spacing_m: float) -> None:
    with open_client(port) as session, NeighbourLink(session, robot_id, reliable=False, cell_size_m=CELL_M) as link:
        link.announce_ready(range(robots), 30.0)
        results = []
        for spatial in (False, True):
            if spatial:
                assert link.cell is not None
                partners = [j for j in (robot_id - 1, robot_id + 1) if 0 <= j < robots]
                link.watch_area(cells_around(link.cell, 2), partners)
                _publish_for(link, robot_id, spacing_m, SETTLE_S, 10_000)
            cpu0 = process_cpu_s()
            exchanges, received = _publish_for(link, robot_id, spacing_m, seconds, 20_000 if spatial else 0)
            results.append((received / exchanges, (process_cpu_s() - cpu0) / exchanges))
        (fleet_rx, fleet_cpu), (spatial_rx, spatial_cpu) = results
        print(f"result {fleet_rx:.3f} {fleet_cpu:.9f} {spatial_rx:.3f} {spatial_cpu:.9f}", flush=True)
        sys.stdin.read()  # linger until the parent is done, so nobody loses a state to a closed session


def _run_fleet(robots: int, seconds: float, spacing_m: float) -> list[tuple[float, float, float, float]]:
    procs: list[subprocess.Popen[str]] = []
    with ZenohRouter() as router:
        try:
            procs += start_robot_processes("tools.bench_scale", robots, router.port,
                                           ["--seconds", str(seconds), "--spacing", str(spacing_m)])
            wait_ready(router.session, range(robots), 120.0)
            results = []
            deadline = time.monotonic() + CHILD_TIMEOUT_S
            for proc in procs:
                assert proc.stdout is not None
                ready = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))[0]
                line = proc.stdout.readline().split() if ready else []
                if not line or line[0] != "result":
                    raise RuntimeError(f"robot process {proc.pid} failed or timed out (exit {proc.poll()})")
                fleet_rx, fleet_cpu, spatial_rx, spatial_cpu = map(float, line[1:])
                results.append((fleet_rx, fleet_cpu, spatial_rx, spatial_cpu))
            for proc in procs:
                assert proc.stdin is not None
                proc.stdin.close()
            for proc in procs:
                proc.wait(30.0)
        finally:
            end_children(procs)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench_scale", description=__doc__.split("\n")[0])
    parser.add_argument("--fleets", default="4,8,16", help="fleet sizes, comma-separated (default 4,8,16)")
    parser.add_argument("--seconds", type=float, default=4.0, help="counting time per mode [s] (default 4)")
    parser.add_argument("--spacing", type=float, default=1.8, help="chain spacing [m] (default 1.8)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--robot-id", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--robots", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        _robot(args.port, args.robot_id, args.robots, args.seconds, args.spacing)
        return 0
    try:
        fleets = [int(n) for n in args.fleets.split(",")]
    except ValueError:
        parser.error(f"--fleets must be comma-separated integers, got {args.fleets!r}")
    if any(n < 2 or n > 256 for n in fleets) or not args.seconds > 0 or not args.spacing > 0:
        parser.error("fleet sizes must be in 2..256, --seconds and --spacing positive")
    print(f"chain {args.spacing} m apart, cells of {CELL_M} m, states at {1 / EXCHANGE_S:.0f} Hz, "
          f"{args.seconds} s per mode, {os.cpu_count()} CPUs")
    print(f"{'robots':>6}  {'received per exchange (fleet-wide / spatial)':>46}  "
          f"{'CPU per exchange [us] (fleet-wide / spatial)':>46}")
    for robots in fleets:
        rows = _run_fleet(robots, args.seconds, args.spacing)
        fleet_rx = statistics.mean(r[0] for r in rows)
        spatial_rx = statistics.mean(r[2] for r in rows)
        fleet_cpu = statistics.mean(r[1] for r in rows) * 1e6
        spatial_cpu = statistics.mean(r[3] for r in rows) * 1e6
        worst_spatial = max(r[2] for r in rows)
        # Fleet-wide, every robot should get N - 1 states per exchange; fewer means the machine
        # could not keep up (publishers drop under load, as in real time) and the row is not a measure.
        overloaded = "  OVERLOADED: states dropped" if fleet_rx < 0.95 * (robots - 1) else ""
        print(f"{robots:>6}  {fleet_rx:>21.2f} / {spatial_rx:5.2f} (worst robot {worst_spatial:4.2f})  "
              f"{fleet_cpu:>28.0f} / {spatial_cpu:5.0f}{overloaded}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
