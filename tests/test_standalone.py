"""``formation-sil firmware`` and ``formation-sil plant`` on their own (not started by the launcher).

Bad input: one line, exit 2. The firmware's safety rules against motor drivers the test plays
itself on the userspace CAN medium (``hil.vcan_medium``, in this process), with the rest of the
fleet's Zenoh presence faked by the test: nothing to a driver it has not heard, nothing while
disarmed, armed by a MAVLink ground station, a silent driver disarms it, SIGTERM sends stop frames
and exits 143. And the two commands against each other on the medium, meeting (i) and (ii).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink import mavutil

from firmware_py.firmware import FirmwareCore
from firmware_py.neighbour_link import NeighbourLink, PresenceWatcher
from hil.canlog import read_candump
from hil.metrics import evaluate
from hil.rundir import read_truth_csv
from hil.vcan_medium import VcanMedium
from protocols.can_codec import Sync, VoltageCommand, Wheel, WheelFeedback
from protocols.neighbour import ready_key
from runtime.canbus import BusConfig, open_bus
from runtime.clock import PeriodicLoop
from runtime.driver_profiles import driver_profile
from runtime.fleet import firmware_config
from runtime.scenario import Scenario, load_scenario
from runtime.zenoh_setup import ZenohRouter, open_client

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[1]
SWAP = ROOT / "runtime" / "scenarios" / "swap.toml"  # a leader and two followers
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
CLI = [sys.executable, "-m", "hil.cli"]
WAIT_S = 60.0  # start-up of a process on a loaded machine


def _cli(*argv: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *map(str, argv)], capture_output=True, text=True, env=ENV, timeout=120)


FW = ("firmware", "--robot", "0", "--scenario", SWAP, "--zenoh", "tcp/127.0.0.1:7447")
PLANT = ("plant", "--scenario", SWAP)


@pytest.mark.parametrize(("argv", "says"), [
    ((*FW, "--can", "socketcan:can0", "--drivers", "canopen"), "--drivers 'canopen': unknown driver profile"),
    ((*PLANT, "--can", "socketcan:vcan", "--drivers", "canopen"), "--drivers 'canopen': unknown driver profile"),
    ((*FW, "--can", "socketcan:nosuchcan0"), "cannot open the bus socketcan:nosuchcan0"),
    ((*PLANT, "--can", "socketcan:nosuchcan"), "cannot open the bus socketcan:nosuchcan0"),
    (("firmware", "--robot", "3", "--scenario", SWAP, "--zenoh", "tcp/127.0.0.1:7447", "--can", "socketcan:can0"),
     "--robot 3: the scenario 'swap-sides' has robots 0..2"),
    ((*PLANT, "--can", "socketcan:vcan", "--robots", "0,3"), "--robots '0,3': expected a comma-separated list"),
    ((*FW, "--can", "can0"), "expected socketcan:CHANNEL"),
    (("firmware", "--robot", "0", "--scenario", SWAP, "--can", "socketcan:can0", "--zenoh", "udp/x"),
     "--zenoh 'udp/x': expected tcp/HOST:PORT"),
    ((*FW, "--can", "socketcan:can0", "--no-mavlink"), "without MAVLink nothing could arm the robot"),
])
def test_bad_input_is_one_line_and_exit_2(argv: tuple[str | Path, ...], says: str) -> None:
    done = _cli(*argv)
    lines = done.stderr.strip().splitlines()
    assert (done.returncode, len(lines)) == (2, 1), done.stderr
    assert says in lines[0]
    assert done.stdout == ""


def test_doctests_of_the_standalone_modules() -> None:
    import doctest

    import firmware_py.driver_presence
    import runtime.standalone

    for module in (firmware_py.driver_presence, runtime.standalone):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_driver_presence_rules() -> None:
    """Commands only while both drivers are live; stop frames to any driver ever heard; a frame's
    drivers read from the decoded frame (reference: both; VESC: its wheel)."""
    from firmware_py.driver_presence import DriverPresence, FeedbackFreshness, addressed_wheels
    from protocols.can_codec import VoltageCommand, WheelFeedback
    from protocols.vesc_codec import SetDuty, VescStatus, VescStatus5

    both = (Wheel.RIGHT, Wheel.LEFT)
    assert addressed_wheels(VoltageCommand(0.0, 0.0, 0, False)) == both
    assert addressed_wheels(SetDuty(Wheel.LEFT, 0.0)) == (Wheel.LEFT,)
    p = DriverPresence(silence_ns=100)
    assert not p.may_stop(both) and not p.may_command((Wheel.RIGHT,), 0)
    p.heard(Wheel.RIGHT, 0)
    assert not p.may_command((Wheel.RIGHT,), 10)  # the left driver unheard: nothing drives
    assert p.may_stop(both) and not p.may_stop((Wheel.LEFT,))
    p.heard(Wheel.LEFT, 50)
    assert p.may_command((Wheel.RIGHT,), 100) and not p.may_command((Wheel.RIGHT,), 101)  # right silent at 101
    f = FeedbackFreshness()
    f.arrived(WheelFeedback(Wheel.RIGHT, 0, 0.0, 0), 1.0)
    assert not f.complete()
    f.arrived(WheelFeedback(Wheel.LEFT, 0, 0.0, 0), 1.5)
    assert f.complete() and f.take() == 1.5 and not f.complete()
    v = FeedbackFreshness()  # a VESC wheel sends two kinds: both must be renewed
    for wheel in both:
        v.arrived(VescStatus(wheel, 0, 0.0, 0.0), 2.0)
        v.arrived(VescStatus5(wheel, 0, 12.0), 2.0)
    v.take()
    for wheel in both:
        v.arrived(VescStatus(wheel, 0, 0.0, 0.0), 3.0)
    assert not v.complete()
    v.arrived(VescStatus5(Wheel.RIGHT, 0, 12.0), 3.0)
    v.arrived(VescStatus5(Wheel.LEFT, 0, 12.0), 3.0)
    assert v.complete()


# ----------------------------------------------------------------------------------------------
# Drivers the test plays on the medium


class FakeDrivers(threading.Thread):
    """A robot's two drivers, as the plant emulates them (the scenario's profile), on one bus: every
    2 ms their frames of a robot standing still, from the drivers in ``speaking`` only; every frame
    from the firmware kept in ``received`` with the monotonic time it arrived."""

    def __init__(self, scenario: Scenario, config: BusConfig) -> None:
        super().__init__(daemon=True)
        profile = driver_profile(scenario)
        self.codec = profile.codec()
        self.drivers = profile.plant_drivers(self.codec)
        self.config = config
        self.speaking: set[Wheel] = set()
        self.received: list[tuple[float, object]] = []
        self.done = threading.Event()
        self.ready = threading.Event()

    def run(self) -> None:
        with open_bus(self.config) as bus:
            self.ready.set()
            loop = PeriodicLoop(2_000_000)
            for tick, _, _ in loop:
                if self.done.is_set():
                    loop.stop()
                    continue
                for arb, data in self.drivers.tick_frames(tick, tick * 2_000_000, [0, 0], [0.0, 0.0], [0.0, 0.0]):
                    if self.codec.decode(arb, data).wheel in self.speaking:
                        bus.send(_message(self.codec, arb, data))
                while (msg := bus.recv(timeout=0.0)) is not None:
                    self.received.append((time.monotonic(), self.codec.decode(msg.arbitration_id, bytes(msg.data))))

    def since(self, t: float) -> list[object]:
        return [m for at, m in list(self.received) if at >= t]

    def wait_for(self, what: str, condition, timeout_s: float = WAIT_S) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                pytest.fail(f"timed out waiting for {what}; received {self.received[-5:]}")
            time.sleep(0.02)


def _message(codec, arb: int, data: bytes):  # noqa: ANN001, ANN202
    import can

    return can.Message(arbitration_id=arb, data=data, is_extended_id=codec.is_extended(arb))


def _drive(m: object) -> float:
    """How hard a command frame drives: the largest voltage or duty it asks for (0: a stop)."""
    if hasattr(m, "duty"):
        return abs(m.duty)
    return max(abs(m.right_v), abs(m.left_v)) if m.enable else 0.0


class OtherRobots:
    """Robots 1 and 2 of the fleet as far as robot 0's start barrier sees them: their links, start
    states and ready tokens, on the test's own Zenoh session."""

    def __init__(self, port: int, scenario: Scenario) -> None:
        self.session = open_client(port)
        self.scenario = scenario
        self.links = [NeighbourLink(self.session, k, reliable=False, cell_size_m=scenario.bounds.l_max_m)
                      for k in (1, 2)]
        self.tokens: list[object] = []

    def join_when_robot_0_is_up(self) -> None:
        with PresenceWatcher(self.session) as watcher:
            watcher.wait_until_alive([0], WAIT_S)
        for k, link in zip((1, 2), self.links, strict=True):
            link.publish(FirmwareCore(firmware_config(self.scenario, k)).initial_state())
            self.tokens.append(self.session.liveliness().declare_token(ready_key(k)))

    def close(self) -> None:
        for token in self.tokens:
            token.undeclare()  # type: ignore[attr-defined]
        for link in self.links:
            link.close()
        self.session.close()


@pytest.fixture
def router() -> Iterator[ZenohRouter]:
    with ZenohRouter() as r:
        yield r


@pytest.fixture
def medium() -> Iterator[VcanMedium]:
    with VcanMedium() as m:
        yield m


def _bench(scenario: Scenario, medium: VcanMedium, router: ZenohRouter) -> tuple[FakeDrivers, OtherRobots]:
    fake = FakeDrivers(scenario, BusConfig("socketcand", "vcan0", host="127.0.0.1", port=medium.port))
    fake.start()
    assert fake.ready.wait(10)
    return fake, OtherRobots(router.port, scenario)


def _start_firmware(started: list, out: Path, medium: VcanMedium, router: ZenohRouter, *extra: str | Path,
                    ) -> subprocess.Popen:
    log = open(out.with_suffix(".log"), "w")  # noqa: SIM115 (closed with the process's pipes)
    proc = subprocess.Popen([*CLI, "firmware", "--robot", "0", "--scenario", SWAP, "--out", out, "--wait", "120",
                             "--can", f"socketcand:127.0.0.1:{medium.port}:vcan0", "--zenoh", router.endpoint,
                             *map(str, extra)], stdout=log, stderr=log, env=ENV)
    log.close()
    started.append(proc)
    return proc


def _stopped_with_frames_after_sigterm(proc: subprocess.Popen, fake: FakeDrivers) -> list[object]:
    """SIGTERM; exit 143; the frames from the first stop frame after the signal on (a command of the
    cycle the signal interrupted may come first). Fails if nothing stopped the motors."""
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 143
    fake.done.set()
    fake.join(5)
    after = fake.since(sent)
    stops = [i for i, m in enumerate(after) if _drive(m) == 0.0]
    assert stops and stops[0] <= 2, f"no stop frames after SIGTERM, or a late command: {after}"
    return after[stops[0]:]


def test_firmware_commands_no_driver_it_has_not_heard_and_stops_on_sigterm(
        tmp_path: Path, medium: VcanMedium, router: ZenohRouter, started_processes: list) -> None:
    """Reference drivers, --arm: only the right driver speaks, so nothing is sent (its frame would
    address the unheard left one too); both speak: it drives; SIGTERM: stop frames (zero volts,
    enable off), exit 143, and its candump log holds what it heard and sent."""
    scenario = load_scenario(SWAP)
    fake, others = _bench(scenario, medium, router)
    try:
        fake.speaking = {Wheel.RIGHT}
        proc = _start_firmware(started_processes, tmp_path / "fw", medium, router, "--arm", "--no-mavlink")
        others.join_when_robot_0_is_up()
        time.sleep(1.5)  # a window for what must not happen: robot 0 is up and hears the right driver
        assert fake.received == [], "a command went out although the left driver was never heard"
        fake.speaking = {Wheel.RIGHT, Wheel.LEFT}
        fake.wait_for("a command that drives", lambda: any(_drive(m) > 0.0 for _, m in fake.received))
        after = _stopped_with_frames_after_sigterm(proc, fake)
    finally:
        fake.done.set()
        others.close()
    assert after and all(_drive(m) == 0.0 for m in after), after
    assert len(after) >= 3  # STOP_REPEATS periods of stop frames
    log = read_candump(tmp_path / "fw" / "can" / "vcan0.log")
    assert {m.is_rx for m in log} == {True, False}
    assert sum(not m.is_rx for m in log) >= len(fake.received)  # everything it sent, maybe a last one in flight


def test_firmware_starts_disarmed_is_armed_over_mavlink_and_disarms_when_a_vesc_falls_silent(
        tmp_path: Path, medium: VcanMedium, router: ZenohRouter, started_processes: list,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """VESC drivers, no --arm: with both VESCs heard it sends nothing until a ground station arms it
    (ARM_DISARM over MAVLink); armed, SET_DUTY to both; the left VESC falls silent: a zero duty,
    then nothing non-zero; SIGTERM: zero duty to both VESCs (both were heard), exit 143."""
    scenario = load_scenario(SWAP).with_overrides(driver_profile="vesc")
    toml = tmp_path / "vesc.toml"
    toml.write_text(scenario.to_toml())
    monkeypatch.setenv("MAVLINK20", "1")
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="common", source_system=255)
    gcs_port = gcs.port.getsockname()[1]
    fake, others = _bench(scenario, medium, router)
    try:
        fake.speaking = {Wheel.RIGHT, Wheel.LEFT}
        log = open(tmp_path / "fw.log", "w")  # noqa: SIM115
        proc = subprocess.Popen([*CLI, "firmware", "--robot", "0", "--scenario", toml, "--out", tmp_path / "fw",
                                 "--can", f"socketcand:127.0.0.1:{medium.port}:vcan0", "--zenoh", router.endpoint,
                                 "--mavlink", str(gcs_port), "--wait", "120"], stdout=log, stderr=log, env=ENV)
        log.close()
        started_processes.append(proc)
        others.join_when_robot_0_is_up()
        heartbeat = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=WAIT_S)  # the loop runs
        assert heartbeat is not None and not heartbeat.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        time.sleep(1.0)  # running, disarmed, both VESCs heard: a window for what must not happen
        assert fake.received == [], "a disarmed firmware sent a command"
        gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        fake.wait_for("SET_DUTY that drives both VESCs", lambda: {
            m.wheel for _, m in fake.received if _drive(m) > 0.0} == {Wheel.RIGHT, Wheel.LEFT})
        fake.speaking = {Wheel.RIGHT}
        silent_at = time.monotonic()
        fake.wait_for("a zero duty after the left VESC fell silent",
                      lambda: any(_drive(m) == 0.0 for m in fake.since(silent_at)))
        stop_seen = next(at for at, m in list(fake.received) if at >= silent_at and _drive(m) == 0.0)
        time.sleep(0.5)
        assert all(_drive(m) == 0.0 for m in fake.since(stop_seen)), "drove on after a VESC fell silent"
        after = _stopped_with_frames_after_sigterm(proc, fake)
    finally:
        fake.done.set()
        others.close()
        gcs.close()
    assert after and all(_drive(m) == 0.0 for m in after)
    assert {m.wheel for m in after} == {Wheel.RIGHT, Wheel.LEFT}  # type: ignore[attr-defined]
    text = (tmp_path / "fw.log").read_text()
    assert "the left VESC (controller id 2) silent" in text


def test_standalone_plant_and_firmware_against_each_other_meet_i_and_ii(
        tmp_path: Path, medium: VcanMedium, started_processes: list) -> None:
    """The plant command (hosting the router) and three firmware commands on the medium, 2 s of each
    firmware's own clock: every firmware ran and stopped by itself, the plant stopped on SIGTERM
    (exit 143) with a truth.csv meeting (i) connectivity and (ii) no collision."""
    from runtime.zenoh_setup import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    can = f"socketcand:127.0.0.1:{medium.port}:vcan"
    plant = _popen(started_processes, tmp_path / "plant.log", "plant", "--scenario", SWAP, "--can", can,
                   "--router", endpoint, "--out", tmp_path / "plant", "--duration", "120")
    firmware = [_popen(started_processes, tmp_path / f"fw{k}.log", "firmware", "--robot", str(k), "--scenario",
                       SWAP, "--can", f"{can}{k}", "--zenoh", endpoint, "--arm", "--no-mavlink", "--duration", "2",
                       "--wait", "120", "--out", tmp_path / f"fw{k}") for k in range(3)]
    assert [p.wait(180) for p in firmware] == [0, 0, 0], [(tmp_path / f"fw{k}.log").read_text() for k in range(3)]
    plant.send_signal(signal.SIGTERM)
    assert plant.wait(30) == 143
    columns, truth = read_truth_csv(tmp_path / "plant" / "truth.csv")
    voltages = truth[:, [c for c, name in enumerate(columns) if name.startswith("u")]]
    assert abs(voltages).max() > 1.0  # the firmware drove the plant's drivers (not a fleet standing still)
    objectives = evaluate(load_scenario(SWAP), truth)["objectives"]
    assert objectives["i_connectivity"]["pass"], objectives["i_connectivity"]
    assert objectives["ii_collision"]["pass"], objectives["ii_collision"]
    for k in range(3):
        text = (tmp_path / f"fw{k}.log").read_text()
        assert "running at 500 Hz" in text
        assert read_candump(tmp_path / f"fw{k}" / "can" / f"vcan{k}.log")
        # the plant records its side of each bus: the drivers' frames out, the firmware's commands in
        recorded = read_candump(tmp_path / "plant" / "can" / f"vcan{k}.log")
        codec = driver_profile(load_scenario(SWAP)).codec()
        sent = [codec.decode(m.arbitration_id, bytes(m.data)) for m in recorded if not m.is_rx]
        received = [codec.decode(m.arbitration_id, bytes(m.data)) for m in recorded if m.is_rx]
        assert any(isinstance(f, WheelFeedback) for f in sent) and any(isinstance(f, Sync) for f in sent)
        commands = [f for f in received if isinstance(f, VoltageCommand)]
        assert commands and max(max(abs(c.right_v), abs(c.left_v)) for c in commands) > 1.0


def _popen(started: list, log_path: Path, *argv: str | Path) -> subprocess.Popen:
    log = open(log_path, "w")  # noqa: SIM115
    proc = subprocess.Popen([*CLI, *map(str, argv)], stdout=log, stderr=log, env=ENV)
    log.close()
    started.append(proc)
    return proc
