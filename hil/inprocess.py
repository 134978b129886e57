"""In-process mode: plant, drivers and every firmware in one process, wired by memory.

The wiring is the rig's, minus the transports: CAN frames pass as bytes
through the same codec, driver emulation and firmware frame adapter (those
of the scenario's driver profile, so their resolutions and rates apply here
too: every frame the plant would send on a tick, status included);
neighbour states pass through the same exchange schedule as in lockstep
(at tick k a firmware holds the states published at the latest exchange
tick before k). So a seed gives the same ground truth here and in the
lockstep rig.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_py.firmware import FirmwareCore
from hil.driver_profiles import driver_profile
from hil.fleet import build_plant, firmware_config
from hil.progress import Progress
from hil.scenario import Scenario
from plant.simulator import truth_columns
from protocols.neighbour import NeighbourState


@dataclass
class RunRecord:
    """What a run produced: ground truth and the firmware's own counts."""

    scenario: Scenario
    mode: str
    truth: np.ndarray  # (ticks, 1 + 9 n), columns truth_columns(n)
    columns: list[str]
    wall_s: float
    timing: dict[str, Any] = field(default_factory=dict)
    firmware_stats: list[dict[str, Any]] = field(default_factory=list)


def run_inprocess(scenario: Scenario, progress: bool = True) -> RunRecord:
    """Run ``scenario`` to its end in this process."""
    profile = driver_profile(scenario)
    codec = profile.codec()
    plant = build_plant(scenario)
    n = scenario.robot_count
    drivers = [profile.plant_drivers(codec) for _ in range(n)]
    frames = [profile.firmware_frames(codec) for _ in range(n)]
    cores = [FirmwareCore(firmware_config(scenario, k)) for k in range(n)]
    published: dict[int, NeighbourState] = {k: core.initial_state() for k, core in enumerate(cores)}
    ticks, period_ns, every = scenario.ticks, scenario.period_ns, scenario.exchange_every
    truth = np.empty((ticks, 1 + 9 * n))
    applied = np.zeros((n, 2))
    bar = Progress(f"{scenario.name} [inprocess]", scenario.duration_s, enabled=progress)
    start = time.monotonic()
    for tick in range(ticks):
        now_ns = tick * period_ns
        t_s = cores[0].config.tick_time_s(tick)
        sample = plant.sense()
        counts, currents = sample.encoder_counts.tolist(), sample.currents_a.tolist()
        speeds = sample.wheel_speeds_rad_s.tolist()
        for k in range(n):
            for arb_id, data in drivers[k].tick_frames(tick, now_ns, counts[k], currents[k], speeds[k]):
                frames[k].accept(arb_id, data)
            feedback = frames[k].feedback()
            assert feedback is not None  # both wheels were delivered (at tick 0, and held since)
            out = cores[k].step(tick, t_s, feedback, published)
            for arb_id, data in frames[k].command_frames(out.right_v, out.left_v):
                drivers[k].receive(arb_id, data, now_ns)
            applied[k] = drivers[k].output(now_ns)
        if tick % every == 0:
            # Exchange tick: the states reach the others for the next ticks (lockstep's schedule).
            published.update({k: core.published_state() for k, core in enumerate(cores)})
        plant.truth_row(applied, out=truth[tick])
        plant.step(applied)
        if tick % 500 == 0:
            bar.update(t_s)
    bar.update(scenario.duration_s)
    bar.close()
    wall = time.monotonic() - start
    return RunRecord(scenario=scenario, mode="inprocess", truth=truth, columns=truth_columns(n),
                     wall_s=wall,
                     firmware_stats=[{"bad_frames": f.stats.bad_frames, "out_of_sequence": f.stats.out_of_sequence,
                                      "output_digest": core.output_digest}
                                     for f, core in zip(frames, cores, strict=True)])
