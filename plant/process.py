"""The plant simulator process: physics, motor drivers and encoders on one CAN bus per robot.

    python -m plant.process --scenario run/scenario.toml --run-dir run --mode lockstep \\
        --router-port 7447 --can-port 29536

Lockstep (clock master): at tick k, for every robot, send the frames its
drivers send on that tick (the scenario's driver profile, ``runtime.driver_profiles``:
the reference drivers' two wheel feedback frames and, every 20 ms of simulated
time, their status; a VESC's status messages at its rates), then SYNC(k); wait
for every live robot's commands of tick k (the reference's voltage command, a
VESC pair's two SET_DUTY; a
robot silent for 2 s of wall time is marked dead and its driver's
watchdog takes over); integrate to k+1. Real time: the same per tick, on
absolute deadlines of the monotonic clock, applying whatever command
arrived last. Writes ``truth.csv`` and ``timing/plant.json``; prints
``PROGRESS <tick> <t_s>`` lines for the launcher.

``--fleet-start announce|follow`` (real time, a host of a fleet): tick 0 at the fleet's start
instant on the wall clock, announced by the coordinator's plant (``runtime.fleet_start``), instead
of when this plant saw every robot ready; each tick's wall time (CLOCK_REALTIME) is then recorded
(every ``tick_stamp_stride``-th tick) in ``timing/plant_ticks.json``, for the coordinator to say
how far the hosts' ticks drifted apart.

``--robots 0,1,2``: the plant of one host of a fleet spread over several (``hil.host``): the physics,
drivers, buses and ``truth.csv`` columns of those robots only, the others' being another host's. Each
robot's physics is computed from its own numbers only, so a plant of some robots gives their
columns of the single-host plant bit for bit (``plant.dynamics``, ``tests/test_plant.py``), at a
cost that grows with its own robots only.
"""

from __future__ import annotations

import json
import os
import sys
import time

import can
import numpy as np

from firmware_py.neighbour_link import PresenceWatcher, wait_ready
from plant.simulator import truth_columns
from protocols.can_codec import Sync, wrap_uint32
from protocols.neighbour import ready_key_all
from runtime.canbus import FrameReader, open_bus, quiet_socketcand_client_logs, send_frames
from runtime.clock import (
    monotonic_ns,
    monotonic_of_stamp,
    monotonic_of_wall_ns,
    sleep_until_ns,
    thread_cpu_ns,
    wall_clock_ns,
)
from runtime.driver_profiles import driver_profile
from runtime.faults import CanFaults, CrashSchedule, DriverFaultSchedule
from runtime.fleet import build_plant
from runtime.fleet_start import fleet_start
from runtime.realtime import apply_or_exit
from runtime.rigargs import RigArgs, StopRequest, parse_rig_args
from runtime.scenario import load_scenario
from runtime.timing import CpuSections, LatencyStats
from runtime.truth_csv import write_truth_csv
from runtime.zenoh_setup import open_client

PROGRESS_PERIOD_S = 0.25  # wall time between progress lines
# A real-time tick's CPU, by section (timing/plant.json "cpu_per_tick_us"): sleeping, waking and the
# progress line; sensing, then robot by robot the commands read off its bus and its feedback frames
# and SYNC out; the drivers' outputs applied, the truth row and the integration step.
TICK_SECTIONS = ("wake", "drivers", "physics")
MAX_TICK_STAMPS = 10_000  # --fleet-start: at most this many ticks' wall times in timing/plant_ticks.json


def tick_stamp_stride(ticks: int) -> int:
    """Every how many ticks a fleet's real-time plant records the tick's wall time: the same on every host
    (it depends on the scenario only), at most ``MAX_TICK_STAMPS`` stamps.

    >>> tick_stamp_stride(1500), tick_stamp_stride(30_000), tick_stamp_stride(1_800_000)
    (1, 3, 180)
    """
    return max(1, -(-ticks // MAX_TICK_STAMPS))


class PlantRig:
    """The plant with its drivers and buses: one tick's frame traffic, in either mode.

    ``args.robots``: the robots whose physics, drivers, buses and truth columns this plant has (default
    all; see the module docstring). ``buses``: the bus of
    ``robots[i]`` at index i, opened by the caller (``plant.standalone``); by default the rig's, from
    ``args``. Per-robot lists (``drivers``, ``alive``, ``missing`` ..) follow ``robots``.
    """

    def __init__(self, args: RigArgs, buses: list[can.BusABC] | None = None) -> None:
        self.args = args
        self.scenario = scenario = load_scenario(args.scenario)
        profile = driver_profile(scenario)
        self.codec = codec = profile.codec()
        self.n = scenario.robot_count
        self.robots = robots = list(range(self.n)) if args.robots is None else list(args.robots)
        n = len(robots)
        if not all(0 <= k < self.n for k in robots):
            raise ValueError(f"robots {robots}: the scenario has robots 0..{self.n - 1}")
        self.plant = build_plant(scenario, robots)
        self.drivers = [profile.plant_drivers(codec, k, self.n) for k in robots]
        quiet_socketcand_client_logs()
        self.buses = [open_bus(args.bus_config(k)) for k in robots] if buses is None else buses
        if len(self.buses) != n:
            raise ValueError(f"{len(self.buses)} buses for robots {robots}")
        self.readers = [FrameReader(bus) for bus in self.buses]  # a tick's frames of a bus in one read
        self.can_faults = CanFaults.for_scenario(scenario)  # None: no CAN fault in the scenario
        self.crashes = CrashSchedule(scenario)
        self.driver_faults = DriverFaultSchedule(scenario)
        self.ready_watch: PresenceWatcher | None = None  # with injected crashes: who is ready, who left
        self._left: set[int] = set()  # robots whose ready token went away (a crashed firmware)
        self.rejoined: list[int] = []  # ticks at which a restarted firmware rejoined
        self.cmd_ids = profile.command_ids(codec)
        self.period_ns = scenario.period_ns
        # columns of truth.csv: t, then each of our robots' nine (plant.simulator.truth_columns)
        self.columns = [0, *(1 + 9 * k + c for k in robots for c in range(9))]
        self.truth = np.empty((scenario.ticks, len(self.columns)))
        self.applied = np.zeros((n, 2))  # our robots', in the order of robots
        self.alive = [True] * n
        self.missing = [0] * n
        self.latency = [LatencyStats() for _ in range(n)]
        self.sent_ns = [0] * n
        self.physics_ns = 0
        self.done = 0
        self.late_ticks = 0
        self.tick_lateness = LatencyStats()  # real time: a tick's start after its deadline
        self.physics = LatencyStats()  # sensing and integration, per tick
        self.tick_cpu = CpuSections(TICK_SECTIONS, thread_cpu_ns)  # real time: where a tick's CPU goes
        self.can_send = LatencyStats()  # sending a tick's frames on every bus
        self.command_wait = LatencyStats()  # lockstep: waiting for every robot's command
        self.start_wall_ns: int | None = None  # --fleet-start: the fleet's tick 0 [ns since the epoch]
        self.tick_wall_ns: list[int] = []  # --fleet-start: the wall time each stamped tick started at [ns]
        self.stamp_stride = tick_stamp_stride(scenario.ticks)

    def send_feedback(self, tick: int, latch_commands: bool = False) -> None:
        """Every robot's driver frames of this tick (feedback, status), then SYNC(tick).

        ``latch_commands`` (real time): robot by robot, the commands that arrived since the last tick
        are taken just before that robot's frames go out (:meth:`drain_commands`). The plant serves
        the robots one after the other, so its emulated sampling instant of robot k is when it gets
        to robot k; latching at the same instant gives every robot a full period from its sample to
        the latch of its command, wherever it sits in the plant's order (latching every robot's first
        took robot 4 of the default fleet's 0.4-0.5 ms of the others' sends out of its period).
        """
        now_ns = tick * self.period_ns
        t0 = monotonic_ns()
        sample = self.plant.sense()
        t1 = monotonic_ns()
        self.physics_ns = t1 - t0
        counts, currents = sample.encoder_counts.tolist(), sample.currents_a.tolist()
        speeds = sample.wheel_speeds_rad_s.tolist()
        extended = self.codec.is_extended
        sync_id, sync_data = self.codec.encode(Sync(wrap_uint32(tick), wrap_uint32(now_ns // 1000)))
        sync = (sync_id, sync_data, extended(sync_id))
        faults = self.can_faults
        latching_ns = 0  # not the send's: can_send_us is the frames' way out
        for i, (k, bus) in enumerate(zip(self.robots, self.buses, strict=True)):
            if latch_commands:
                t_latch = monotonic_ns()
                self.drain_commands(tick, i)
                latching_ns += monotonic_ns() - t_latch
            driver = self.drivers[i]
            if self.driver_faults:
                driver.set_over_current(self.driver_faults.over_current(k, tick))
            frames = driver.tick_frames(tick, now_ns, counts[i], currents[i], speeds[i])
            if faults is not None:
                frames = faults[k].to_firmware(tick, frames)  # SYNC is exempt (runtime.faults)
            batch = [(arb, data, extended(arb)) for arb, data in frames]
            batch.append(sync)
            send_frames(bus, batch)
            self.sent_ns[i] = monotonic_ns()
        self.can_send.add(monotonic_ns() - t1 - latching_ns)

    def await_commands(self, tick: int, timeout_s: float) -> None:
        """Lockstep: every live robot's command of this tick; a silent one is marked dead."""
        now_ns = tick * self.period_ns
        t0 = monotonic_ns()
        for i, (k, reader) in enumerate(zip(self.robots, self.readers, strict=True)):
            down = self.crashes.down(k, tick)  # an injected crash: no command is coming, nothing to wait for
            received = _await_command(reader, self.cmd_ids, timeout_s if self.alive[i] and not down else 0.0)
            commands = received if self.can_faults is None else self.can_faults[k].to_driver(tick, received)
            for frame in commands:
                self.drivers[i].receive(*frame, now_ns)  # a refused one is counted there
            if received:
                self.latency[i].add(monotonic_ns() - self.sent_ns[i])
                continue
            self.missing[i] += 1
            if self.alive[i] and not down:
                self.alive[i] = False
                print(f"plant: no voltage command from robot {k} at tick {tick}; its driver watchdog "
                      "takes over", file=sys.stderr, flush=True)
        self.command_wait.add(monotonic_ns() - t0)

    def await_restarts(self, tick: int, timeout_s: float) -> None:
        """Lockstep, injected crashes: at a restart tick, wait for the restarted firmware's ready token
        (a new one: the crashed process's went away) before this tick's frames, so it rejoins here."""
        if self.ready_watch is None:
            return
        for k, crash in self.crashes.crashes.items():
            if crash.restart_tick != tick or k not in self.robots:  # another host's robot: its plant waits
                continue
            deadline = time.monotonic() + timeout_s
            while True:
                _appeared, gone = self.ready_watch.poll()
                self._left |= gone
                if k in self._left and k in self.ready_watch.alive():
                    self._left.discard(k)
                    self.rejoined.append(tick)
                    break
                if time.monotonic() > deadline or StopRequest.requested:
                    print(f"plant: robot {k} not back by tick {tick}; its driver watchdog keeps it stopped",
                          file=sys.stderr, flush=True)
                    if k in self.robots:
                        self.alive[self.robots.index(k)] = False
                    break
                time.sleep(0.01)

    def drain_commands(self, tick: int, i: int) -> None:
        """Real time: take whatever commands arrived from robot ``self.robots[i]`` since the last tick.

        The newest one's round trip goes to ``sync_to_command_us``: from this robot's last sample sent
        to the command's arrival on the bus (its receive stamp), the part of its period that the
        medium both ways and the firmware's cycle took, as the drivers see it. A command carries no
        tick: one that missed its latch is in ``missing_commands``, and its own lateness is not known
        (latched a tick later, it is timed from the sample after the one it came from)."""
        k = self.robots[i]
        received = [(arb, data, stamp) for arb, data, stamp in self.readers[i].drain() if arb in self.cmd_ids]
        commands = [(arb, data) for arb, data, _ in received]
        if self.can_faults is not None:
            commands = self.can_faults[k].to_driver(tick, commands)
        valid = [self.drivers[i].receive(*frame, tick * self.period_ns) for frame in commands]
        if not any(valid):
            self.missing[i] += 1
        elif self.sent_ns[i] and received[-1][2]:
            arrived = monotonic_of_stamp(round(received[-1][2] * 1e9), wall_clock_ns(), monotonic_ns())
            self.latency[i].add(arrived - self.sent_ns[i])

    def integrate(self, tick: int) -> None:
        """Apply the drivers' outputs, record the truth row of ``tick``, step to ``tick + 1``."""
        now_ns = tick * self.period_ns
        t0 = monotonic_ns()
        for i, driver in enumerate(self.drivers):
            self.applied[i] = driver.output(now_ns)
        self.plant.truth_row(self.applied, out=self.truth[tick])  # t, then our robots' columns
        self.plant.step(self.applied)
        self.physics.add(monotonic_ns() - t0 + self.physics_ns)
        self.done = tick + 1

    def write(self, wall_s: float, cpu_s: float) -> None:
        columns = truth_columns(self.n)
        write_truth_csv(self.args.run_dir / "truth.csv", [columns[c] for c in self.columns], self.truth[: self.done])
        timing_dir = self.args.run_dir / "timing"
        timing_dir.mkdir(parents=True, exist_ok=True)
        (timing_dir / "plant.json").write_text(json.dumps({
            "robots": self.robots,
            "ticks": self.done, "wall_s": wall_s, "cpu_s": cpu_s, "mode": self.args.mode, "late_ticks": self.late_ticks,
            "missing_commands": self.missing,
            "watchdog_trips": [d.watchdog_trips for d in self.drivers],
            "over_current_trips": [d.over_current_trips for d in self.drivers],
            "rejected_commands": [d.rejected_commands for d in self.drivers],
            "sync_to_command_us": [s.summary() for s in self.latency],
            "physics_us": self.physics.summary(), "can_send_us": self.can_send.summary(),
            "tick_lateness_us": self.tick_lateness.summary(),
            "command_wait_us": self.command_wait.summary(),
            "can_faults": None if self.can_faults is None else [f.stats.as_dict() for f in self.can_faults],
            "rejoined_at_ticks": self.rejoined,
            "cpu_per_tick_us": self.tick_cpu.summary(self.done) if self.args.mode == "realtime" else None,
            **({} if self.start_wall_ns is None else {"fleet_start": {
                "role": self.args.fleet_start, "start_wall_ns": self.start_wall_ns,
                "tick_stamps": "plant_ticks.json"}}),
        }, indent=2) + "\n")
        if self.start_wall_ns is not None:
            (timing_dir / "plant_ticks.json").write_text(json.dumps({
                "clock": "CLOCK_REALTIME", "start_wall_ns": self.start_wall_ns, "period_ns": self.period_ns,
                "stride": self.stamp_stride, "wall_ns": self.tick_wall_ns}) + "\n")

    def close(self) -> None:
        if self.ready_watch is not None:
            self.ready_watch.close()
        for bus in self.buses:
            bus.shutdown()


def run(args: RigArgs, command_timeout_s: float) -> int:
    rig = PlantRig(args)
    ticks = rig.scenario.ticks
    session = open_client(args.router_port, credential=args.zenoh_credential())
    start_wall, start_cpu = time.monotonic(), time.process_time()
    start_token = None  # the fleet's start instant, held by the coordinator's plant while it runs
    try:
        try:
            if rig.crashes.crashes and args.mode == "lockstep":
                rig.ready_watch = PresenceWatcher(session, ready_key_all())
            wait_ready(session, list(range(rig.n)), args.ready_timeout_s)
        except TimeoutError as exc:
            print(f"plant: {exc}", file=sys.stderr)
            return 3
        if args.fleet_start is not None:  # real time on a host of a fleet: t = 0 at the fleet's instant
            try:
                rig.start_wall_ns, start_token = fleet_start(session, args.fleet_start, args.ready_timeout_s,
                                                             lambda: StopRequest.requested)
            except TimeoutError as exc:
                print(f"plant: {exc}", file=sys.stderr)
                return 3
            epoch_ns = monotonic_of_wall_ns(rig.start_wall_ns)
            late_ms = (monotonic_ns() - epoch_ns) / 1e6
            if late_ms > 0:
                print(f"plant: the fleet's start instant passed {late_ms:.1f} ms ago; catching up",
                      file=sys.stderr, flush=True)
        else:
            epoch_ns = monotonic_ns()  # real time: t = 0 is now, once every firmware is ready
        # the run's wall time starts at tick 0 (a fleet's instant is up to a second ahead)
        start_wall, start_cpu = max(time.monotonic(), epoch_ns * 1e-9), time.process_time()
        last_progress = 0.0
        cpu = rig.tick_cpu
        cpu.restart()
        for tick in (range(ticks) if args.mode == "lockstep" else _realtime_ticks(rig, ticks, epoch_ns)):
            if StopRequest.requested:
                break
            if args.mode == "lockstep":
                rig.await_restarts(tick, args.ready_timeout_s)
                rig.send_feedback(tick)
                rig.await_commands(tick, command_timeout_s)
                rig.integrate(tick)
            else:
                # At this tick's deadline, robot by robot: the commands that arrived during the
                # last period act from now on, and this tick's feedback goes out.
                cpu.mark("wake")
                rig.send_feedback(tick, latch_commands=True)
                cpu.mark("drivers")
                rig.integrate(tick)
                cpu.mark("physics")
            wall = time.monotonic()
            if wall - last_progress >= PROGRESS_PERIOD_S:
                last_progress = wall
                _tell_launcher(f"PROGRESS {rig.done} {rig.done * rig.period_ns * 1e-9:.3f}")
    finally:
        if start_token is not None:
            start_token.undeclare()
        session.close()
        rig.close()
    rig.write(time.monotonic() - start_wall, time.process_time() - start_cpu)
    _tell_launcher(f"PROGRESS {rig.done} {rig.done * rig.period_ns * 1e-9:.3f}")
    _tell_launcher("DONE" if rig.done == ticks else "STOPPED")
    return 0


def _tell_launcher(line: str) -> None:
    """One line on stdout, the launcher's pipe. A closed pipe means the launcher is gone: stop as
    its lifeline would (the write can see it first), and send the rest of stdout nowhere."""
    try:
        print(line, flush=True)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        if not StopRequest.requested:
            print("launcher gone: stopping", file=sys.stderr, flush=True)
        StopRequest.requested = True


def _realtime_ticks(rig: PlantRig, ticks: int, epoch_ns: int):  # noqa: ANN202
    """Every tick at its absolute deadline from ``epoch_ns`` (all firmware ready). Unlike a firmware, the
    plant never skips a tick: physics late is caught up at once, so that simulated time
    keeps up with the wall clock; late ticks are counted."""
    for tick in range(ticks):
        deadline = epoch_ns + tick * rig.period_ns
        if monotonic_ns() > deadline + rig.period_ns:
            rig.late_ticks += 1
        rig.tick_lateness.add(sleep_until_ns(deadline) - deadline)
        if rig.start_wall_ns is not None and tick % rig.stamp_stride == 0:
            rig.tick_wall_ns.append(wall_clock_ns())
        yield tick


def _await_command(reader: FrameReader, cmd_ids: frozenset[int], timeout_s: float) -> list[tuple[int, bytes]]:
    """Lockstep: read until each of this robot's command frames of the tick has arrived (returned, in order),
    or time out (what arrived so far; empty: none). Frames after the last command stay unread: they are
    the next tick's (a firmware sends nothing before the next SYNC, so there are none)."""
    deadline = time.monotonic() + timeout_s
    waiting = set(cmd_ids)
    commands: list[tuple[int, bytes]] = []
    while True:
        frames = reader.wait(max(deadline - time.monotonic(), 0.0))
        if not frames:
            return commands
        for arb, data, _ in frames:
            if arb in waiting:
                commands.append((arb, data))
                waiting.discard(arb)
        if not waiting:
            return commands


def main(argv: list[str] | None = None) -> int:
    StopRequest.install()
    args = parse_rig_args(argv, "python -m plant.process", needs_robot=False)
    apply_or_exit(args.rt, "plant")  # before any bus, session or thread is opened
    return run(args, command_timeout_s=args.command_timeout_s)


if __name__ == "__main__":
    sys.exit(main())
