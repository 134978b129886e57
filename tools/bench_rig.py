"""Benchmark of the rig: lockstep real-time factor with a per-tick breakdown.

    python -m tools.bench_rig [--duration S] [--mode lockstep|realtime] [--scenario FILE]
                              [--zenoh-security on|off|both] [--pairs N] [--can auto|medium|socketcan|both]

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

``--zenoh-security both`` (the default) runs the rig twice in the same
invocation, as the launcher runs it (the Zenoh router authenticates every
session and enforces access control) and without that security, and
prints what the security costs per tick: wall time and CPU time (all
processes, and the launcher, which hosts the router); ``--pairs N`` makes
it N pairs of runs, in alternating order (with, without; without, with;
..), and compares the medians: on a shared machine one pair is noisy.
``on`` or ``off``: one run.

``--baseline-ref REF`` (lockstep): also runs the rig and the floor from
the sources of git revision ``REF`` (``main``, a commit), extracted with
``git archive`` into a temporary directory and run in a child process with
this interpreter, first; then prints both, before (``REF``) and after
(this tree), ticks per second, real-time factor, the plant's CAN send of a
tick and the CPU per tick of the medium and the plant: what a change to the
rig's own cost bought, measured in one invocation on the same machine.

``--can both`` (where ``vcan0..N-1`` exist: a Linux host, or the guest of
``tools.vcan_guest``) runs the rig on kernel vcan and on the userspace
medium back to back, the same scenario, and prints both ticks/s and their
ratio (then nothing else).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any

import formation_sil_native
from hil.inprocess import run_inprocess
from hil.launcher import RigOutcome, RigSetupError, run_rig, use_kernel_can
from runtime.scenario import Scenario, load_scenario
from runtime.timing import cpu_per_tick_us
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
    parser.add_argument("--zenoh-security", choices=("on", "off", "both"), default="both",
                        help="the rig with the Zenoh router's authentication and access control (on, as the "
                             "launcher runs it), without (off), or both, compared (default)")
    parser.add_argument("--pairs", type=int, default=1, metavar="N",
                        help="with --zenoh-security both: N pairs of runs in alternating order (default 1)")
    parser.add_argument("--can", choices=("auto", "medium", "socketcan", "both"), default="auto",
                        help="the rig's CAN buses (as formation-sil run --can); both: kernel vcan and the "
                             "userspace medium back to back, their ticks/s compared (needs vcan0..N-1 and "
                             "--zenoh-security on or off)")
    parser.add_argument("--baseline-ref", metavar="REF",
                        help="lockstep: first run the rig and the floor from git REF's sources (e.g. main) in a "
                             "child process, then print before (REF) and after (this tree)")
    args = parser.parse_args(argv)
    if args.baseline_ref is not None and (args.mode != "lockstep" or args.can == "both"):
        parser.error("--baseline-ref compares lockstep runs (give --mode lockstep and not --can both)")
    if args.pairs < 1 or (args.pairs > 1 and args.zenoh_security != "both"):
        parser.error("--pairs takes N >= 1, and more than one pair only with --zenoh-security both")
    if args.can == "both" and args.zenoh_security == "both":
        parser.error("--can both compares the buses: give --zenoh-security on or off")
    scenario = load_scenario(args.scenario).with_overrides(duration_s=args.duration)
    if args.can == "both":
        return _compare_buses(scenario, args.mode, args.zenoh_security == "on")
    before = _run_baseline(args.baseline_ref, args) if args.baseline_ref else None
    baseline = run_inprocess(scenario, progress=False)
    if args.zenoh_security == "both":
        order = [secured for i in range(args.pairs) for secured in ((True, False) if i % 2 == 0 else (False, True))]
    else:
        order = [args.zenoh_security == "on"]
    outcomes: dict[bool, list[RigOutcome]] = {True: [], False: []}
    for secured in order:
        with tempfile.TemporaryDirectory(prefix="bench_rig_") as tmp:
            outcome = run_rig(scenario, args.mode, Path(tmp), progress=False, can=args.can, zenoh_security=secured)
        if outcome.record is None or outcome.failure:
            print(f"rig run ({'with' if secured else 'without'} Zenoh security) failed: {outcome.failure}")
            return 1
        outcomes[secured].append(outcome)
    outcome = outcomes[order[0]][0]
    assert outcome.record is not None
    timing = outcome.record.timing
    plant = timing["plant"]
    ticks = plant["ticks"]
    rig_tick_us = plant["wall_s"] / ticks * 1e6
    base_tick_us = baseline.wall_s / scenario.ticks * 1e6
    print(f"scenario {scenario.name}: {scenario.robot_count} robots, {scenario.control_rate_hz:.0f} Hz control, "
          f"{scenario.exchange_rate_hz:.0f} Hz exchange, {args.duration:.0f} s simulated; "
          f"build: {formation_sil_native.status()}")
    print(f"the rig below: {'with' if order[0] else 'without'} Zenoh authentication and access control")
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
    floor = float("nan")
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
    if outcomes[True] and outcomes[False]:
        _print_security_cost(outcomes[True], outcomes[False], scenario.period_ns)
    if before is not None:
        after = _figures(outcome.record.timing, floor if args.floor_ticks > 0 else None)
        _print_before_after(args.baseline_ref, before, after, scenario.period_ns)
    return 0


_BASELINE = """
import json, sys, tempfile
from pathlib import Path
from hil.launcher import run_rig
from runtime.scenario import load_scenario
from tools.bench_vcan import lockstep_can_floor
a = json.loads(sys.argv[1])
s = load_scenario(a["scenario"]).with_overrides(duration_s=a["duration"])
with tempfile.TemporaryDirectory(prefix="bench_rig_baseline_") as tmp:
    o = run_rig(s, "lockstep", Path(tmp), progress=False, can=a["can"])
if o.record is None or o.failure:
    sys.exit(f"baseline rig run failed: {o.failure}")
floor = lockstep_can_floor(a["floor_ticks"], s.robot_count) if a["floor_ticks"] > 0 else None
print(json.dumps({"timing": o.record.timing, "floor": floor}))
"""


def _figures(timing: dict[str, Any], floor: float | None) -> dict[str, Any]:
    plant = timing["plant"]
    cpu = dict(cpu_per_tick_us(timing))
    return {"ticks_per_s": plant["ticks"] / plant["wall_s"], "can_send_us": _mean(plant.get("can_send_us")),
            "medium_cpu_us": cpu.get("CAN medium", float("nan")), "plant_cpu_us": cpu.get("plant", float("nan")),
            "cpu_us": sum(cpu.values()), "floor": floor}


def _run_baseline(ref: str, args: argparse.Namespace) -> dict[str, Any]:
    """The lockstep rig and the floor from git ``ref``'s sources, in a child process (see the module notes)."""
    root = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "-C", str(root), "archive", "--format=tar", ref], capture_output=True,
                             check=False)
    if archive.returncode != 0:
        raise SystemExit(f"bench_rig: --baseline-ref {ref}: {archive.stderr.decode(errors='replace').strip()}")
    with tempfile.TemporaryDirectory(prefix="bench_rig_ref_") as tree:
        with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
            tar.extractall(tree, filter="data")
        env = {**os.environ, "PYTHONPATH": tree}
        spec = json.dumps({"scenario": args.scenario, "duration": args.duration, "floor_ticks": args.floor_ticks,
                           "can": args.can})
        done = subprocess.run([sys.executable, "-c", _BASELINE, spec], capture_output=True, text=True, env=env,
                              cwd=tree, timeout=3600, check=False)
    if done.returncode != 0:
        raise SystemExit(f"bench_rig: the baseline ({ref}) failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    return _figures(result["timing"], result["floor"])


def _print_before_after(ref: str, before: dict[str, Any], after: dict[str, Any], period_ns: int) -> None:
    """Before (``ref``) and after (this tree), lockstep, measured in this invocation."""
    rtf = period_ns * 1e-9
    print(f"\nbefore ({ref}) and after (this tree), lockstep, the same scenario and machine, one invocation:")
    print(f"  {'':8s} {'ticks/s':>8s} {'x real time':>12s} {'floor ticks/s':>14s} {'floor x RT':>11s} "
          f"{'plant CAN send':>15s} {'medium CPU':>11s} {'plant CPU':>10s} {'all CPU':>9s}  (per tick, us)")
    for label, f in (("before", before), ("after", after)):
        floor = f["floor"] if f["floor"] is not None else float("nan")
        print(f"  {label:8s} {f['ticks_per_s']:8.0f} {f['ticks_per_s'] * rtf:11.2f}x {floor:14.0f} "
              f"{floor * rtf:10.2f}x {f['can_send_us']:15.0f} {f['medium_cpu_us']:11.0f} {f['plant_cpu_us']:10.0f} "
              f"{f['cpu_us']:9.0f}")
    ratio = after["ticks_per_s"] / before["ticks_per_s"]
    print(f"  after / before: {ratio:.2f}x the ticks/s"
          + (f", floor {after['floor'] / before['floor']:.2f}x" if after["floor"] and before["floor"] else ""))


def _compare_buses(scenario: Scenario, mode: str, secured: bool) -> int:
    """The same run on kernel vcan and on the userspace medium, back to back: ticks/s and their ratio."""
    rates: dict[str, float] = {}
    try:
        use_kernel_can("socketcan", scenario.robot_count)
    except RigSetupError as exc:
        print(f"bench_rig: {exc}", file=sys.stderr)
        return 2
    for can in ("socketcan", "medium"):
        with tempfile.TemporaryDirectory(prefix="bench_rig_") as tmp:
            outcome = run_rig(scenario, mode, Path(tmp), progress=False, can=can, zenoh_security=secured)
        if outcome.record is None or outcome.failure:
            print(f"rig run on {can} failed: {outcome.failure}")
            return 1
        plant = outcome.record.timing["plant"]
        rates[can] = plant["ticks"] / plant["wall_s"]
        cpu_us = sum(us for _, us in cpu_per_tick_us(outcome.record.timing))
        print(f"{mode} on {can:9s}: {rates[can]:7.0f} ticks/s  {rates[can] * scenario.period_ns * 1e-9:5.2f}x real "
              f"time  CPU {cpu_us:7.0f} us per tick (all processes)")
    print(f"kernel vcan against the medium: {rates['socketcan'] / rates['medium']:.2f}x the ticks/s "
          f"({scenario.name}, {scenario.duration_s:g} s simulated, build: {formation_sil_native.status()})")
    return 0


def _per_tick(outcome: RigOutcome) -> tuple[float, float, float]:
    """(wall, CPU of every process, CPU of the launcher) per tick [us] of a rig run."""
    assert outcome.record is not None
    timing = outcome.record.timing
    ticks = timing["plant"]["ticks"]
    cpu = dict(cpu_per_tick_us(timing))
    return (timing["plant"]["wall_s"] / ticks * 1e6, sum(cpu.values()),
            cpu.get("launcher (Zenoh + MAVLink routers)", float("nan")))


def _print_security_cost(secured: list[RigOutcome], open_: list[RigOutcome], period_ns: int) -> None:
    """What the router's authentication and access control cost per tick (medians of the runs of this
    invocation)."""
    print(f"\nZenoh security (user/password authentication and access control on the router), per tick, "
          f"{len(secured)} run(s) each:")
    medians = {}
    for label, runs in (("with", secured), ("without", open_)):
        figures = [_per_tick(o) for o in runs]
        for wall, cpu, router in figures:
            print(f"  {label:8s}: wall {wall:6.0f} us ({period_ns * 1e-3 / wall:4.2f}x real time), "
                  f"CPU {cpu:6.0f} us in all, launcher (routers) {router:5.0f} us")
        medians[label] = [statistics.median(column) for column in zip(*figures, strict=True)]
    (wall_on, cpu_on, router_on), (wall_off, cpu_off, router_off) = medians["with"], medians["without"]
    print(f"  cost    : wall {wall_on - wall_off:+6.0f} us ({(wall_on / wall_off - 1) * 100:+.1f} %), "
          f"CPU {cpu_on - cpu_off:+6.0f} us ({(cpu_on / cpu_off - 1) * 100:+.1f} %), "
          f"launcher {router_on - router_off:+5.0f} us"
          + (" (medians)" if len(secured) > 1 else ""))


if __name__ == "__main__":
    raise SystemExit(main())
