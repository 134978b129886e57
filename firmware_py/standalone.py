"""One robot's firmware on its own, against whatever drivers are on its bus: ``formation-sil firmware``.

    formation-sil firmware --robot 0 --scenario robot.toml --can socketcan:can0 \\
        --zenoh tcp/192.168.1.10:7447 [--arm] [--mavlink 14550] [--out DIR]

The same firmware as the rig's (``firmware_py.process.FirmwareProcess``: the same
``FirmwareCore``, frame handling, neighbour link, MAVLink vehicle, trace), started by hand
rather than by the launcher, with a bus and a Zenoh router given on the command line, and the
safety rules a robot on real motor drivers needs:

- **Its own clock.** Real drivers send no SYNC: the control loop is a free-running
  ``runtime.clock.PeriodicLoop`` at the scenario's control rate, started once every driver has
  been heard and the fleet's start barrier has passed (every robot's ``ready`` token, as in the
  rig; the fleet's clocks then agree to within the token's propagation). A cycle steps the law
  only when both wheels' feedback is new since its last step
  (``firmware_py.driver_presence.FeedbackFreshness``), and integrates the estimate over the
  time between the samples' bus time stamps. It ignores SYNC even against the standalone plant,
  which runs in real time too: what is tested against the plant is the loop that runs on the
  robot, not a SYNC-driven one that no real bus could drive.
- **Disarmed unless told.** It starts disarmed (``--arm``: armed) and is armed by a MAVLink
  ARM_DISARM command from a ground station (``--mavlink PORT``: the ``udpin`` port of a ground
  station on 127.0.0.1; the scenario's ``[mavlink] ground_port`` by default). Disarmed, it sends
  the drivers *nothing* (it still estimates its pose and publishes its state): a VESC that hears
  no command releases its motor after its command timeout, the reference drivers' watchdog
  zeroes theirs, so a disarmed robot's wheels are free. Zero duty would be an active command (a
  VESC holds zero volts, braking). When it is disarmed after driving (a ground station, a
  silent driver, a stop) it sends one stop frame (zero volts, the enable bit off; zero duty to a
  VESC) so the wheels stop now rather than at the driver's timeout (a VESC keeps the last duty
  until then, 0.5-1 s), then nothing.
- **Never a driver it has not heard.** A command goes out only while every driver of the robot
  is live (heard within ``--driver-silence``, 0.1 s by default), and only to live drivers; a
  stop frame only to drivers heard at all. A driver that falls silent disarms the robot (a
  critical STATUSTEXT says which) and the others get a stop frame; re-arming needs the ground
  station (or a restart with ``--arm``).
- **Stops on Ctrl-C, SIGTERM, SIGHUP**: stop frames to every driver it has heard, for
  ``STOP_REPEATS`` periods, then its records, then exit ``128 + signal`` (130, 143, 129).
  ``--duration S``: the same after S s of running, exit 0.
- **Records its bus**: every frame it receives and sends, as a candump log
  ``DIR/can/<channel>.log`` (``runtime.standalone.RecordedBus``, python-can's writer), beside
  the rig's ``trace/robotK.trace`` and ``timing/robotK.json`` (and ``robotK_standalone.json``:
  what the safety rules sent and withheld) and the resolved ``scenario.toml``.

Bad input (an option, the scenario, an unknown driver profile, a robot not in the scenario, a
bus that does not exist, a router that does not answer): one line, exit status 2. Drivers or a
fleet that never show up within ``--wait``: exit 3.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import can
import zenoh

from firmware_py.driver_presence import DriverPresence, FeedbackFreshness, addressed_wheels, message_wheel
from firmware_py.neighbour_link import PresenceWatcher
from firmware_py.process import FirmwareProcess
from protocols.can_codec import Wheel
from protocols.neighbour import liveliness_key_all, ready_key, ready_key_all
from runtime.clock import FleetSlot, PeriodicLoop, monotonic_ns, sleep_until_ns
from runtime.rigargs import RigArgs, StopRequest
from runtime.scenario import DRIVER_PROFILES, Scenario, ScenarioError, load_scenario
from runtime.standalone import (
    OneLineParser,
    RecordedBus,
    StandaloneError,
    StopSignals,
    fail,
    open_checked_bus,
    parse_can,
    parse_endpoint,
)
from runtime.zenoh_setup import Credential, CredentialError, load_credential, open_client_at

PROG = "formation-sil firmware"
DRIVER_SILENCE_S = 0.1  # a driver not heard this long is silent [s]
STOP_REPEATS = 3  # stop frames sent this many periods in a row at the end (a VESC ignores repeats)
REPORT_EVERY_S = 5.0  # while waiting, say what for this often [s]
ROUTER_WAIT_S = 30.0  # retry connecting to the router this long at most [s] (--wait if shorter)
START_STATES_WAIT_S = 2.0  # after the barrier, wait this long at most for every robot's start state [s]


class StandaloneFirmware(FirmwareProcess):
    """``FirmwareProcess`` with its own clock and the standalone safety rules (module docstring)."""

    def __init__(self, args: RigArgs, bus: can.BusABC, session: zenoh.Session, silence_s: float) -> None:
        super().__init__(args, bus=bus, session=session)
        self.drivers_heard = DriverPresence(round(silence_s * 1e9))
        self.freshness = FeedbackFreshness()
        self.silence_s = silence_s
        self.commanding = False  # a command (possibly non-zero) went out since the last stop frame
        self.sent = {"commands": 0, "stop_frames": 0, "withheld": 0}
        self.disarmed_by_silence = 0

    def set_armed(self, armed: bool) -> None:
        """Arm or disarm the law and, with MAVLink, what the vehicle reports (its HEARTBEAT's armed flag)."""
        self.core.set_armed(armed)
        if self.ground is not None:
            self.ground.vehicle.armed = armed

    # ----- the bus -----
    def _take(self, block_s: float = 0.0) -> None:
        """Every frame waiting (the first one waited for up to ``block_s``): drivers heard, feedback."""
        msg = self.bus.recv(timeout=block_s)
        while msg is not None:
            decoded = self.frames.accept(msg.arbitration_id, bytes(msg.data))
            wheel = message_wheel(decoded)
            if wheel is not None:  # a driver's own frame (not SYNC, not refused)
                now = monotonic_ns()
                self.drivers_heard.heard(wheel, now)
                if self.frames.is_feedback(decoded):
                    self.freshness.arrived(decoded, msg.timestamp)
                    self._feedback_rx_ns = now
            msg = self.bus.recv(timeout=0.0)

    def _send_frames(self, frames: list[tuple[int, bytes]], stop: bool) -> None:
        """Send what the rules allow: commands to live drivers only while all are live, stop frames to
        drivers heard at all; each frame's drivers are read from the frame itself."""
        now = monotonic_ns()
        for arb, data in frames:
            wheels = addressed_wheels(self.codec.decode(arb, data))
            if not (self.drivers_heard.may_stop(wheels) if stop else self.drivers_heard.may_command(wheels, now)):
                self.sent["withheld"] += 1
                continue
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=self.codec.is_extended(arb)))
            self.sent["stop_frames" if stop else "commands"] += 1

    def _send_command(self, right_v: float, left_v: float) -> None:
        self._send_frames(self.frames.command_frames(right_v, left_v, enable=True), stop=False)
        self.commanding = True
        if self._feedback_rx_ns:
            self.feedback_to_voltage.add(monotonic_ns() - self._feedback_rx_ns)

    def _send_stop(self) -> None:
        self._send_frames(self.frames.command_frames(0.0, 0.0, enable=False), stop=True)
        self.commanding = False

    def stop_motors(self) -> None:
        """The end: stop frames to every driver heard, ``STOP_REPEATS`` periods in a row."""
        if not any(self.drivers_heard.ever_heard(w) for w in (Wheel.RIGHT, Wheel.LEFT)):
            return
        for _ in range(STOP_REPEATS):
            self._send_stop()
            sleep_until_ns(monotonic_ns() + self.config.period_ns)

    def driver_names(self, wheels: tuple[Wheel, ...]) -> str:
        ids = self.codec.ids
        if hasattr(ids, "controller_id_right"):  # VESC: by controller id, as VESC Tool shows them
            cid = {Wheel.RIGHT: ids.controller_id_right, Wheel.LEFT: ids.controller_id_left}
            return ", ".join(f"the {w.value} VESC (controller id {cid[w]})" for w in wheels)
        return ", ".join(f"the {w.value} driver" for w in wheels)

    # ----- start -----
    def wait_for_drivers(self, timeout_s: float) -> bool:
        """Listen (sending nothing) until every driver has been heard; False if stopped or timed out."""
        start = time.monotonic()
        report = start + REPORT_EVERY_S
        while not self.drivers_heard.all_live(monotonic_ns()) or self.frames.feedback() is None:
            if StopRequest.requested:
                return False
            now = time.monotonic()
            missing = self.driver_names(self.drivers_heard.silent(monotonic_ns())) or "feedback of both wheels"
            if now - start > timeout_s:
                print(f"robot {self.robot}: no frame from {missing} in {timeout_s:g} s", file=sys.stderr, flush=True)
                return False
            if now > report:
                report = now + REPORT_EVERY_S
                print(f"robot {self.robot}: waiting for {missing}", file=sys.stderr, flush=True)
            self._take(block_s=0.05)
        print(f"robot {self.robot}: heard {self.driver_names((Wheel.RIGHT, Wheel.LEFT))}", file=sys.stderr, flush=True)
        return True

    def _wait_tokens(self, key_expr: str, what: str, deadline: float) -> bool:
        fleet = range(self.scenario.robot_count)
        report = time.monotonic() + REPORT_EVERY_S
        with PresenceWatcher(self.session, key_expr) as watcher:
            while True:
                try:
                    watcher.wait_until_alive(fleet, 0.2)
                    return True
                except TimeoutError as exc:
                    now = time.monotonic()
                    if StopRequest.requested:
                        return False
                    if now > deadline:
                        print(f"robot {self.robot}: {what}: {exc}", file=sys.stderr, flush=True)
                        return False
                    if now > report:
                        report = now + REPORT_EVERY_S
                        print(f"robot {self.robot}: waiting for the fleet ({what}): {exc}", file=sys.stderr,
                              flush=True)
                self._take()  # keep the bus drained (and the drivers' presence current) meanwhile

    def wait_for_fleet(self, timeout_s: float) -> bool:
        """The rig's start barrier without a plant: every robot's link, then this robot's start state and
        ready token, then every robot's ready token, then (briefly) every start state."""
        deadline = time.monotonic() + timeout_s
        if not self._wait_tokens(liveliness_key_all(), "links", deadline):
            return False
        self._publish_state(0, self.core.initial_state())  # every robot's subscriptions are in place
        self.ready_token = self.session.liveliness().declare_token(ready_key(self.robot))
        if not self._wait_tokens(ready_key_all(), "ready", deadline):
            return False
        required = -self.config.period_ns
        until = time.monotonic() + START_STATES_WAIT_S
        while self.neighbours.missing(required) and time.monotonic() < until and not StopRequest.requested:
            self.neighbours.store(self._received(self.link.wait(0.05)))
        return not StopRequest.requested

    # ----- the loop -----
    def run_free(self, duration_s: float | None) -> None:
        """The control loop on its own clock (module docstring), until stopped or ``duration_s`` [s]."""
        period, every = self.config.period_ns, self.scenario.exchange_every
        end_tick = None if duration_s is None else max(1, round(duration_s * 1e9 / period))
        loop = PeriodicLoop(period)
        exchange = FleetSlot.for_robot(every, self.robot, self.scenario.robot_count)  # the fleet takes turns
        last_tick, last_stamp = -1, None
        for tick, deadline_ns, wake_ns in loop:
            if StopRequest.requested or (end_tick is not None and tick >= end_tick):
                loop.stop()
                continue
            self.wake_lateness.add(wake_ns - deadline_ns)
            self._take()
            now = monotonic_ns()
            t_s = self.config.tick_time_s(tick)
            if not self.drivers_heard.all_live(now):
                self._driver_lost(now)
            elif not self.freshness.complete():
                self.stale_cycles += 1  # no new sample of both wheels since the last step
            else:
                feedback = self.frames.feedback()
                stamp = self.freshness.take()
                sample_dt = None
                if last_stamp is not None and stamp is not None and 0.0 < stamp - last_stamp < 1.0:
                    sample_dt = stamp - last_stamp
                last_stamp = stamp
                self._watch_drivers()
                neighbours = self._latest_states(tick)
                start = monotonic_ns()
                out = self.core.step(tick, t_s, feedback, neighbours,
                                     dt_s=(tick - last_tick) * period * 1e-9 if last_tick >= 0 else None,
                                     feedback_dt_s=sample_dt)
                self.compute.add(monotonic_ns() - start)
                self.stale_neighbour_ticks += bool(self.core.lost_neighbours)
                if self.core.armed:
                    self._send_command(out.right_v, out.left_v)
                elif self.commanding:
                    self._send_stop()  # disarmed (a ground station): stop now, then silence
                self._record(tick, out, neighbours)
                if exchange.due(tick, last_tick):
                    self._publish_state(tick, self.core.published_state())
                last_tick = tick
                self.ticks_done = tick + 1
            self._service_ground(t_s)
        self.overruns, self.skipped = loop.overruns, loop.skipped

    def _driver_lost(self, now_ns: int) -> None:
        if not (self.core.armed or self.commanding):
            return
        silent = self.driver_names(self.drivers_heard.silent(now_ns))
        print(f"robot {self.robot}: {silent} silent for more than {self.silence_s:g} s: disarmed, "
              "a stop frame to the others", file=sys.stderr, flush=True)
        self.set_armed(False)
        self.disarmed_by_silence += 1
        if self.ground is not None:
            self.ground.announce(f"Motor driver silent: disarmed ({silent})"[:50], critical=True)
        self._send_stop()

    def write_timing(self, suffix: str = "") -> None:
        super().write_timing(suffix)
        (self.args.run_dir / "timing" / f"robot{self.robot}_standalone.json").write_text(json.dumps({
            "sent": self.sent, "disarmed_by_silence": self.disarmed_by_silence, "armed_at_end": self.core.armed,
            "driver_silence_s": self.silence_s, "stop_signal": StopSignals.signum,
        }, indent=2) + "\n")


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description="Run one robot's firmware alone against the drivers on its "
                      "CAN bus (real ones, or the standalone plant's): starts disarmed, stops the motors on "
                      "Ctrl-C/SIGTERM, records its bus. See README, \"Firmware and plant on their own\".")
    p.add_argument("--robot", type=int, required=True, metavar="K", help="robot index in the scenario (0: leader)")
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the embedded default)")
    p.add_argument("--can", required=True, metavar="SPEC",
                   help="socketcan:CHANNEL (e.g. socketcan:can0) or socketcand:HOST:PORT:CHANNEL")
    p.add_argument("--zenoh", required=True, metavar="ENDPOINT", help="the Zenoh router, tcp/HOST:PORT")
    p.add_argument("--zenoh-credentials", type=Path, metavar="FILE",
                   help="user and password for a secured router (JSON, mode 0600; README \"Zenoh security\")")
    p.add_argument("--drivers", metavar="PROFILE", help=f"override [drivers] profile: {', '.join(DRIVER_PROFILES)}")
    p.add_argument("--arm", action="store_true", help="start armed (default: disarmed until a MAVLink arm command)")
    p.add_argument("--mavlink", type=int, metavar="PORT",
                   help="a ground station's udpin port on 127.0.0.1 (default: the scenario's [mavlink] ground_port)")
    p.add_argument("--no-mavlink", action="store_true", help="no MAVLink vehicle (then --arm is needed)")
    p.add_argument("--driver-silence", type=float, default=DRIVER_SILENCE_S, metavar="S",
                   help="a driver not heard for S s is silent: disarm (default %(default)s)")
    p.add_argument("--wait", type=float, default=float("inf"), metavar="S",
                   help="give up (exit 3) if the drivers or the fleet are not there within S s (default: wait)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S s of running (exit 0)")
    p.add_argument("--out", type=Path, metavar="DIR", help="records (default runs/firmware-robotK-<time>)")
    return p


def _scenario(path: str | None, drivers: str | None) -> Scenario:
    scenario = load_scenario(path)
    if drivers is not None:
        if drivers not in DRIVER_PROFILES:
            raise StandaloneError(f"--drivers {drivers!r}: unknown driver profile "
                                  f"(known: {', '.join(DRIVER_PROFILES)})")
        scenario = scenario.with_overrides(driver_profile=drivers)
    return scenario


def _open_session(endpoint: str, credential: Credential | None, wait_s: float) -> zenoh.Session | None:
    """A client session to the router, retried for ``wait_s`` [s] (a router started at the same time,
    or slow to answer on a loaded machine); None if stopped meanwhile.

    Raises
    ------
    zenoh.ZError
        The last refusal, once ``wait_s`` has passed.
    """
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return open_client_at(endpoint, credential=credential)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
        if StopRequest.requested:
            return None
        time.sleep(0.5)


def _positive(name: str, value: float | None) -> None:
    if value is not None and not value > 0:
        raise StandaloneError(f"{name} must be a positive number of seconds, got {value}")


def main(argv: list[str] | None = None) -> int:
    StopSignals.install()
    a = build_parser().parse_args(argv)
    try:
        for name in ("driver_silence", "wait", "duration"):
            _positive(f"--{name.replace('_', '-')}", getattr(a, name))
        scenario = _scenario(a.scenario, a.drivers)
        n = scenario.robot_count
        if not 0 <= a.robot < n:
            raise StandaloneError(f"--robot {a.robot}: the scenario {scenario.name!r} has robots 0..{n - 1}")
        can_spec, endpoint = parse_can(a.can), parse_endpoint(a.zenoh)
        mavlink_port = None if a.no_mavlink else (a.mavlink if a.mavlink is not None else (
            scenario.mavlink.ground_port if scenario.mavlink.enabled else None))
        if mavlink_port is not None and not 1 <= mavlink_port <= 65535:
            raise StandaloneError(f"--mavlink {mavlink_port}: expected a UDP port in 1..65535")
        if mavlink_port is None and not a.arm:
            raise StandaloneError("without MAVLink nothing could arm the robot: give --arm, or --mavlink PORT")
        credential = None if a.zenoh_credentials is None else load_credential(a.zenoh_credentials)
        config = can_spec.bus_config()
        out = a.out or Path("runs") / f"firmware-robot{a.robot}-{time.strftime('%Y%m%d-%H%M%S')}"
        bus = open_checked_bus(can_spec, config)
    except (StandaloneError, ScenarioError, CredentialError) as exc:
        return fail(PROG, exc)
    try:
        session = _open_session(endpoint, credential, min(a.wait, ROUTER_WAIT_S))
    except zenoh.ZError as exc:
        bus.shutdown()
        return fail(PROG, StandaloneError(f"--zenoh {endpoint}: no session with the router: {exc}"))
    if session is None:  # stopped while trying
        bus.shutdown()
        return StopSignals.exit_status()
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(scenario.to_toml())
    args = RigArgs(scenario=out / "scenario.toml", run_dir=out, mode="realtime", router_port=0,
                   can_interface=config.interface, can_port=config.port, channel_prefix=config.channel,
                   robot=a.robot, mavlink_port=mavlink_port, zenoh_credentials=a.zenoh_credentials)
    fw = StandaloneFirmware(args, RecordedBus(bus, out / "can" / f"{config.channel}.log", config.channel),
                            session, a.driver_silence)
    status = 0
    try:
        if not a.arm:
            fw.set_armed(False)
        print(f"robot {a.robot}: on {can_spec}, router {endpoint}, {scenario.drivers.profile} drivers, "
              f"{'ARMED' if a.arm else 'disarmed (arm it over MAVLink)'}; records in {out}", file=sys.stderr,
              flush=True)
        if fw.wait_for_drivers(a.wait) and fw.wait_for_fleet(a.wait):
            print(f"robot {a.robot}: running at {scenario.control_rate_hz:g} Hz", file=sys.stderr, flush=True)
            cpu_start = time.process_time()
            fw.run_free(a.duration)
            fw.loop_cpu_s = time.process_time() - cpu_start
        elif not StopRequest.requested:
            status = 3
    finally:
        fw.stop_motors()
        fw.write_timing()
        fw.close()
    return StopSignals.exit_status() or status


if __name__ == "__main__":
    sys.exit(main())
