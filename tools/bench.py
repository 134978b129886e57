"""Benchmark: controller step time and the in-process real-time factor.

    python -m tools.bench [--duration S] [--scenario FILE]

Prints (1) the time of one firmware step per controller kind, timed inside
the closed loop of a short in-process run, (2) a
per-tick breakdown of an instrumented in-process run (plant, CAN frames
through codec and driver emulation, control), (3) the real-time factor of
a clean, uninstrumented in-process run of the whole scenario, and (4) the
ceiling: the same run with every firmware step replaced by one that costs
nothing (zero volts at once), i.e. the factor that no speed-up of the
control law could exceed with this plant, CAN path and loop, and (5) when
this process runs the compiled build (``formation_sil_native``), the same
whole-scenario run in a child process on the pure-Python sources, as the
baseline of the same run. Figures are wall-clock on this machine; compare
ratios within one run, not across machines.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import formation_sil_native
from firmware_py.can_frames import FirmwareFrames
from firmware_py.controllers import ControllerKind
from firmware_py.firmware import FirmwareCore, FirmwareOutput
from hil.inprocess import run_inprocess
from plant.driver import DriverPair
from plant.simulator import PlantSimulator
from runtime.scenario import Scenario, load_scenario

TARGET_FACTOR = 10.0  # issue 2's in-process target

_SECTIONS: dict[str, list[tuple[type, str]]] = {
    "plant": [(PlantSimulator, "sense"), (PlantSimulator, "step"), (PlantSimulator, "truth_row")],
    "can frames": [(DriverPair, "feedback_frames"), (DriverPair, "receive"), (DriverPair, "output"),
                   (FirmwareFrames, "accept"), (FirmwareFrames, "feedback"),
                   (FirmwareFrames, "voltage_frame")],
    "control": [(FirmwareCore, "step")],
}


def _instrument(totals: dict[str, float]) -> Callable[[], None]:
    """Wrap the sections' methods with timers; returns the function that undoes it."""
    originals: list[tuple[type, str, Any]] = []
    for section, methods in _SECTIONS.items():
        for cls, name in methods:
            original = getattr(cls, name)
            originals.append((cls, name, original))

            def timed(*args: Any, _f: Any = original, _s: str = section, **kwargs: Any) -> Any:
                start = time.perf_counter_ns()
                try:
                    return _f(*args, **kwargs)
                finally:
                    totals[_s] += time.perf_counter_ns() - start

            setattr(cls, name, timed)

    def restore() -> None:
        for cls, name, original in originals:
            setattr(cls, name, original)

    return restore


_FREE_OUTPUT = FirmwareOutput(0.0, 0.0, False, False)


def run_without_control(scenario: Scenario) -> float:
    """Wall seconds of an in-process run whose firmware steps cost nothing (the ceiling)."""
    original = FirmwareCore.step
    FirmwareCore.step = lambda *_args, **_kwargs: _FREE_OUTPUT  # type: ignore[method-assign]
    try:
        return run_inprocess(scenario, progress=False).wall_s
    finally:
        FirmwareCore.step = original  # type: ignore[method-assign]


def whole_run_factor(scenario: Scenario) -> tuple[float, float]:
    """Real-time factor and wall microseconds per tick of a clean in-process run of ``scenario``."""
    wall_s = run_inprocess(scenario, progress=False).wall_s
    return scenario.duration_s / wall_s, wall_s / scenario.ticks * 1e6


def controller_step_us(scenario: Scenario, kind: ControllerKind, duration_s: float) -> tuple[float, float]:
    """Mean ``FirmwareCore.step`` time [us] of the leader and of a follower, inside the closed loop.

    Timed in an in-process run of ``duration_s`` with controller ``kind``:
    the steps see real feedback and fresh neighbours, and share the caches
    with the plant and the other firmware as in a run (a step repeated on
    its own with the same input runs faster and, once the neighbours go
    stale, takes the law's parent-lost path).
    """
    per_robot: dict[int, list[int]] = defaultdict(list)
    original = FirmwareCore.step

    def timed(core: FirmwareCore, *args: Any, **kwargs: Any) -> FirmwareOutput:
        start = time.perf_counter_ns()
        try:
            return original(core, *args, **kwargs)
        finally:
            per_robot[core.config.robot_id].append(time.perf_counter_ns() - start)

    FirmwareCore.step = timed  # type: ignore[method-assign, assignment]
    try:
        run_inprocess(scenario.with_overrides(controller=kind, duration_s=duration_s), progress=False)
    finally:
        FirmwareCore.step = original  # type: ignore[method-assign]
    leader = per_robot[0]
    followers = [dt for k, times in per_robot.items() if k != 0 for dt in times]
    return sum(leader) / len(leader) / 1e3, sum(followers) / len(followers) / 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", help="scenario TOML (default: the embedded default)")
    parser.add_argument("--duration", type=float, help="override the scenario duration [s]")
    parser.add_argument("--breakdown-s", type=float, default=5.0,
                        help="simulated seconds of the instrumented run (default 5)")
    parser.add_argument("--factor-only", action="store_true",
                        help="print only the whole-scenario factor (the pure-Python baseline run uses it)")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    if args.duration:
        scenario = scenario.with_overrides(duration_s=args.duration)
    if args.factor_only:
        factor, tick_us = whole_run_factor(scenario)
        print(f"{factor:.3f} {tick_us:.1f}")
        return 0
    build = formation_sil_native.status()
    print(f"scenario {scenario.name}: {scenario.robot_count} robots, {scenario.control_rate_hz:.0f} Hz, "
          f"{scenario.duration_s:.0f} s; build: {build}")
    print(f"\nfirmware step time (FirmwareCore.step: estimator, neighbours, law), mean over an in-process "
          f"run of {args.breakdown_s:g} s, timer included:")
    for kind in ControllerKind:
        leader, follower = controller_step_us(scenario, kind, args.breakdown_s)
        print(f"  {kind.value:16s} leader {leader:6.1f} us   follower {follower:6.1f} us")

    totals: dict[str, float] = defaultdict(float)
    restore = _instrument(totals)
    try:
        short = scenario.with_overrides(duration_s=args.breakdown_s)
        record = run_inprocess(short, progress=False)
    finally:
        restore()
    ticks = short.ticks
    print(f"\nper-tick breakdown, instrumented in-process run of {args.breakdown_s:.0f} s "
          f"({ticks} ticks, timer overhead included):")
    accounted = 0.0
    for section in _SECTIONS:
        per_tick = totals[section] / ticks / 1e3
        accounted += per_tick
        print(f"  {section:12s} {per_tick:7.1f} us/tick")
    print(f"  {'other':12s} {record.wall_s / ticks * 1e6 - accounted:7.1f} us/tick (loop, exchange)")
    budget_us = scenario.period_ns * 1e-3 / TARGET_FACTOR
    control_us = totals["control"] / ticks / 1e3
    print(f"  a {TARGET_FACTOR:.0f}x real-time factor leaves {budget_us:.0f} us per tick for all of it; the control "
          f"section alone ({scenario.robot_count} firmware steps) is {control_us / budget_us * 100:.0f} % of that")

    rtf, tick_us = whole_run_factor(scenario)
    print(f"\nin-process real-time factor: {rtf:.2f}x ({scenario.duration_s:.0f} s simulated in "
          f"{scenario.duration_s / rtf:.2f} s wall, {tick_us:.0f} us per tick)")
    free_wall = run_without_control(scenario)
    print(f"ceiling, the same run with firmware steps that cost nothing: {scenario.duration_s / free_wall:.2f}x "
          f"({free_wall / scenario.ticks * 1e6:.0f} us per tick for plant, CAN frames, loop and exchange; "
          f"target {TARGET_FACTOR:.0f}x)")
    if build.startswith("compiled"):
        pure_factor, pure_us = _pure_python_factor(args.scenario, args.duration)
        print(f"baseline, the same run on the pure-Python sources (child process): {pure_factor:.2f}x "
              f"({pure_us:.0f} us per tick); the compiled build is {rtf / pure_factor:.2f}x faster")
    return 0


def _pure_python_factor(scenario: str | None, duration: float | None) -> tuple[float, float]:
    """Whole-scenario factor and us per tick of the pure-Python build, measured in a child process."""
    command = [sys.executable, "-m", "tools.bench", "--factor-only"]
    command += ["--scenario", scenario] if scenario else []
    command += ["--duration", str(duration)] if duration else []
    env = {**os.environ, formation_sil_native.PURE_PYTHON_ENV: "1"}
    out = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout.split()
    return float(out[0]), float(out[1])


if __name__ == "__main__":
    raise SystemExit(main())
