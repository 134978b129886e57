"""Benchmark of real-time rig runs: with and without ``--rt-policy fifo``, on an idle and on a loaded machine.

    python -m tools.bench_realtime [--duration S] [--scenario FILE] [--policy none|fifo|fifo-rig|both|all]
                                   [--hog off|on|both] [--out DIR] [--rt-focus K]

Runs ``formation-sil run --mode realtime`` (the default scenario, or
``--scenario``) for each combination asked, one after the other: the
real-time policy off (the kernel's default scheduling) and on
(``runtime.realtime``: SCHED_FIFO, memory locked, medium and plant pinned),
and without or with a CPU hog: one busy process per CPU (plain
``SCHED_OTHER``, nice 0), started just before the rig and bounded to the
run (each ends by itself ``duration + 60 s`` later at most, and is killed
by its pid when the run is over). Prints, per run, the figures of issue 13
with their targets, the timing verdict of each side
(``hil.timing_verdict``), and the machine's state when it started: the
load average, a speed probe (the best of three timings of a fixed
pure-Python loop: on a shared VM the same work takes up to twice as long
from one hour to the next, so compare runs of like speed) and the share
of CPU time the host took from this VM during the run (``steal``).

Figures (worst over the robots): plant ticks without a new command from a
robot, firmware overruns, wake-up lateness p99, feedback-to-voltage p99,
the round trip the plant sees (a robot's sample sent to its next
command's arrival on the bus, ``sync_to_command_us``);
the rig's own: plant tick lateness p99, the plant's CAN send of a tick
p99, late plant ticks, cycles whose feedback the rig delivered late, and
the machine load (every rig process's CPU over period x CPUs, the
verdict's check); then what the timing did to the control: the ticks on
which a robot had a partner's state lost (its ``stale_neighbour_ticks``)
and objective (iii), the worst distance error in its window (a run
shorter than the window is not evaluated).

The SCHED_FIFO runs hold both CPUs above every ordinary process for their
duration (the kernel's RT throttling keeps 5 % for the rest): other work
on the machine waits meanwhile. Exit status 2 where the policy is not
permitted (``--policy none`` needs no permission).

``--rt-focus K``: the ``fifo`` runs raise robot K's firmware above the
others (``formation-sil run --rt-focus``), and robot K's own four figures
follow the table: what a timing test of that one firmware sees.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import formation_sil_native
from hil.launcher import RigSetupError, check_rt_policy, run_rig
from hil.metrics import evaluate
from hil.timing_verdict import machine_load, timing_verdict
from runtime.scenario import load_scenario

HOG = "import time\nend = time.monotonic() + {s}\nwhile time.monotonic() < end:\n    pass\n"

TARGETS = {"missing": 1.0, "overruns": 0.5, "wake_p99": 500.0, "f2v_p99": 1000.0}  # %, %, us, us (issue 13)


def start_hogs(bound_s: float) -> list[subprocess.Popen[bytes]]:
    """One busy process per CPU, each ending by itself after ``bound_s`` at most."""
    return [subprocess.Popen([sys.executable, "-c", HOG.format(s=bound_s)], stdin=subprocess.DEVNULL)
            for _ in range(os.cpu_count() or 1)]


def stop_hogs(hogs: list[subprocess.Popen[bytes]]) -> None:
    for hog in hogs:
        if hog.poll() is None:
            os.kill(hog.pid, signal.SIGKILL)
        hog.wait()


def speed_probe_ms(rounds: int = 3) -> float:
    """The machine's speed now: the best of ``rounds`` timings of a fixed pure-Python loop [ms]. On a
    shared VM it varies by 2x within an hour (measured: 51-114 ms), so runs are compared at like speed."""
    best = float("inf")
    for _ in range(rounds):
        start, total = time.perf_counter(), 0
        for i in range(1_000_000):
            total += i * i
        best = min(best, time.perf_counter() - start)
    return 1e3 * best


def steal_ticks() -> int | None:
    """The CPU time the host took from this VM so far [clock ticks] (``steal`` in ``/proc/stat``)."""
    try:
        fields = Path("/proc/stat").read_text(encoding="ascii").split("\n", 1)[0].split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return None


def _p99(stats: Any) -> float:
    return float(stats["p99_us"]) if isinstance(stats, dict) and stats.get("p99_us") is not None else float("nan")


def _percent(value: float | None) -> str:
    return "not recorded" if value is None else f"{value:.1f} %"


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f} m"


def _verdict(passed: bool | None) -> str:
    return "not evaluated" if passed is None else "pass" if passed else "fail"


def robot_figures(timing: dict[str, Any], robot: int) -> dict[str, float]:
    """The issue's four figures of one robot of a real-time run (``--rt-focus``: the firmware under test)."""
    plant = timing["plant"]
    r = next(r for r in timing["robots"] if r["robot"] == robot)
    return {"missing": 100 * plant["missing_commands"][plant["robots"].index(robot)] / plant["ticks"],
            "overruns": 100 * r["overruns"] / r["ticks"], "wake_p99": _p99(r.get("wake_lateness_us")),
            "f2v_p99": _p99(r.get("feedback_to_voltage_us"))}


def figures(timing: dict[str, Any], period_ns: int) -> dict[str, Any]:
    """The issue's figures of one real-time run (worst robot), the rig's own, and the verdict."""
    plant, robots = timing["plant"], timing["robots"]
    ticks = plant["ticks"]
    verdict = timing_verdict(timing, "realtime", period_ns)
    return {
        "missing": 100 * max(plant["missing_commands"]) / ticks,
        "overruns": max(100 * r["overruns"] / r["ticks"] for r in robots),
        "wake_p99": max(_p99(r.get("wake_lateness_us")) for r in robots),
        "f2v_p99": max(_p99(r.get("feedback_to_voltage_us")) for r in robots),
        "plant_late_p99": _p99(plant.get("tick_lateness_us")),
        "plant_send_p99": _p99(plant.get("can_send_us")),
        "round_trip_p99": max((_p99(r) for r in plant.get("sync_to_command_us") or []), default=float("nan")),
        "plant_late": 100 * plant.get("late_ticks", 0) / ticks,
        "rig_late_feedback": max(100 * r.get("rig_late_feedback_cycles", 0) / r["ticks"] for r in robots),
        "neighbour_lost": max(100 * r.get("stale_neighbour_ticks", 0) / r["ticks"] for r in robots),
        "machine_load": None if (load := machine_load(timing, period_ns)) is None else 100 * load,
        "rig_kept": verdict["rig"]["kept"], "firmware_kept": verdict["firmware"]["kept"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench_realtime", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=30.0, help="simulated seconds per run (default 30)")
    parser.add_argument("--scenario", help="scenario TOML (default: the embedded default)")
    parser.add_argument("--policy", choices=("none", "fifo", "fifo-rig", "both", "all"), default="both",
                        help="--rt-policy of the runs: one, both (none and fifo, the default) or all three")
    parser.add_argument("--hog", choices=("off", "on", "both"), default="both",
                        help="a busy process per CPU beside the rig (default: without, then with)")
    parser.add_argument("--out", type=Path, help="keep the run directories here (default: temporary)")
    parser.add_argument("--rt-focus", type=int, metavar="K",
                        help="the fifo runs raise robot K's firmware above the others (formation-sil run "
                             "--rt-focus); its own figures are printed after the table")
    args = parser.parse_args(argv)
    if not 0.5 <= args.duration <= 600:
        parser.error(f"--duration must be in [0.5, 600] s, got {args.duration}")
    policies = {"both": ["none", "fifo"], "all": ["none", "fifo", "fifo-rig"]}.get(args.policy, [args.policy])
    hogs_on = [False, True] if args.hog == "both" else [args.hog == "on"]
    for policy in set(policies) - {"none"}:
        try:
            check_rt_policy(policy)
        except RigSetupError as exc:
            print(f"bench_realtime: {exc}", file=sys.stderr)
            return 2
    scenario = load_scenario(args.scenario).with_overrides(duration_s=args.duration)
    if args.rt_focus is not None and not 0 <= args.rt_focus < scenario.robot_count:
        parser.error(f"--rt-focus must be a robot of the scenario, 0..{scenario.robot_count - 1}")
    print(f"scenario {scenario.name}: {scenario.robot_count} robots, {scenario.control_rate_hz:.0f} Hz, "
          f"{args.duration:g} s real time per run; build: {formation_sil_native.status()}; {os.cpu_count()} CPUs")
    rows = []
    for hog in hogs_on:
        for policy in policies:
            load, probe = os.getloadavg(), speed_probe_ms()
            steal_before, wall_before = steal_ticks(), time.monotonic()
            with tempfile.TemporaryDirectory(prefix="bench_realtime_") as tmp:
                out = args.out / f"{policy}-{'hog' if hog else 'idle'}" if args.out else Path(tmp)
                hogs = start_hogs(args.duration + 60.0) if hog else []
                try:
                    outcome = run_rig(scenario, "realtime", out, progress=False, rt_policy=policy,
                                      rt_focus=args.rt_focus if policy == "fifo" else None)
                finally:
                    stop_hogs(hogs)
            if outcome.record is None or outcome.failure:
                print(f"run ({policy}, hog {'on' if hog else 'off'}) failed: {outcome.failure}", file=sys.stderr)
                return 1
            steal_after = steal_ticks()
            steal = None if steal_before is None or steal_after is None else (
                100 * (steal_after - steal_before) / os.sysconf("SC_CLK_TCK")
                / ((time.monotonic() - wall_before) * (os.cpu_count() or 1)))
            formation = evaluate(scenario, outcome.record.truth)["objectives"]["iii_formation"]
            focus = None if args.rt_focus is None else robot_figures(outcome.record.timing, args.rt_focus)
            rows.append((policy, hog, load, {**figures(outcome.record.timing, scenario.period_ns), "focus": focus,
                                             "iii": formation["pass"], "e_l": formation["max_distance_error_m"],
                                             "probe_ms": probe, "steal": steal}))
            time.sleep(2.0)  # let the load settle between runs
    print("\n| policy | CPU hog | load avg before (1/5/15 min) | speed probe before | steal | plant ticks without "
          "a new command | firmware overruns | wake-up lateness p99 | feedback->voltage p99 | sample->command p99 "
          "(plant) | plant tick lateness p99 | plant CAN send p99 | late plant ticks | feedback late (rig) | machine "
          "load | rig kept | firmware kept | ticks with a neighbour lost | (iii) worst e_l in its window |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for policy, hog, load, f in rows:
        print(f"| {policy} | {'on' if hog else 'off'} | {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
              f"| {f['probe_ms']:.0f} ms | {_percent(f['steal'])} "
              f"| {f['missing']:.2f} % | {f['overruns']:.2f} % | {f['wake_p99']:.0f} us | {f['f2v_p99']:.0f} us "
              f"| {f['round_trip_p99']:.0f} us "
              f"| {f['plant_late_p99']:.0f} us | {f['plant_send_p99']:.0f} us | {f['plant_late']:.2f} % "
              f"| {f['rig_late_feedback']:.2f} % | {_percent(f['machine_load'])} | {'yes' if f['rig_kept'] else 'no'} "
              f"| {'yes' if f['firmware_kept'] else 'no'} | {f['neighbour_lost']:.2f} % | {_metres(f['e_l'])} "
              f"({_verdict(f['iii'])}) |")
    if args.rt_focus is not None:
        print(f"\nrobot {args.rt_focus}'s own figures (raised above the others in the fifo runs):\n")
        print("| policy | CPU hog | plant ticks without a new command | overruns | wake-up lateness p99 | "
              "feedback->voltage p99 |\n|---|---|---|---|---|---|")
        for policy, hog, _load, f in rows:
            r = f["focus"]
            print(f"| {policy} | {'on' if hog else 'off'} | {r['missing']:.2f} % | {r['overruns']:.2f} % "
                  f"| {r['wake_p99']:.0f} us | {r['f2v_p99']:.0f} us |")
    print(f"\ntargets (issue 13, with the policy): plant ticks without a new command <= {TARGETS['missing']} %, "
          f"overruns <= {TARGETS['overruns']} %, wake-up lateness p99 <= {TARGETS['wake_p99']:.0f} us, "
          f"feedback->voltage p99 <= {TARGETS['f2v_p99']:.0f} us (worst robot each)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
