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
(``hil.tracelog``: estimate, formation errors, voltages, the neighbour
states it was handed and the state it published), and writes
``timing/robot<k>.json`` at the end.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import can
import numpy as np

from firmware_py.can_frames import FirmwareFrames
from firmware_py.firmware import FirmwareCore, FirmwareOutput, WheelFeedbackSample
from firmware_py.ground_link import GroundLink, gain_parameters
from firmware_py.mavlink_port import UdpMavlinkPort
from firmware_py.mavlink_vehicle import MavlinkConfig
from firmware_py.neighbour_link import NeighbourLink, PresenceWatcher, announce_ready
from firmware_py.neighbour_table import NeighbourTable
from hil.canbus import open_bus, quiet_socketcand_client_logs
from hil.clock import PeriodicLoop, mavlink_signing_epoch_10us, monotonic_ns, thread_cpu_ns
from hil.fleet import firmware_config
from hil.rigargs import RigArgs, StopRequest, parse_rig_args
from hil.scenario import GAIN_KEYS, load_scenario
from hil.timing import LatencyStats
from hil.tracelog import TraceWriter, trace_path
from hil.zenoh_setup import open_client
from protocols.can_codec import RobotCanCodec, Sync, WheelFeedback
from protocols.neighbour import NeighbourState

NEIGHBOUR_WAIT_S = 5.0  # lockstep: a neighbour silent this long (wall) is given up as dead
IDLE_EXIT_S = 10.0  # no SYNC this long beyond what the plant itself may wait: the plant is gone, stop
MAVLINK_SERVICE_HZ = 100.0  # how often the ground link is serviced (simulated time)


class FirmwareProcess:
    """Wires one robot's ports (CAN bus, Zenoh) to its ``FirmwareCore``."""

    def __init__(self, args: RigArgs) -> None:
        assert args.robot is not None
        self.args = args
        self.robot = args.robot
        self.scenario = load_scenario(args.scenario)
        self.config = firmware_config(self.scenario, self.robot)
        self.core = FirmwareCore(self.config)
        self.codec = RobotCanCodec.load_file()
        self.frames = FirmwareFrames(self.codec)
        quiet_socketcand_client_logs()
        self.bus = open_bus(args.bus_config(self.robot))
        self.session = open_client(args.router_port, credential=args.zenoh_credential())
        self.link = NeighbourLink(self.session, self.robot, reliable=args.mode == "lockstep",
                                  cell_size_m=self.scenario.bounds.l_max_m)
        self.presence = PresenceWatcher(self.session)
        self.neighbours = NeighbourTable(self.config.peer_ids, self.scenario.bounds.l_max_m)
        self.compute = LatencyStats()
        self.neighbour_wait = LatencyStats()  # lockstep: waiting for and picking the neighbour states
        self.can_send = LatencyStats()
        self.feedback_to_voltage = LatencyStats()
        self.wake_lateness = LatencyStats()
        self.ground = self._ground_link(args)
        self.mavlink_time = LatencyStats()
        self._next_ground_s = 0.0
        self.ticks_done = 0
        self.overruns = self.skipped = 0
        self.stale_cycles = 0  # real time: cycles without a new plant sample
        self._feedback_rx_ns = 0
        self.ready_token: object | None = None  # the start-up barrier's liveliness token, held while running
        self.loop_cpu_s = 0.0  # CPU time of this process (all threads) over the control loop
        self.trace = TraceWriter(trace_path(args.run_dir, self.robot), self.robot, self.config.period_ns)
        self.trace_cpu = LatencyStats()  # CPU time of recording each tick in the trace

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
        """The tick into the trace, after its voltage frame went out."""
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
            table.store(self.link.poll())
            self._note_departures()
            missing = table.missing(required)
            if not missing:
                break
            if time.monotonic() > give_up:
                print(f"robot {self.robot}: no state from {missing} for tick {tick}; treating them as lost",
                      file=sys.stderr, flush=True)
                table.dead.update(missing)
                break
            table.store(self.link.wait(0.2))
        return table.pick(required)

    def _latest_states(self) -> dict[int, NeighbourState]:
        self.neighbours.store(self.link.poll())
        return self.neighbours.latest()

    def _take_frames(self, timeout_s: float) -> Sync | None:
        """Lockstep: read frames until a SYNC arrives (returned) or the bus is quiet for ``timeout_s``."""
        msg = self.bus.recv(timeout=timeout_s)
        while msg is not None:
            decoded = self.frames.accept(msg.arbitration_id, bytes(msg.data))
            if isinstance(decoded, Sync):
                return decoded
            if isinstance(decoded, WheelFeedback):
                self._feedback_rx_ns = monotonic_ns()
            msg = self.bus.recv(timeout=timeout_s)
        return None

    def _drain_frames(self) -> None:
        """Real time: take every frame waiting, so the latest complete tick is the newest one."""
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            if isinstance(self.frames.accept(msg.arbitration_id, bytes(msg.data)), WheelFeedback):
                self._feedback_rx_ns = monotonic_ns()

    def _send(self, right_v: float, left_v: float) -> None:
        arb, data = self.frames.voltage_frame(right_v, left_v, enable=self.core.armed)
        self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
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
            tick = expected  # SYNC carries the tick mod 2^32: keep the full count here
            if sync.tick != tick & 0xFFFF_FFFF:
                print(f"robot {self.robot}: SYNC({sync.tick}) while expecting {tick}", file=sys.stderr)
            if tick == 0:
                self._publish_state(0, self.core.initial_state())
            t0 = monotonic_ns()
            neighbours = self._states_for(tick)
            feedback = self.frames.feedback() or WheelFeedbackSample(0, 0, 0.0, 0.0)
            t1 = monotonic_ns()
            out = self.core.step(tick, self.config.tick_time_s(tick), feedback, neighbours)
            t2 = monotonic_ns()
            self._send(out.right_v, out.left_v)
            self.neighbour_wait.add(t1 - t0)
            self.compute.add(t2 - t1)
            self.can_send.add(monotonic_ns() - t2)
            self._record(tick, out, neighbours)
            if tick % every == 0:
                self._publish_state(tick, self.core.published_state())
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
        # Run a quarter period behind the plant's ticks, so each cycle finds that tick's feedback.
        loop = PeriodicLoop(period, start_ns=monotonic_ns() + period // 4)
        last_tick = -1
        last_sample = None  # plant tick of the feedback used last (its SYNC follows it)
        for tick, deadline_ns, wake_ns in loop:
            if tick >= ticks or StopRequest.requested:
                break
            self.wake_lateness.add(wake_ns - deadline_ns)
            self._drain_frames()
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
            neighbours = self._latest_states()
            start = monotonic_ns()
            out = self.core.step(tick, self.config.tick_time_s(tick), feedback, neighbours,
                                 dt_s=(tick - last_tick) * period * 1e-9 if last_tick >= 0 else None,
                                 feedback_dt_s=sample_dt)
            self.compute.add(monotonic_ns() - start)
            self._send(out.right_v, out.left_v)
            self._record(tick, out, neighbours)
            if tick // every != last_tick // every or last_tick < 0:
                self._publish_state(tick, self.core.published_state())
            self._service_ground(self.config.tick_time_s(tick))
            last_tick = tick
            self.ticks_done = tick + 1
        self.overruns, self.skipped = loop.overruns, loop.skipped

    def write_timing(self) -> None:
        out = self.args.run_dir / "timing"
        out.mkdir(parents=True, exist_ok=True)
        stats = self.frames.stats
        (out / f"robot{self.robot}.json").write_text(json.dumps({
            "robot": self.robot, "mode": self.args.mode, "ticks": self.ticks_done, "cpu_s": self.loop_cpu_s,
            "overruns": self.overruns, "skipped_cycles": self.skipped, "stale_feedback_cycles": self.stale_cycles,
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
            "mavlink_us": self.mavlink_time.summary(),
            "trace_cpu_us": self.trace_cpu.summary(),
            "mavlink": None if self.ground is None else {
                "system_id": self.robot + 1, "stats": dataclasses.asdict(self.ground.vehicle.stats),
                "actions": self.ground.applied, "armed": self.core.armed, "hold": self.core.hold,
            },
            "gains": dataclasses.asdict(self.core.config.gains),
        }, indent=2) + "\n")
        # The samples behind the summaries (timing.png plots their distributions) [ns].
        np.savez_compressed(out / f"robot{self.robot}_samples.npz", compute=self.compute.samples(),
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
    fw = FirmwareProcess(args)
    try:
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
