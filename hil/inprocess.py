"""In-process mode: plant, drivers and every firmware in one process, wired by memory.

The wiring is the rig's, minus the transports: CAN frames pass as bytes
through the same codec, driver emulation and firmware frame adapter;
neighbour states pass through the same exchange schedule as in lockstep
(at tick k a firmware holds the states published at the latest exchange
tick before k). So a seed gives the same ground truth here and in the
lockstep rig.

With ``trace_dir`` (``formation-sil run --mode inprocess`` passes the run
directory) every firmware's view of each tick is recorded as the rig's
firmware record it (``hil.tracelog``: ``trace/robot<K>.trace``), so the
MCAP export of an in-process run has the same firmware channels.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.can_frames import FirmwareFrames
from firmware_py.firmware import FirmwareCore
from hil.fleet import build_plant, driver_config, firmware_config
from hil.progress import Progress
from hil.scenario import Scenario
from hil.tracelog import TraceWriter, trace_path
from plant.driver import DriverPair
from plant.simulator import truth_columns
from protocols.can_codec import RobotCanCodec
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


def run_inprocess(scenario: Scenario, progress: bool = True, trace_dir: Path | None = None) -> RunRecord:
    """Run ``scenario`` to its end in this process; with ``trace_dir``, write each firmware's trace
    into it (``trace_dir/trace/robot<K>.trace``, see ``hil.tracelog``).

    Raises
    ------
    OSError
        If a trace file cannot be written.
    """
    with ExitStack() as stack:
        traces = None if trace_dir is None else [
            stack.enter_context(TraceWriter(trace_path(trace_dir, k), k, scenario.period_ns))
            for k in range(scenario.robot_count)]
        return _run(scenario, progress, traces)


def _run(scenario: Scenario, progress: bool, traces: list[TraceWriter] | None) -> RunRecord:
    codec = RobotCanCodec.load_file()
    plant = build_plant(scenario)
    n = scenario.robot_count
    drivers = [DriverPair(codec, driver_config(scenario)) for _ in range(n)]
    frames = [FirmwareFrames(codec) for _ in range(n)]
    cores = [FirmwareCore(firmware_config(scenario, k)) for k in range(n)]
    published: dict[int, NeighbourState] = {k: core.initial_state() for k, core in enumerate(cores)}
    ticks, period_ns, every = scenario.ticks, scenario.period_ns, scenario.exchange_every
    truth = np.empty((ticks, 1 + 9 * n))
    applied = np.zeros((n, 2))
    if traces is not None:
        for k, trace in enumerate(traces):
            trace.published(0, published[k])
    bar = Progress(f"{scenario.name} [inprocess]", scenario.duration_s, enabled=progress)
    start = time.monotonic()
    for tick in range(ticks):
        now_ns = tick * period_ns
        t_s = cores[0].config.tick_time_s(tick)
        sample = plant.sense()
        counts, currents = sample.encoder_counts.tolist(), sample.currents_a.tolist()
        for k in range(n):
            for arb_id, data in drivers[k].feedback_frames(counts[k], currents[k]):
                frames[k].accept(arb_id, data)
            feedback = frames[k].feedback()
            assert feedback is not None  # both wheels were just delivered
            out = cores[k].step(tick, t_s, feedback, published)
            drivers[k].receive(*frames[k].voltage_frame(out.right_v, out.left_v), now_ns)
            applied[k] = drivers[k].output(now_ns)
            if traces is not None:
                traces[k].tick(cores[k], tick, now_ns, out, published)
        if tick % every == 0:
            # Exchange tick: the states reach the others for the next ticks (lockstep's schedule).
            published.update({k: core.published_state() for k, core in enumerate(cores)})
            if traces is not None:
                for k, trace in enumerate(traces):
                    trace.published(tick, published[k])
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
