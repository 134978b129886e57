"""Benchmark the userspace vcan medium with stock python-can socketcand clients.

    python -m tools.bench_vcan [--pings 3000] [--burst 20000] [--robots 5] [--ticks 2000]

Starts ``python -m hil.vcan_medium`` on an ephemeral loopback port and prints

- one-way latency, ``A.send()`` to ``B.recv()`` returning, two clients in
  this process, one frame in flight at a time (percentiles);
- sustained one-way throughput of a burst sent from its own process;
- the lockstep CAN path of the rig: one "plant" client per robot bus in this
  process and one "firmware" process per robot; per tick the plant sends
  two feedback frames and SYNC on every bus and waits for every robot's
  voltage frame (4 frames per robot per tick, no physics, no Zenoh);

each with the medium's CPU time per frame (from /proc, Linux only).
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import re
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator

import can

from hil.vcan_medium import READY_PREFIX
from runtime.canbus import BusConfig, open_bus, quiet_socketcand_client_logs

SYNC_ID, FEEDBACK_IDS, VOLTAGE_ID, HELLO_ID, STOP_ID = 0x080, (0x200, 0x201), 0x100, 0x7F0, 0x7FF


def _config(port: int, channel: str) -> BusConfig:
    return BusConfig("socketcand", channel, host="127.0.0.1", port=port)


def _cpu_s(pid: int) -> tuple[float, float]:
    """(user, system) CPU time of ``pid`` [s], NaN where /proc is unavailable."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        tick = os.sysconf("SC_CLK_TCK")
        return int(fields[11]) / tick, int(fields[12]) / tick
    except (OSError, ValueError, IndexError):
        return float("nan"), float("nan")


def _cpu_per_frame(before: tuple[float, float], after: tuple[float, float], frames: int) -> str:
    user, system = ((b - a) / frames * 1e6 for a, b in zip(before, after, strict=True))
    return f"medium CPU {user + system:.1f} us/frame ({user:.1f} user + {system:.1f} system)"


def _percentile(sorted_values: list[float], q: float) -> float:
    return sorted_values[min(len(sorted_values) - 1, round(q * (len(sorted_values) - 1)))]


def _recv(bus: can.BusABC, timeout_s: float = 5.0) -> can.Message:
    message = bus.recv(timeout_s)
    if message is None:
        raise TimeoutError(f"no frame on {bus.channel_info} within {timeout_s} s")
    return message


def _blast(port: int, channel: str, count: int) -> None:
    """Child process: send ``count`` frames as fast as the client can."""
    quiet_socketcand_client_logs()
    with open_bus(_config(port, channel)) as bus:
        for i in range(count):
            bus.send(can.Message(arbitration_id=0x300, data=i.to_bytes(4, "big") + bytes(4),
                                 is_extended_id=False))
        _recv(bus, 60.0)  # wait for the receiver's "done" before closing


def _firmware(port: int, channel: str) -> None:
    """Child process: on each SYNC, answer one voltage frame; stop on STOP."""
    quiet_socketcand_client_logs()
    with open_bus(_config(port, channel)) as bus:
        bus.send(can.Message(arbitration_id=HELLO_ID, is_extended_id=False))
        while True:
            message = _recv(bus, 60.0)
            if message.arbitration_id == SYNC_ID:
                bus.send(can.Message(arbitration_id=VOLTAGE_ID, data=message.data[:4] + bytes(4),
                                     is_extended_id=False))
            elif message.arbitration_id == STOP_ID:
                return


def bench_latency(port: int, pings: int) -> list[float]:
    """One-way latencies [us] of ``pings`` frames, one in flight at a time."""
    with open_bus(_config(port, "vcan0")) as a, open_bus(_config(port, "vcan0")) as b:
        latencies = []
        for i in range(pings + 200):  # the first 200 warm up
            message = can.Message(arbitration_id=0x123, data=i.to_bytes(4, "big"), is_extended_id=False)
            t0 = time.perf_counter_ns()
            a.send(message)
            _recv(b)
            if i >= 200:
                latencies.append((time.perf_counter_ns() - t0) / 1000)
    return sorted(latencies)


def bench_burst(port: int, count: int, ctx: multiprocessing.context.SpawnContext) -> float:
    """Frames per second received from a sender in its own process."""
    with open_bus(_config(port, "vcan1")) as rx:
        sender = ctx.Process(target=_blast, args=(port, "vcan1", count))
        sender.start()
        try:
            first = _recv(rx, 30.0)
            t_first = time.perf_counter()
            expected = int.from_bytes(first.data[:4], "big") + 1
            for _ in range(count - 1):
                got = int.from_bytes(_recv(rx).data[:4], "big")
                if got != expected:
                    raise RuntimeError(f"frame {expected} lost or reordered (got {got})")
                expected += 1
            elapsed = time.perf_counter() - t_first
            rx.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
        finally:
            sender.join(30.0)
            if sender.is_alive():
                sender.kill()
                sender.join()
    return (count - 1) / elapsed


def bench_lockstep(port: int, robots: int, ticks: int, ctx: multiprocessing.context.SpawnContext) -> float:
    """Lockstep ticks per second over ``robots`` buses."""
    channels = [f"vcan{10 + k}" for k in range(robots)]
    plant = [open_bus(_config(port, ch)) for ch in channels]
    firmware = [ctx.Process(target=_firmware, args=(port, ch)) for ch in channels]
    try:
        for process in firmware:
            process.start()
        for bus in plant:  # start-up barrier: every firmware is in raw mode
            deadline = time.monotonic() + 60.0
            while (message := bus.recv(0.5)) is None or message.arbitration_id != HELLO_ID:
                if time.monotonic() > deadline or any(p.exitcode is not None for p in firmware):
                    raise RuntimeError("a firmware process did not come up")
        t0 = time.perf_counter()
        for tick in range(ticks):
            stamp = tick.to_bytes(4, "big")
            for bus in plant:
                for feedback_id in FEEDBACK_IDS:
                    bus.send(can.Message(arbitration_id=feedback_id, data=stamp + bytes(4),
                                         is_extended_id=False))
                bus.send(can.Message(arbitration_id=SYNC_ID, data=stamp + bytes(4), is_extended_id=False))
            for bus in plant:
                reply = _recv(bus)
                if reply.arbitration_id != VOLTAGE_ID or reply.data[:4] != stamp:
                    raise RuntimeError(f"tick {tick}: unexpected {reply}")
        elapsed = time.perf_counter() - t0
        for bus in plant:
            bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
    finally:
        for process in firmware:
            process.join(30.0)
            if process.is_alive():
                process.kill()
                process.join()
        for bus in plant:
            bus.shutdown()
    return ticks / elapsed


@contextlib.contextmanager
def running_medium() -> Iterator[tuple[subprocess.Popen[str], int]]:
    """A ``python -m hil.vcan_medium`` on an ephemeral loopback port, stopped (by its pid) on exit."""
    medium = subprocess.Popen([sys.executable, "-m", "hil.vcan_medium", "--port", "0"],
                              stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    try:
        line = medium.stdout.readline() if medium.stdout else ""
        match = re.fullmatch(rf"{READY_PREFIX} port=(\d+)\n", line)
        if not match:
            raise RuntimeError(f"the medium did not start: {line!r}")
        yield medium, int(match.group(1))
    finally:
        if medium.poll() is None:
            medium.send_signal(signal.SIGTERM)
        try:
            medium.wait(10)
        except subprocess.TimeoutExpired:
            medium.kill()
            medium.wait()
        if medium.stdout:
            medium.stdout.close()


def lockstep_can_floor(ticks: int, robots: int) -> float:
    """Ticks per second of the rig's lockstep CAN path alone (see :func:`bench_lockstep`)."""
    quiet_socketcand_client_logs()
    with running_medium() as (_medium, port):
        return bench_lockstep(port, robots, ticks, multiprocessing.get_context("spawn"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench_vcan", description=__doc__.split("\n")[0])
    parser.add_argument("--pings", type=int, default=3000, help="latency samples")
    parser.add_argument("--burst", type=int, default=20000, help="frames in the throughput burst")
    parser.add_argument("--robots", type=int, default=5, help="buses in the lockstep test")
    parser.add_argument("--ticks", type=int, default=2000, help="lockstep ticks")
    args = parser.parse_args(argv)
    quiet_socketcand_client_logs()
    ctx = multiprocessing.get_context("spawn")
    with running_medium() as (medium, port):
        print(f"vcan medium pid {medium.pid} on 127.0.0.1:{port}; python-can {can.__version__}, "
              f"{os.cpu_count()} CPUs")

        cpu0 = _cpu_s(medium.pid)
        lat = bench_latency(port, args.pings)
        cpu1 = _cpu_s(medium.pid)
        print(f"one-way latency, {len(lat)} frames one at a time: p50 {_percentile(lat, 0.5):.0f} us, "
              f"p90 {_percentile(lat, 0.9):.0f} us, p99 {_percentile(lat, 0.99):.0f} us, "
              f"max {lat[-1]:.0f} us, mean {statistics.fmean(lat):.0f} us; "
              + _cpu_per_frame(cpu0, cpu1, len(lat) + 200))

        rate = bench_burst(port, args.burst, ctx)
        cpu2 = _cpu_s(medium.pid)
        print(f"sustained one-way burst, {args.burst} frames from another process, none lost: "
              f"{rate:,.0f} frames/s; " + _cpu_per_frame(cpu1, cpu2, args.burst))

        ticks_s = bench_lockstep(port, args.robots, args.ticks, ctx)
        cpu3 = _cpu_s(medium.pid)
        frames = args.ticks * args.robots * 4
        print(f"lockstep CAN path, {args.robots} robots x {args.ticks} ticks, 4 frames/robot/tick: "
              f"{ticks_s:,.0f} ticks/s = {ticks_s / 500:.2f}x real time at 500 Hz "
              f"({ticks_s * args.robots * 4:,.0f} frames/s); " + _cpu_per_frame(cpu2, cpu3, frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
