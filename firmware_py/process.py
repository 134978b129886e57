"""One robot's firmware as its own process: CAN port, Zenoh link, pose estimate, control law.

    python -m firmware_py.process --robot 2 --scenario run/scenario.toml --run-dir run \\
        --mode lockstep --router-port 7447 --can-port 29536

The loop reads like a sentence (house style 10): take the latest frames
and neighbour states, call ``FirmwareCore.step`` (pure), send the voltage
frame, publish the state on exchange ticks, record timing.

Lockstep: driven by SYNC(k) from the plant; before computing tick k it
waits until it holds the state of the latest exchange tick before k of
every live robot it needs — at k = 0 the whole fleet's start states, then
its partners and the robots in the cells around its own (spatial
subscriptions, see ``firmware_py.neighbour_table``) — and uses exactly those, so runs
are deterministic. Real time: its own loop on absolute deadlines from
the moment SYNC(0) arrives, using the latest feedback and neighbour states.
Records its own view of every tick in ``trace/robot<k>.trace`` as it goes
(``runtime.tracelog``: estimate, formation errors, voltages, the neighbour
states it was handed and the state it published), and writes
``timing/robot<k>.json`` at the end.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import zenoh

from firmware_py.driver_watch import DriverWatch
from firmware_py.feedback_gate import FeedbackGate
from firmware_py.firmware import FirmwareCore, FirmwareOutput, WheelFeedbackSample
from firmware_py.ground_link import GroundLink, gain_parameters
from firmware_py.mavlink_port import UdpMavlinkPort
from firmware_py.mavlink_vehicle import MavlinkConfig
from firmware_py.neighbour_link import NeighbourLink, PresenceWatcher, announce_ready
from firmware_py.neighbour_table import NeighbourTable
from protocols.can_codec import Sync, wrap_int32
from protocols.neighbour import NeighbourState
from runtime.canbus import (
    RAW_HOLD_OFF_S,
    Frame,
    FrameReader,
    open_bus,
    quiet_socketcand_client_logs,
    send_frames,
)
from runtime.clock import (
    FleetSlot,
    PeriodicLoop,
    PhaseRule,
    SampleAnchor,
    mavlink_signing_epoch_10us,
    monotonic_ns,
    monotonic_of_stamp,
    sleep_until_ns,
    thread_cpu_ns,
    wall_clock_ns,
)
from runtime.driver_profiles import driver_profile
from runtime.faults import CRASH_EXIT_CODE, CrashSchedule, NeighbourFaults
from runtime.fleet import firmware_config
from runtime.realtime import apply_or_exit
from runtime.rigargs import RigArgs, StopRequest, parse_rig_args
from runtime.scenario import GAIN_KEYS, load_scenario
from runtime.timing import CpuSections, LatencyStats
from runtime.tracelog import TraceWriter, trace_path
from runtime.zenoh_setup import open_client

NEIGHBOUR_WAIT_S = 5.0  # lockstep: a neighbour silent this long (wall) is given up as dead
IDLE_EXIT_S = 10.0  # no SYNC this long beyond what the plant itself may wait: the plant is gone, stop
MAVLINK_SERVICE_HZ = 100.0  # how often the ground link is serviced (simulated time)
# A real-time cycle's CPU, by section (timing/robotK.json "cpu_per_cycle_us"): sleeping and waking;
# reading the bus (frames decoded, the wait for a late sample); watching the drivers and taking the
# neighbours' states; the control law; the command frames out; the trace; publishing this robot's
# state (every exchange tick); the MAVLink ground link (at MAVLINK_SERVICE_HZ).
CYCLE_SECTIONS = ("wake", "can_in", "neighbours_in", "law", "can_out", "trace", "neighbours_out", "mavlink")


class FirmwareProcess:
    """Wires one robot's ports (CAN bus, Zenoh) to its ``FirmwareCore``.

    ``bus`` and ``session``: ports opened by the caller (``firmware_py.standalone``: any bus,
    any router); by default the rig's, from ``args``.
    """

    def __init__(self, args: RigArgs, bus: can.BusABC | None = None, session: zenoh.Session | None = None) -> None:
        assert args.robot is not None
        self.args = args
        self.robot = args.robot
        self.scenario = load_scenario(args.scenario)
        self.config = firmware_config(self.scenario, self.robot)
        self.crashes = CrashSchedule(self.scenario)
        self.crash = self.crashes.of(self.robot)
        self.joined_ns = -self.config.period_ns  # the first stamp this life may use (later after a restart)
        self.resumed_from: dict[str, Any] | None = None  # the checkpoint a restarted firmware resumed from
        self.core = self._restarted_core() if args.restart else FirmwareCore(self.config)
        self.gate = FeedbackGate(self.config.period_s) if self.resumed_from is None else FeedbackGate(
            self.config.period_s, int(self.resumed_from["tick"]),
            WheelFeedbackSample(*self.resumed_from["counts"], 0.0, 0.0))  # lockstep: complete feedback only
        profile = driver_profile(self.scenario)  # the drivers' protocol: frame ids, codec, frame handling
        self.codec = profile.codec()
        self.frames = profile.firmware_frames(self.codec)
        quiet_socketcand_client_logs()
        self.bus = open_bus(args.bus_config(self.robot)) if bus is None else bus
        self._bus_opened_ns = monotonic_ns()
        self.reader = FrameReader(self.bus)  # every frame waiting in one read (runtime.canbus)
        self._backlog: list[Frame] = []  # read with a SYNC, after it: the next call's
        self.session = open_client(args.router_port, credential=args.zenoh_credential()) if session is None else session
        self.link = NeighbourLink(self.session, self.robot, reliable=args.mode == "lockstep",
                                  cell_size_m=self.scenario.bounds.l_max_m)
        self.presence = PresenceWatcher(self.session)
        # Injected neighbour faults (runtime.faults) filter what a pick may use; the link still carries every state.
        self.neighbour_faults = NeighbourFaults.for_robot(self.scenario, self.robot)
        self.neighbours = NeighbourTable(
            self.config.peer_ids, self.scenario.bounds.l_max_m,
            history=NeighbourFaults.history_needed(self.scenario) if self.neighbour_faults else 0,
            usable=self._usable() if self.neighbour_faults or args.restart else None,
            expected=self._expected if self.crashes.crashes or args.restart else None)
        self.stale_neighbour_ticks = 0  # ticks with a partner's state lost (stale or never received)
        self.driver_watch = DriverWatch()
        self.compute = LatencyStats()
        self.neighbour_wait = LatencyStats()  # lockstep: waiting for and picking the neighbour states
        self.can_send = LatencyStats()
        self.feedback_to_voltage = LatencyStats()
        self.wake_lateness = LatencyStats()
        self.ground = self._ground_link(args)
        self.mavlink_time = LatencyStats()
        # the fleet takes turns (as runtime.clock.FleetSlot): robot k first at k / (n * rate)
        self._next_ground_s = self.robot / (self.scenario.robot_count * MAVLINK_SERVICE_HZ)
        self.ticks_done = 0
        self.overruns = self.skipped = 0
        self.stale_cycles = 0  # real time: cycles without a new plant sample
        self.rig_late_feedback = 0  # real time: on-time cycles whose sample the rig had not delivered by its deadline
        self.feedback_wait = LatencyStats()  # real time: a cycle waiting for its sample (runtime.clock.PhaseRule)
        self._feedback_rx_ns = 0
        self._sync_stamp_s: float | None = None  # the bus's receive time stamp of the last SYNC taken [s, wall]
        self._sync_tick: int | None = None  # real time: the tick of that SYNC, until the anchor took it
        self.ready_token: object | None = None  # the start-up barrier's liveliness token, held while running
        self.loop_cpu_s = 0.0  # CPU time of this process (all threads) over the control loop
        self.trace = TraceWriter(trace_path(args.run_dir, self.robot), self.robot, self.config.period_ns)
        self.trace_cpu = LatencyStats()  # CPU time of recording each tick in the trace
        self.cycle_cpu = CpuSections(CYCLE_SECTIONS, thread_cpu_ns)  # real time: where a cycle's CPU goes
        self.cycles = 0  # real time: cycles the loop went through (computed or not)

    def settle_bus(self) -> None:
        """Before the start-up barrier: on the userspace medium, wait out the hold-off on a new client's
        frames (``runtime.canbus.RAW_HOLD_OFF_S``). The last firmware to start announced itself ready
        within it, and the medium held SYNC(0) and the first samples from it: measured here, 30-42 ms
        late, one firmware per real-time run, its first 18-32 cycles skipped."""
        if self.args.bus_config(self.robot).interface == "socketcand":
            sleep_until_ns(self._bus_opened_ns + round(RAW_HOLD_OFF_S * 1e9))

    def _watch_drivers(self) -> None:
        """Hold while the drivers report an over-current, and tell the ground station."""
        change = self.driver_watch.update(self.frames.stats.driver_faults)
        if change is None:
            return
        self.core.set_hold(change)
        what = "an over-current: holding" if change else "no over-current: resuming"
        print(f"robot {self.robot}: drivers report {what} at tick {self.ticks_done}", file=sys.stderr, flush=True)
        if self.ground is not None:
            self.ground.motor_fault = change
            self.ground.announce("Motor driver over-current: holding" if change else "Motor driver fault cleared",
                                 critical=change)

    # ----- injected crash and restart (runtime.faults.CrashSchedule) -----
    def _checkpoint_path(self) -> Path:
        return self.args.run_dir / "state" / f"robot{self.robot}.json"

    def _restarted_core(self) -> FirmwareCore:
        """A firmware restarted after a crash: pose and encoder counts from its checkpoint, the law
        built from the fleet's start states (known from the configuration, as on the first start)."""
        checkpoint = json.loads(self._checkpoint_path().read_text())
        self.resumed_from = checkpoint
        pose, counts = checkpoint["pose"], checkpoint["counts"]
        self.config = dataclasses.replace(self.config, initial_pose=(pose[0], pose[1], pose[2]),
                                          initial_counts=(counts[0], counts[1]))
        core = FirmwareCore(self.config)
        start = {j: FirmwareCore(firmware_config(self.scenario, j)).initial_state()
                 for j in range(self.scenario.robot_count)}
        core.build_controller(start)
        levels = getattr(core.controller, "levels", None)  # the paper's law: its adaptive weights
        if levels is not None and checkpoint.get("weights") is not None:
            levels.weights[:] = np.array(checkpoint["weights"])
        return core

    def _write_checkpoint(self, tick: int, feedback: WheelFeedbackSample) -> None:
        """What a robot keeps in non-volatile memory: its pose estimate after ``tick``, the counts it used
        and the adaptive law's weights (learnt over the run: a law that starts them again from zero
        beside a fleet in motion saturated its wheels for the rest of a 60 s run)."""
        est = self.core.own.estimate
        levels = getattr(self.core.controller, "levels", None)
        path = self._checkpoint_path()
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"tick": tick, "pose": [est.x_m, est.y_m, est.theta_rad],
                                   "counts": [feedback.counts_right, feedback.counts_left],
                                   "weights": None if levels is None else levels.weights.tolist()}))
        os.replace(tmp, path)

    def _crash_now(self) -> None:
        """The injected crash: a hard fault (no clean-up, no goodbye on any bus); what this life
        counted goes to timing/robot<k>_crashed.json for the record."""
        print(f"robot {self.robot}: injected crash at tick {self.ticks_done}", file=sys.stderr, flush=True)
        try:
            self.write_timing(suffix="_crashed")
        finally:
            os._exit(CRASH_EXIT_CODE)

    def _usable(self) -> Callable[[int, int, int], bool]:
        faults = self.neighbour_faults

        def usable(j: int, stamp_ns: int, required_ns: int) -> bool:
            # A restarted firmware uses no state older than its new life (what it heard before
            # its first tick depends on when it subscribed).
            return stamp_ns >= self.joined_ns and (faults is None or faults.usable(j, stamp_ns, required_ns))
        return usable

    def _expected(self, j: int, required_ns: int) -> bool:
        """Lockstep: whether to wait for robot j's state stamped ``required_ns`` (a crashed robot
        publishes none while down; a restarted firmware waits for none from before its new life)."""
        return required_ns >= self.joined_ns and self.crashes.publishes(j, required_ns)

    def _ground_link(self, args: RigArgs) -> GroundLink | None:
        settings = self.scenario.mavlink
        if args.mavlink_port is None or not settings.enabled:
            return None
        config = MavlinkConfig(
            system_id=self.robot + 1, heartbeat_hz=settings.heartbeat_hz, position_hz=settings.position_hz,
            status_hz=settings.status_hz, origin_lat_deg=settings.origin_lat_deg,
            origin_lon_deg=settings.origin_lon_deg, origin_alt_m=settings.origin_alt_m,
            signing_key=settings.signing_key, is_leader=self.config.is_leader,
            signing_timestamp_offset_10us=mavlink_signing_epoch_10us() if settings.signing_key else 0,
        )
        ranges = {gain: (float(key.low), float(key.high), key.unit) for gain, key in GAIN_KEYS.items()
                  if key.low is not None and key.high is not None}
        return GroundLink(self.core, UdpMavlinkPort(ground_port=args.mavlink_port), config,
                          gain_parameters(self.core, ranges))

    def _service_ground(self, t_s: float) -> None:
        """MAVLink at up to ``MAVLINK_SERVICE_HZ``, after the voltage frame went out, never blocking:
        it never delays the command (telemetry rates are at most tens of hertz)."""
        if self.ground is None or t_s < self._next_ground_s:
            return
        self._next_ground_s = t_s + 1.0 / MAVLINK_SERVICE_HZ - 1e-9
        start = monotonic_ns()
        if self.frames.stats.bus_voltage_v is not None:
            self.ground.bus_voltage_v = self.frames.stats.bus_voltage_v
        self.ground.service(t_s)
        self.mavlink_time.add(monotonic_ns() - start)

    # ----- ports -----
    def _record(self, tick: int, out: FirmwareOutput, neighbours: dict[int, NeighbourState]) -> None:
        """Lockstep: the tick into the trace, after its voltage frame went out (real time charges the
        trace's CPU to its cycle section "trace" and takes the same figure from it)."""
        start = thread_cpu_ns()  # CPU time: the wall time right after a CAN send is mostly preemption
        self.trace.tick(self.core, tick, tick * self.config.period_ns, out, neighbours)
        self.trace_cpu.add(thread_cpu_ns() - start)

    def _publish_state(self, tick: int, state: NeighbourState) -> None:
        self._publish(state)
        self.trace.published(tick, state)

    def _publish(self, state: NeighbourState) -> None:
        """Publish; from the first state after tick 0 on, and whenever this robot changes cells,
        watch the cells around its own and its partners (spatial subscriptions, see
        ``firmware_py.neighbour_table``)."""
        cell_before = self.link.cell
        self.link.publish(state)
        if self.core.controller is not None and (self.link.watching_all or self.link.cell != cell_before):
            assert self.link.cell is not None
            cells = self.neighbours.watch(self.link.cell, self.core.partner_ids)
            self.link.watch_area(cells, self.core.partner_ids)

    def _note_departures(self) -> None:
        _appeared, gone = self.presence.poll()
        for j in gone:
            if self.crashes.of(j) is not None:
                continue  # an injected crash: the schedule, not the token, says when it is back
            if j in self.neighbours.peers and j not in self.neighbours.dead:
                self.neighbours.dead.add(j)
                print(f"robot {self.robot}: neighbour {j} left (liveliness lost)", file=sys.stderr, flush=True)

    def _states_for(self, tick: int) -> dict[int, NeighbourState]:
        """Lockstep: wait for, then pick, the states of the exchange before ``tick`` of every
        robot the table awaits. Between exchanges the same pick serves and Zenoh is not touched."""
        period, every = self.config.period_ns, self.scenario.exchange_every
        required = -period if tick == 0 else ((tick - 1) // every) * every * period
        table = self.neighbours
        if table.picked_for(required):
            return table.pick(required)
        give_up = time.monotonic() + NEIGHBOUR_WAIT_S
        while True:
            table.store(self._received(self.link.poll()))
            self._note_departures()
            missing = table.missing(required)
            if not missing:
                break
            if time.monotonic() > give_up:
                print(f"robot {self.robot}: no state from {missing} for tick {tick}; treating them as lost",
                      file=sys.stderr, flush=True)
                table.dead.update(missing)
                break
            table.store(self._received(self.link.wait(0.2)))
        return table.pick(required)

    def _received(self, states: list[NeighbourState]) -> list[NeighbourState]:
        """Count, with injected neighbour faults, what this robot's receive path will hide or delay."""
        if self.neighbour_faults is not None:
            for s in states:
                self.neighbour_faults.count(s.robot_id, s.stamp_ns)
        return states

    def _latest_states(self, tick: int) -> dict[int, NeighbourState]:
        self.neighbours.store(self._received(self.link.poll()))
        return self.neighbours.latest(tick * self.config.period_ns)

    def _take_frames(self, timeout_s: float) -> Sync | None:
        """Lockstep: read frames until a SYNC arrives (returned) or the bus is quiet for ``timeout_s``."""
        while True:
            frames, self._backlog = self._backlog or self.reader.wait(timeout_s), []
            if not frames:
                return None
            for index, (arb, data, stamp) in enumerate(frames):
                decoded = self.frames.accept(arb, data)
                if isinstance(decoded, Sync):
                    self._sync_stamp_s = stamp
                    self._backlog = frames[index + 1:]
                    return decoded
                self.gate.arrived(decoded)
                if self.frames.is_feedback(decoded):
                    self._feedback_rx_ns = monotonic_ns()

    def _accept(self, frames: list[Frame]) -> None:
        """Real time: take ``frames`` in order; the latest complete tick is then the newest one. A
        SYNC's receive stamp is kept (``_sync_stamp_s``, its tick ``_sync_tick``) for the anchor."""
        for arb, data, stamp in frames:
            decoded = self.frames.accept(arb, data)
            if isinstance(decoded, Sync):
                self._sync_tick, self._sync_stamp_s = decoded.tick, stamp
            elif self.frames.is_feedback(decoded):
                self._feedback_rx_ns = monotonic_ns()

    def _drain_frames(self) -> None:
        """Real time: take every frame waiting."""
        backlog, self._backlog = self._backlog, []
        self._accept(backlog + self.reader.drain())

    def _await_sample(self, rule: PhaseRule, anchor_ns: int, cycle: int) -> None:
        """Real time, the phase rule: a cycle whose sample (plant tick ``cycle``) is not complete yet waits
        for it until its feedback deadline; not there by then, and the cycle was on time: the rig's miss."""
        synced = self.frames.synced_sample
        if synced is not None and rule.behind(cycle, synced[0]) == 0:
            return
        until = rule.feedback_deadline_ns(anchor_ns, cycle)
        start = now = monotonic_ns()
        while now < until:
            frames = self.reader.wait((until - now) * 1e-9)
            if not frames:
                break
            self._accept(frames)
            synced = self.frames.synced_sample
            if synced is not None and rule.behind(cycle, synced[0]) == 0:
                self.feedback_wait.add(monotonic_ns() - start)
                return
            now = monotonic_ns()
        if start < until:
            self.rig_late_feedback += 1

    def _follow_anchor(self, anchor: SampleAnchor, cycle: int) -> int:
        """Real time: the SYNC taken last (if not yet) into ``anchor``, at its receive stamp on the
        monotonic clock; returns how far the anchor moved [ns] (0 without a new SYNC or stamp)."""
        tick, stamp = self._sync_tick, self._sync_stamp_s
        self._sync_tick = None
        if tick is None or not stamp:
            return 0
        index = cycle - wrap_int32(cycle - tick)  # SYNC carries the tick modulo 2^32: its full index near the cycle's
        before = anchor.anchor_ns
        return anchor.observe(index, monotonic_of_stamp(round(stamp * 1e9), wall_clock_ns(), monotonic_ns())) - before

    def _send(self, right_v: float, left_v: float) -> None:
        extended = self.codec.is_extended
        send_frames(self.bus, [(arb, data, extended(arb))
                               for arb, data in self.frames.command_frames(right_v, left_v, enable=self.core.armed)])
        if self._feedback_rx_ns:
            self.feedback_to_voltage.add(monotonic_ns() - self._feedback_rx_ns)

    # ----- loops -----
    def run_lockstep(self) -> None:
        ticks, every = self.scenario.ticks, self.scenario.exchange_every
        expected = 0
        idle_since = time.monotonic()
        # Until SYNC(0) the plant may still be starting (it waits as long at its own barrier). After
        # it, the plant may wait command_timeout_s in one tick for each robot that fell silent in it.
        idle_limit_s = max(IDLE_EXIT_S, self.args.ready_timeout_s)
        running_limit_s = IDLE_EXIT_S + self.scenario.robot_count * self.args.command_timeout_s
        while expected < ticks and not StopRequest.requested:
            sync = self._take_frames(timeout_s=0.5)
            if sync is None:
                if time.monotonic() - idle_since > idle_limit_s:
                    print(f"robot {self.robot}: no SYNC for {idle_limit_s:.0f} s, stopping", file=sys.stderr)
                    return
                continue
            idle_since, idle_limit_s = time.monotonic(), running_limit_s
            if self.resumed_from is not None and expected == 0:  # restarted: this life starts at this SYNC
                assert self.crash is not None and self.crash.restart_tick is not None
                if sync.tick < self.crash.restart_tick:
                    continue  # a tick of the gap (the plant runs on without us): not ours to compute
                expected = sync.tick
                self.joined_ns = expected * self.config.period_ns
            tick = expected  # SYNC carries the tick mod 2^32: keep the full count here
            if sync.tick != tick & 0xFFFF_FFFF:
                print(f"robot {self.robot}: SYNC({sync.tick}) while expecting {tick}", file=sys.stderr)
            if self.crash is not None and tick == self.crash.tick and not self.args.restart:
                self._crash_now()
            if tick == 0:
                self._publish_state(0, self.core.initial_state())
            self._watch_drivers()
            t0 = monotonic_ns()
            neighbours = self._states_for(tick)
            feedback, feedback_dt_s = self.gate.take(tick, self.frames.feedback())
            t1 = monotonic_ns()
            out = self.core.step(tick, self.config.tick_time_s(tick), feedback, neighbours,
                                 feedback_dt_s=feedback_dt_s)
            t2 = monotonic_ns()
            self.stale_neighbour_ticks += bool(self.core.lost_neighbours)
            self._send(out.right_v, out.left_v)
            self.neighbour_wait.add(t1 - t0)
            self.compute.add(t2 - t1)
            self.can_send.add(monotonic_ns() - t2)
            self._record(tick, out, neighbours)
            if tick % every == 0:
                self._publish_state(tick, self.core.published_state())
                if self.crash is not None and not self.args.restart:
                    self._write_checkpoint(tick, feedback)
            self._service_ground(self.config.tick_time_s(tick))
            expected += 1
            self.ticks_done = expected

    def run_realtime(self) -> None:
        ticks, every, period = self.scenario.ticks, self.scenario.exchange_every, self.config.period_ns
        self._publish_state(0, self.core.initial_state())
        while not StopRequest.requested:  # the plant's SYNC(0) starts the clock
            sync = self._take_frames(timeout_s=0.5)
            if sync is not None and sync.tick == 0:
                break
        synced = self.frames.synced_sample
        if synced is not None and synced[0] == 0 and synced[1] is not None:
            self.core.start(synced[1])  # where the robot was placed, however late cycle 0 runs
        # The phase rule (runtime.clock.PhaseRule): cycle k an eighth of a period (and this robot's share
        # of three more) after sample k is due, waiting for it if it is late, up to its feedback deadline.
        # sample 0 arrived: when its SYNC reached the bus (its receive stamp), not when we read it;
        # then the floor of the later samples' deliveries (runtime.clock.SampleAnchor)
        stamp = self._sync_stamp_s
        anchor = SampleAnchor(period, monotonic_of_stamp(None if not stamp else round(stamp * 1e9),
                                                         wall_clock_ns(), monotonic_ns()))
        rule = PhaseRule.for_robot(period, self.robot, self.scenario.robot_count)
        exchange = FleetSlot.for_robot(every, self.robot, self.scenario.robot_count)  # the fleet takes turns
        loop = PeriodicLoop(period, start_ns=rule.deadline_ns(anchor.anchor_ns, 0))
        last_tick = -1
        last_sample = None  # plant tick of the feedback used last (its SYNC follows it)
        cpu = self.cycle_cpu
        cpu.restart()
        for tick, deadline_ns, wake_ns in loop:
            if tick >= ticks or StopRequest.requested:
                break
            cpu.mark("wake")  # since the last cycle's end: the sleep's system calls and the wake-up
            self.cycles += 1
            self.wake_lateness.add(wake_ns - deadline_ns)
            self._drain_frames()
            self._await_sample(rule, anchor.anchor_ns, tick)
            loop.shift(self._follow_anchor(anchor, tick))  # the grid stays on the delivery's floor
            cpu.mark("can_in")
            synced = self.frames.synced_sample  # the latest complete tick: both wheels, then its SYNC
            if synced is None:
                continue
            sample_tick, feedback = synced
            if feedback is None:
                continue
            if sample_tick == last_sample:
                # No new plant sample since the last cycle: running the law on stale feedback
                # would integrate stale errors. Send nothing; if this lasts, the driver's
                # watchdog zeroes the voltage.
                self.stale_cycles += 1
                continue
            sample_dt = None if last_sample is None else ((sample_tick - last_sample) & 0xFFFF_FFFF) * period * 1e-9
            last_sample = sample_tick
            self._watch_drivers()
            neighbours = self._latest_states(tick)
            cpu.mark("neighbours_in")
            start = monotonic_ns()
            out = self.core.step(tick, self.config.tick_time_s(tick), feedback, neighbours,
                                 dt_s=(tick - last_tick) * period * 1e-9 if last_tick >= 0 else None,
                                 feedback_dt_s=sample_dt)
            self.compute.add(monotonic_ns() - start)
            self.stale_neighbour_ticks += bool(self.core.lost_neighbours)
            cpu.mark("law")
            self._send(out.right_v, out.left_v)
            cpu.mark("can_out")
            self.trace.tick(self.core, tick, tick * period, out, neighbours)
            self.trace_cpu.add(cpu.mark("trace"))  # the section is the trace's CPU: one clock read for both
            if exchange.due(tick, last_tick):
                self._publish_state(tick, self.core.published_state())
            cpu.mark("neighbours_out")
            self._service_ground(self.config.tick_time_s(tick))
            cpu.mark("mavlink")
            last_tick = tick
            self.ticks_done = tick + 1
        self.overruns, self.skipped = loop.overruns, loop.skipped

    def write_timing(self, suffix: str = "") -> None:
        out = self.args.run_dir / "timing"
        out.mkdir(parents=True, exist_ok=True)
        stats = self.frames.stats
        (out / f"robot{self.robot}{suffix}.json").write_text(json.dumps({
            "robot": self.robot, "mode": self.args.mode, "ticks": self.ticks_done, "cpu_s": self.loop_cpu_s,
            "restarted_at_tick": None if self.resumed_from is None else self.joined_ns // self.config.period_ns,
            "overruns": self.overruns, "skipped_cycles": self.skipped, "stale_feedback_cycles": self.stale_cycles,
            "rig_late_feedback_cycles": self.rig_late_feedback, "feedback_wait_us": self.feedback_wait.summary(),
            "wake_lateness_us": self.wake_lateness.summary(),
            "compute_us": self.compute.summary(),
            "neighbour_wait_us": self.neighbour_wait.summary(),
            "can_send_us": self.can_send.summary(),
            "feedback_to_voltage_us": self.feedback_to_voltage.summary(),
            "bad_frames": stats.bad_frames, "out_of_sequence_frames": stats.out_of_sequence,
            "bad_payloads": self.link.stats.bad_payloads,
            "neighbour_link": dataclasses.asdict(self.link.stats),
            "robots_watched_at_end": self.neighbours.robots,
            "late_neighbour_states": self.neighbours.late_states,
            "non_finite_outputs": self.core.non_finite_outputs,
            "output_digest": self.core.output_digest,
            "neighbours_given_up": sorted(self.neighbours.dead),
            "stale_neighbour_ticks": self.stale_neighbour_ticks,
            "held_feedback_ticks": self.gate.held_ticks,
            "over_current_holds": self.driver_watch.episodes,
            "neighbour_faults": (None if self.neighbour_faults is None
                                 else dataclasses.asdict(self.neighbour_faults.stats)),
            "mavlink_us": self.mavlink_time.summary(),
            "trace_cpu_us": self.trace_cpu.summary(),
            "cycles": self.cycles if self.args.mode == "realtime" else None,
            "cpu_per_cycle_us": self.cycle_cpu.summary(self.cycles) if self.args.mode == "realtime" else None,
            "mavlink": None if self.ground is None else {
                "system_id": self.robot + 1, "stats": dataclasses.asdict(self.ground.vehicle.stats),
                "actions": self.ground.applied, "armed": self.core.armed, "hold": self.core.hold,
            },
            "gains": dataclasses.asdict(self.core.config.gains),
        }, indent=2) + "\n")
        # The samples behind the summaries (timing.png plots their distributions) [ns].
        np.savez_compressed(out / f"robot{self.robot}{suffix}_samples.npz", compute=self.compute.samples(),
                            feedback_to_voltage=self.feedback_to_voltage.samples(),
                            wake_lateness=self.wake_lateness.samples())

    def close(self) -> None:
        self.trace.close()
        if self.ground is not None:
            self.ground.port.close()
        self.link.close()
        self.presence.close()
        self.session.close()
        self.bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    StopRequest.install()
    args = parse_rig_args(argv, "python -m firmware_py.process", needs_robot=True)
    apply_or_exit(args.rt, f"robot {args.robot}")  # before any bus, session or thread is opened
    fw = FirmwareProcess(args)
    try:
        fw.settle_bus()
        # Ready once this session sees every robot's link (their subscriptions are in place).
        fw.ready_token = announce_ready(fw.session, fw.robot, fleet=range(fw.scenario.robot_count),
                                        timeout_s=args.ready_timeout_s)
        cpu_start = time.process_time()
        try:
            if args.mode == "lockstep":
                fw.run_lockstep()
            else:
                fw.run_realtime()
        finally:
            fw.loop_cpu_s = time.process_time() - cpu_start
    finally:
        fw.write_timing()
        fw.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
