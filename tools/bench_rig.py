"""Benchmark of the rig: lockstep real-time factor with a per-tick breakdown.

    python -m tools.bench_rig [--duration S] [--mode lockstep|realtime] [--scenario FILE]

Runs the default scenario (or ``--scenario``) as separate processes (medium, Zenoh router,
plant, one firmware per robot) and, in the same invocation, in-process as
the baseline, then prints ticks per second and real-time factors, and where
a lockstep tick's wall time goes: the plant's physics and CAN sends, its
wait for every robot's command, and inside that wait each firmware's
neighbour-state wait (Zenoh), control step and CAN send (wall times: with
seven busy processes on two cores they include waiting for a core). Then
the CPU time per tick of every process, which is what bounds the tick on
two cores, and, as the baseline measured in the same run, the floor of the
lockstep CAN path alone (``tools.bench_vcan``: the same medium and stock
python-can clients carrying the rig's four frames per robot per tick, and
nothing else).
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import formation_sil_native
from hil.inprocess import run_inprocess
from hil.launcher import run_rig
from hil.scenario import load_scenario
from hil.timing import cpu_per_tick_us
from tools.bench_vcan import lockstep_can_floor


def _mean(summary: dict | None) -> float:
    return float(summary["mean_us"]) if summary and summary.get("mean_us") is not None else float("nan")


def _print_cpu(timing: dict, tick_us: float) -> None:
    """CPU time per tick of every process while the rig ran: on 2 cores, what bounds the tick."""
    known = cpu_per_tick_us(timing)
    if not known:
        return
    total = sum(us for _, us in known)
    print(f"\nCPU time per tick (all threads of each process, while the rig ran): {total:.0f} us in all, "
          f"{total / tick_us:.2f} cores busy on average ({os.cpu_count()} here)")
    for label, us in known:
        print(f"  {label:36s} {us:7.0f} us")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench_rig", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds (default 10)")
    parser.add_argument("--scenario", help="scenario TOML (default: the embedded default)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--floor-ticks", type=int, default=3000,
                        help="ticks of the CAN-path floor measured in the same run (0: skip)")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario).with_overrides(duration_s=args.duration)
    baseline = run_inprocess(scenario, progress=False)
    with tempfile.TemporaryDirectory(prefix="bench_rig_") as tmp:
        outcome = run_rig(scenario, args.mode, Path(tmp), progress=False)
    if outcome.record is None or outcome.failure:
        print(f"rig run failed: {outcome.failure}")
        return 1
    timing = outcome.record.timing
    plant = timing["plant"]
    ticks = plant["ticks"]
    rig_tick_us = plant["wall_s"] / ticks * 1e6
    base_tick_us = baseline.wall_s / scenario.ticks * 1e6
    print(f"scenario {scenario.name}: {scenario.robot_count} robots, {scenario.control_rate_hz:.0f} Hz control, "
          f"{scenario.exchange_rate_hz:.0f} Hz exchange, {args.duration:.0f} s simulated; "
          f"build: {formation_sil_native.status()}")
    base_rtf = scenario.duration_s / baseline.wall_s
    print(f"in-process      : {1e6 / base_tick_us:7.0f} ticks/s  {base_rtf:5.2f}x real time")
    print(f"{args.mode:16s}: {1e6 / rig_tick_us:7.0f} ticks/s  "
          f"{ticks * scenario.period_ns * 1e-9 / plant['wall_s']:5.2f}x real time  "
          f"({rig_tick_us / base_tick_us:.2f}x the in-process tick time)")
    robots = timing["robots"]
    n = len(robots)
    print(f"\nper-tick wall time {rig_tick_us:7.0f} us, of which (means):")
    print(f"  plant physics (sense + step)         {_mean(plant.get('physics_us')):7.0f} us")
    print(f"  plant CAN sends ({3 * n} frames)           {_mean(plant.get('can_send_us')):7.0f} us")
    if args.mode == "lockstep":
        print(f"  plant waits for all commands        {_mean(plant.get('command_wait_us')):7.0f} us, inside which "
              "each firmware, in parallel on 2 cores:")
        for key, label in (("neighbour_wait_us", "Zenoh neighbour states"), ("compute_us", "control step"),
                           ("can_send_us", "CAN send")):
            values = [_mean(r.get(key)) for r in robots]
            print(f"    {label:32s} {sum(values) / n:7.0f} us mean per robot (max {max(values):.0f})")
        latency = [_mean(s) for s in plant["sync_to_command_us"]]
        print(f"  SYNC sent -> command back, per robot: {', '.join(f'{v:.0f}' for v in latency)} us")
    _print_cpu(timing, rig_tick_us)
    if args.mode == "lockstep" and args.floor_ticks > 0:
        floor = lockstep_can_floor(args.floor_ticks, scenario.robot_count)
        print(f"\nfloor, the same lockstep CAN path alone (medium + stock python-can clients, 4 frames per "
              f"robot per tick; no maths, no physics, no Zenoh, no logs), {args.floor_ticks} ticks: "
              f"{floor:.0f} ticks/s = {floor * scenario.period_ns * 1e-9:.2f}x real time; the rig runs at "
              f"{1e6 / rig_tick_us / floor * 100:.0f} % of it")
    buses = timing.get("buses", {})
    if buses:
        loads = [b["load_at_real_time"] for b in buses.values()]
        print(f"\nbus load at real time (1 Mbit/s): {min(loads) * 100:.1f}..{max(loads) * 100:.1f} % per robot bus")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
