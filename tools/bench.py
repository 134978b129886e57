"""Benchmark: controller step time and the in-process real-time factor.

    python -m tools.bench [--duration S] [--scenario FILE]

Prints (1) the time of one firmware step per controller kind, (2) a
per-tick breakdown of an instrumented in-process run (plant, CAN frames
through codec and driver emulation, control), (3) the real-time factor of
a clean, uninstrumented in-process run of the whole scenario, and (4) the
ceiling: the same run with every firmware step replaced by one that costs
nothing (zero volts at once), i.e. the factor that no speed-up of the
control law could exceed with this plant, CAN path and loop. Figures are
wall-clock on this machine; compare ratios within one run, not across
machines.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

from firmware_py.can_frames import FirmwareFrames
from firmware_py.controllers import ControllerKind
from firmware_py.firmware import FirmwareCore, FirmwareOutput
from hil.inprocess import run_inprocess
from hil.scenario import Scenario, load_scenario
from plant.driver import DriverPair
from plant.simulator import PlantSimulator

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


def controller_step_us(scenario: Scenario, kind: ControllerKind, calls: int = 3000) -> tuple[float, float]:
    """Mean step time [us] of the leader's and of follower 1's firmware for ``kind``."""
    from hil.fleet import firmware_config

    s = scenario.with_overrides(controller=kind)
    cores = [FirmwareCore(firmware_config(s, k)) for k in range(s.robot_count)]
    published = {k: c.initial_state() for k, c in enumerate(cores)}
    from firmware_py.firmware import WheelFeedbackSample

    results = []
    for k in (0, 1):
        core = cores[k]
        start = time.perf_counter()
        for tick in range(calls):
            # Wheels turning at ~4 rad/s: 40960 counts/rev * 4/2pi * 2 ms ~ 52 counts per tick.
            core.step(tick, tick * s.period_ns * 1e-9, WheelFeedbackSample(52 * tick, 50 * tick, 0.3, 0.28),
                      published)
        results.append((time.perf_counter() - start) / calls * 1e6)
    return results[0], results[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", help="scenario TOML (default: the embedded default)")
    parser.add_argument("--duration", type=float, help="override the scenario duration [s]")
    parser.add_argument("--breakdown-s", type=float, default=5.0,
                        help="simulated seconds of the instrumented run (default 5)")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    if args.duration:
        scenario = scenario.with_overrides(duration_s=args.duration)
    print(f"scenario {scenario.name}: {scenario.robot_count} robots, {scenario.control_rate_hz:.0f} Hz, "
          f"{scenario.duration_s:.0f} s")
    print("\nfirmware step time (FirmwareCore.step: estimator, neighbours, law), mean of 3000 calls:")
    for kind in ControllerKind:
        leader, follower = controller_step_us(scenario, kind)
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

    record = run_inprocess(scenario, progress=False)
    rtf = scenario.duration_s / record.wall_s
    print(f"\nin-process real-time factor: {rtf:.2f}x ({scenario.duration_s:.0f} s simulated in "
          f"{record.wall_s:.2f} s wall, {record.wall_s / scenario.ticks * 1e6:.0f} us per tick)")
    free_wall = run_without_control(scenario)
    print(f"ceiling, the same run with firmware steps that cost nothing: {scenario.duration_s / free_wall:.2f}x "
          f"({free_wall / scenario.ticks * 1e6:.0f} us per tick for plant, CAN frames, loop and exchange; "
          f"target {TARGET_FACTOR:.0f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
