"""Benchmark the lockstep neighbour exchange over Zenoh: the rig's Zenoh floor.

    python -m tools.bench_zenoh [--robots 5] [--ticks 2000] [--warmup 100] [--mode link|raw]

This process hosts the router (as the launcher does) on a free loopback port;
one client process per robot (started with ``subprocess``: Zenoh does not
survive ``fork``) publishes its 96-byte state every tick and waits until it
holds every other robot's state for that tick, then goes on to the next.
No CAN, no control maths, no physics.

``--mode link`` (default) goes through :class:`firmware_py.neighbour_link.NeighbourLink`
(pack, BLOCK publisher, callback queue, unpack, bounded ``wait``): what a
firmware gets. ``--mode raw`` uses zenoh directly with a blocking ``recv()``
and no codec: the floor of Zenoh itself.

Prints ticks/s (slowest robot, timed after the warm-up), wall ticks/s over
the whole run, and CPU per tick of the robots and of the router.
"""

from __future__ import annotations

import argparse
import collections
import os
import select
import statistics
import subprocess
import sys
import time

import zenoh

from firmware_py.neighbour_link import NeighbourLink, announce_ready, wait_ready
from protocols.neighbour import NeighbourState, liveliness_key, pack_state, state_key, state_key_all
from runtime.zenoh_setup import ZenohRouter, open_client
from tools.children import end_children, process_cpu_s, start_robot_processes

WAIT_S = 10.0
CHILD_TIMEOUT_S = 300.0


def _state(robot_id: int, tick: int) -> NeighbourState:
    return NeighbourState(robot_id, tick, tick * 2_000_000, 1.0, 2.0, 0.1, 1.1, 2.0, 0.3, 0.0, 0.0, 0.0, 0.0)


def _report_and_linger(rate: float, cpu_per_tick_s: float) -> None:
    """Print the result, then keep the session open until the parent closes our stdin.

    Closing at once could discard a last state another robot still waits for.
    """
    print(f"result {rate:.3f} {cpu_per_tick_s:.9f}", flush=True)
    sys.stdin.read()


def _robot_link(port: int, robot_id: int, robots: int, ticks: int, warmup: int) -> None:
    with open_client(port) as session, NeighbourLink(session, robot_id, reliable=True) as link:
        link.announce_ready(range(robots), WAIT_S)
        held: collections.Counter[int] = collections.Counter()
        start_s = cpu0_s = 0.0
        for tick in range(warmup + ticks):
            if tick == warmup:
                start_s, cpu0_s = time.perf_counter(), process_cpu_s()
            link.publish(_state(robot_id, tick))
            while held[tick] < robots - 1:
                states = link.wait(WAIT_S)
                if not states:
                    raise TimeoutError(f"robot {robot_id}: tick {tick} incomplete after {WAIT_S} s")
                held.update(s.tick for s in states)
            del held[tick]
        _report_and_linger(ticks / (time.perf_counter() - start_s), (process_cpu_s() - cpu0_s) / ticks)


def _robot_raw(port: int, robot_id: int, robots: int, ticks: int, warmup: int) -> None:
    own = state_key(robot_id, (0, 0))  # one cell: every robot here is everyone's neighbour
    with open_client(port) as session:
        publisher = session.declare_publisher(own, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        subscriber = session.declare_subscriber(state_key_all(), zenoh.handlers.FifoChannel(4096))
        # the rig's barrier; no NeighbourLink here: its undrained channel would fill and stall the session
        alive = session.liveliness().declare_token(liveliness_key(robot_id))
        ready = announce_ready(session, robot_id, fleet=range(robots), timeout_s=WAIT_S)
        payload = bytearray(pack_state(_state(robot_id, 0)))
        held: collections.Counter[int] = collections.Counter()
        start_s = cpu0_s = 0.0
        for tick in range(warmup + ticks):
            if tick == warmup:
                start_s, cpu0_s = time.perf_counter(), process_cpu_s()
            payload[4:8] = tick.to_bytes(4, "little")
            publisher.put(bytes(payload))
            while held[tick] < robots - 1:
                sample = subscriber.recv()
                if str(sample.key_expr) != own:
                    held[int.from_bytes(sample.payload.to_bytes()[4:8], "little")] += 1
            del held[tick]
        _report_and_linger(ticks / (time.perf_counter() - start_s), (process_cpu_s() - cpu0_s) / ticks)
        for entity in (ready, alive, subscriber, publisher):
            entity.undeclare()


def _run(robots: int, ticks: int, warmup: int, mode: str) -> int:
    procs: list[subprocess.Popen[str]] = []
    with ZenohRouter() as router:
        try:
            procs += start_robot_processes("tools.bench_zenoh", robots, router.port,
                                           ["--ticks", str(ticks), "--warmup", str(warmup), "--mode", mode])
            wait_ready(router.session, range(robots), 60.0)
            start_s, cpu0_s = time.perf_counter(), process_cpu_s()
            results = []
            deadline_s = start_s + CHILD_TIMEOUT_S
            for proc in procs:
                assert proc.stdout is not None
                line: list[str] = []
                if select.select([proc.stdout], [], [], max(0.0, deadline_s - time.perf_counter()))[0]:
                    line = proc.stdout.readline().split()  # the one line a robot writes when through
                if not line or line[0] != "result":
                    print(f"robot process {proc.pid} failed or timed out (exit {proc.poll()})", file=sys.stderr)
                    return 1
                results.append((float(line[1]), float(line[2])))
            wall_s, router_cpu_s = time.perf_counter() - start_s, process_cpu_s() - cpu0_s
            for proc in procs:
                assert proc.stdin is not None
                proc.stdin.close()
            codes = [proc.wait(CHILD_TIMEOUT_S) for proc in procs]
        finally:
            end_children(procs)
    rates = [rate for rate, _ in results]
    cpu_us = [cpu * 1e6 for _, cpu in results]
    print(f"zenoh lockstep exchange, mode {mode}: {robots} robot processes, one router in this process, "
          f"{ticks} timed ticks after {warmup}, {os.cpu_count()} CPUs")
    print(f"  ticks/s (slowest robot, timed ticks): {min(rates):.0f}  "
          f"(median {statistics.median(rates):.0f}, fastest {max(rates):.0f})")
    print(f"  ticks/s (wall, all {warmup + ticks} ticks from the barrier): {(warmup + ticks) / wall_s:.0f}")
    print(f"  CPU per tick: robots {statistics.mean(cpu_us):.0f} us each (sum {sum(cpu_us):.0f} us); "
          f"router {router_cpu_s / (warmup + ticks) * 1e6:.0f} us")
    return 0 if codes == [0] * robots else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench_zenoh", description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, default=5, help="robot processes (default 5)")
    parser.add_argument("--ticks", type=int, default=2000, help="timed ticks (default 2000)")
    parser.add_argument("--warmup", type=int, default=100, help="untimed ticks first (default 100)")
    parser.add_argument("--mode", choices=("link", "raw"), default="link")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--robot-id", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.robots < 2 or args.ticks < 1 or args.warmup < 0:
        parser.error("need --robots >= 2, --ticks >= 1, --warmup >= 0")
    if args.child:
        robot = _robot_raw if args.mode == "raw" else _robot_link
        robot(args.port, args.robot_id, args.robots, args.ticks, args.warmup)
        return 0
    return _run(args.robots, args.ticks, args.warmup, args.mode)


if __name__ == "__main__":
    sys.exit(main())
