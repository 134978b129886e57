"""In-process mode: plant, drivers and every firmware in one process, wired by memory.

The wiring is the rig's, minus the transports: CAN frames pass as bytes
through the same codec, driver emulation and firmware frame adapter (those
of the scenario's driver profile, so their resolutions and rates apply here
too: every frame the plant would send on a tick, status included);
neighbour states pass through the same exchange schedule as in lockstep
(at tick k a firmware holds the states published at the latest exchange
tick before k). So a seed gives the same ground truth here and in the
lockstep rig.

With ``trace_dir`` (``formation-sil run --mode inprocess`` passes the run
directory) every firmware's view of each tick is recorded as the rig's
firmware record it (``runtime.tracelog``: ``trace/robot<K>.trace``), so the
MCAP export of an in-process run has the same firmware channels.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.driver_watch import DriverWatch
from firmware_py.feedback_gate import FeedbackGate
from firmware_py.firmware import FirmwareCore
from hil.progress import Progress
from plant.simulator import truth_columns
from protocols.neighbour import NeighbourState
from runtime.driver_profiles import driver_profile
from runtime.faults import CanFaults, DriverFaultSchedule, NeighbourFaults
from runtime.fleet import build_plant, firmware_config
from runtime.scenario import RIG_ONLY_FAULTS, Scenario, ScenarioError
from runtime.tracelog import TraceWriter, trace_path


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
    faults: dict[str, Any] = field(default_factory=dict)  # what was injected and detected (hil.fault_report)


class _FaultedExchange:
    """The neighbour exchange with injected faults: each receiver picks, as a lockstep firmware
    does (``NeighbourTable.pick``), the latest state it may use of each sender's recent ones."""

    def __init__(self, scenario: Scenario, published: dict[int, NeighbourState]) -> None:
        self.n = scenario.robot_count
        self.period_ns, self.every = scenario.period_ns, scenario.exchange_every
        depth = NeighbourFaults.history_needed(scenario)
        self.history = {k: deque([s], maxlen=depth) for k, s in published.items()}
        self.faults = [NeighbourFaults(scenario, k) for k in range(self.n)]
        self._picked: list[tuple[int, dict[int, NeighbourState]] | None] = [None] * self.n

    def publish(self, states: dict[int, NeighbourState]) -> None:
        for j, state in states.items():
            self.history[j].append(state)
            for k in range(self.n):
                if k != j:
                    self.faults[k].count(j, state.stamp_ns)

    def states_for(self, receiver: int, tick: int) -> dict[int, NeighbourState]:
        required = -self.period_ns if tick == 0 else ((tick - 1) // self.every) * self.every * self.period_ns
        picked = self._picked[receiver]
        if picked is not None and picked[0] == required:
            return picked[1]
        usable = self.faults[receiver].usable
        table = {}
        for j, history in self.history.items():
            if j == receiver:
                continue
            eligible = [s for s in history if s.stamp_ns <= required and usable(j, s.stamp_ns, required)]
            if eligible:
                table[j] = eligible[-1]
        self._picked[receiver] = (required, table)
        return table


def check_inprocess(scenario: Scenario) -> None:
    """Refuse a scenario that injects a fault only the rig's processes can have (``crash``).

    Raises
    ------
    ScenarioError
        Naming the fault's key.
    """
    rig_only = [f for f in scenario.faults if f.kind in RIG_ONLY_FAULTS]
    if rig_only:
        raise ScenarioError(f"scenario key 'faults[{rig_only[0].index}].kind' = \"{rig_only[0].kind}\" needs "
                            "the rig's processes (--mode lockstep), not --mode inprocess")


def run_inprocess(scenario: Scenario, progress: bool = True, trace_dir: Path | None = None) -> RunRecord:
    """Run ``scenario`` to its end in this process; with ``trace_dir``, write each firmware's trace
    into it (``trace_dir/trace/robot<K>.trace``, see ``runtime.tracelog``).

    Raises
    ------
    ScenarioError
        If the scenario injects a fault that needs the rig's processes (``check_inprocess``).
    OSError
        If a trace file cannot be written.
    """
    check_inprocess(scenario)
    with ExitStack() as stack:
        traces = None if trace_dir is None else [
            stack.enter_context(TraceWriter(trace_path(trace_dir, k), k, scenario.period_ns))
            for k in range(scenario.robot_count)]
        return _run(scenario, progress, traces)


def _run(scenario: Scenario, progress: bool, traces: list[TraceWriter] | None) -> RunRecord:
    profile = driver_profile(scenario)
    codec = profile.codec()
    plant = build_plant(scenario)
    n = scenario.robot_count
    drivers = [profile.plant_drivers(codec, k, n) for k in range(n)]
    frames = [profile.firmware_frames(codec) for _ in range(n)]
    cores = [FirmwareCore(firmware_config(scenario, k)) for k in range(n)]
    published: dict[int, NeighbourState] = {k: core.initial_state() for k, core in enumerate(cores)}
    can_faults = CanFaults.for_scenario(scenario)
    exchange = _FaultedExchange(scenario, published) if NeighbourFaults.for_robot(scenario, 0) else None
    gates = [FeedbackGate(core.config.period_s) for core in cores]  # as a lockstep firmware takes feedback
    driver_faults = DriverFaultSchedule(scenario)
    watches = [DriverWatch() for _ in range(n)]
    stale_ticks = [0] * n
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
        speeds = sample.wheel_speeds_rad_s.tolist()
        for k in range(n):
            if not scenario.faults:
                for arb_id, data in drivers[k].tick_frames(tick, now_ns, counts[k], currents[k], speeds[k]):
                    frames[k].accept(arb_id, data)
                feedback = frames[k].feedback()
                assert feedback is not None  # both wheels were delivered (at tick 0, and held since)
                neighbours = published
                out = cores[k].step(tick, t_s, feedback, neighbours)
                for arb_id, data in frames[k].command_frames(out.right_v, out.left_v):
                    drivers[k].receive(arb_id, data, now_ns)
            else:
                if driver_faults:
                    drivers[k].set_over_current(driver_faults.over_current(k, tick))
                sent = drivers[k].tick_frames(tick, now_ns, counts[k], currents[k], speeds[k])
                for arb_id, data in (sent if can_faults is None else can_faults[k].to_firmware(tick, sent)):
                    gates[k].arrived(frames[k].accept(arb_id, data))
                change = watches[k].update(frames[k].stats.driver_faults)
                if change is not None:
                    cores[k].set_hold(change)  # hold while the drivers report an over-current
                neighbours = published if exchange is None else exchange.states_for(k, tick)
                feedback, feedback_dt_s = gates[k].take(tick, frames[k].feedback())
                out = cores[k].step(tick, t_s, feedback, neighbours, feedback_dt_s=feedback_dt_s)
                if cores[k].lost_neighbours:
                    stale_ticks[k] += 1
                command = frames[k].command_frames(out.right_v, out.left_v)
                for arb_id, data in (command if can_faults is None else can_faults[k].to_driver(tick, command)):
                    drivers[k].receive(arb_id, data, now_ns)
            applied[k] = drivers[k].output(now_ns)
            if traces is not None:
                traces[k].tick(cores[k], tick, now_ns, out, neighbours)
        if tick % every == 0:
            # Exchange tick: the states reach the others for the next ticks (lockstep's schedule).
            states = {k: core.published_state() for k, core in enumerate(cores)}
            published.update(states)
            if exchange is not None:
                exchange.publish(states)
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
    record = RunRecord(scenario=scenario, mode="inprocess", truth=truth, columns=truth_columns(n),
                       wall_s=wall,
                       firmware_stats=[{"bad_frames": f.stats.bad_frames, "out_of_sequence": f.stats.out_of_sequence,
                                        "output_digest": core.output_digest}
                                       for f, core in zip(frames, cores, strict=True)])
    if scenario.faults:
        record.faults = {
            "can": None if can_faults is None else [c.stats.as_dict() for c in can_faults],
            "neighbour": None if exchange is None else [dataclasses.asdict(f.stats) for f in exchange.faults],
            "firmware": [{"bad_frames": f.stats.bad_frames, "out_of_sequence_frames": f.stats.out_of_sequence,
                          "stale_neighbour_ticks": stale_ticks[k], "held_feedback_ticks": gates[k].held_ticks,
                          "neighbours_given_up": []}
                         for k, f in enumerate(frames)],
            "drivers": [{"rejected_commands": d.rejected_commands, "watchdog_trips": d.watchdog_trips,
                         "over_current_trips": d.over_current_trips} for d in drivers],
            "over_current_holds": [w.episodes for w in watches],
            "restarts": [0] * n,
        }
    return record
