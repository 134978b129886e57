"""MAVLink on the running rig: a scripted ground station (pymavlink udpin) and MAVProxy.

Each test runs the real rig in lockstep with MAVLink on, its router sending to
a ground station on an ephemeral loopback port, and talks to the vehicles
while the run goes on.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from firmware_py.ground_link import GAIN_PARAMETERS
from hil.launcher import run_rig
from hil.metrics import TruthView, evaluate
from hil.rundir import build_summary
from runtime.scenario import load_scenario, parse_scenario

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]
SWAP = Path(__file__).resolve().parents[1] / "runtime" / "scenarios" / "swap.toml"


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture
def gcs(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("MAVLINK20", "1")  # mavutil switches versions through os.environ: keep it scoped
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{_free_udp_port()}", dialect="common", source_system=255)
    yield conn
    conn.close()


def _scenario(gcs, duration_s: float, **mavlink):  # noqa: ANN001, ANN202
    s = load_scenario().with_overrides(duration_s=duration_s)
    settings = dataclasses.replace(s.mavlink, ground_port=gcs.port.getsockname()[1], **mavlink)
    return s.with_overrides(mavlink=settings)


class Script(threading.Thread):
    """Runs a ground-station script against the rig while ``run_rig`` blocks; keeps what it saw."""

    def __init__(self, gcs, body) -> None:  # noqa: ANN001
        super().__init__(daemon=True)
        self.gcs, self.body = gcs, body
        self.error: BaseException | None = None
        self.seen: dict[str, list] = {}

    def recv(self, mtype: str | list[str], predicate=lambda m: True, timeout_s: float = 30.0):  # noqa: ANN001, ANN201
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.gcs.recv_match(blocking=True, timeout=min(left, 0.5))
            if msg is None:
                continue
            self.seen.setdefault(msg.get_type(), []).append(msg)
            if msg.get_type() in ([mtype] if isinstance(mtype, str) else mtype) and predicate(msg):
                return msg
        raise AssertionError(f"no {mtype} within {timeout_s} s")

    def run(self) -> None:
        try:
            self.body(self)
        except BaseException as exc:  # reported by the test
            self.error = exc


def test_ground_station_hears_a_driver_over_current_start_and_clear(tmp_path: Path, gcs) -> None:  # noqa: ANN001
    """A driver over-current injected on robot 2 (system 3) of a rig run, seen from the ground: a
    critical STATUSTEXT when it starts, SYS_STATUS with the motor outputs unhealthy while it lasts,
    an info STATUSTEXT when it clears, and healthy again after; the other robots stay healthy."""
    mav = mavutil.mavlink
    fault = '\n[[faults]]\nkind = "driver_overcurrent"\ntarget = 2\nstart_s = 0.6\nduration_s = 1.0\n'
    s0 = parse_scenario(SWAP.read_text(encoding="utf-8") + fault).with_overrides(duration_s=2.6)
    scenario = s0.with_overrides(mavlink=dataclasses.replace(
        s0.mavlink, ground_port=gcs.port.getsockname()[1], status_hz=10.0))
    motors = mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS

    def from_robot2(m) -> bool:  # noqa: ANN001
        return m.get_srcSystem() == 3

    def script(s: Script) -> None:
        s.recv("SYS_STATUS", lambda m: from_robot2(m) and m.onboard_control_sensors_health & motors)
        s.started = s.recv("STATUSTEXT", from_robot2)
        s.during = s.recv("SYS_STATUS", from_robot2)
        s.cleared = s.recv("STATUSTEXT", from_robot2)
        s.after = s.recv("SYS_STATUS", from_robot2)

    s = Script(gcs, script)
    outcome = run_rig(scenario, "lockstep", tmp_path, progress=False, on_started=lambda _ports: s.start())
    s.join(30)
    assert s.error is None, s.error
    assert outcome.failure is None, outcome.failure
    assert (s.started.severity, s.started.text) == (mav.MAV_SEVERITY_CRITICAL, "Motor driver over-current: holding")
    assert s.during.onboard_control_sensors_present & motors and not s.during.onboard_control_sensors_health & motors
    assert (s.cleared.severity, s.cleared.text) == (mav.MAV_SEVERITY_INFO, "Motor driver fault cleared")
    assert s.after.onboard_control_sensors_health & motors
    others = [m for m in s.seen["SYS_STATUS"] if m.get_srcSystem() in (1, 2)]
    assert others and all(m.onboard_control_sensors_health & motors for m in others)
    assert not [m for m in s.seen.get("STATUSTEXT", []) if m.get_srcSystem() in (1, 2)]
    assert build_summary(outcome.record)["faults"]["detected"]["over_current_holds"] == [0, 0, 1]


def _command(s: Script, system: int, command: int, *params: float):  # noqa: ANN202
    p = list(params) + [0.0] * (7 - len(params))
    s.gcs.mav.command_long_send(system, 1, command, 0, *p)
    return s.recv("COMMAND_ACK", lambda m: m.get_srcSystem() == system and m.command == command)


def test_ground_station_sees_the_fleet_and_commands_it(tmp_path: Path, gcs) -> None:  # noqa: ANN001
    scenario = _scenario(gcs, 10.0)
    mav = mavutil.mavlink

    def script(s: Script) -> None:
        for sysid in range(1, 6):
            s.recv("HEARTBEAT", lambda m, k=sysid: m.get_srcSystem() == k)
        s.recv("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > 3000)  # a few seconds into the run
        s.ack_disarm = _command(s, 3, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        s.gcs.mav.param_set_send(2, 1, b"FORM_K3", 1.2, mav.MAV_PARAM_TYPE_REAL32)
        s.echo = s.recv("PARAM_VALUE", lambda m: m.get_srcSystem() == 2 and m.param_id == "FORM_K3")
        s.gcs.mav.param_request_list_send(1, 1)
        names = set()
        while len(names) < len(GAIN_PARAMETERS):
            m = s.recv("PARAM_VALUE", lambda m: m.get_srcSystem() == 1)
            names.add(m.param_id)
            s.param_count = m.param_count
        s.names = names

    s = Script(gcs, script)
    outcome = run_rig(scenario, "lockstep", tmp_path, progress=False, on_started=lambda _ports: s.start())
    s.join(30)
    assert s.error is None, s.error
    assert outcome.failure is None, outcome.failure
    beats = {m.get_srcSystem(): m for m in s.seen["HEARTBEAT"]}
    assert set(beats) >= {1, 2, 3, 4, 5}
    assert all(b.type == mav.MAV_TYPE_GROUND_ROVER for k, b in beats.items() if k <= 5)
    # Positions agree with the plant's truth within the dead-reckoning error.
    view = TruthView.of(outcome.record.truth, scenario.robot_count)
    errors = []
    for m in s.seen["LOCAL_POSITION_NED"]:
        k, tick = m.get_srcSystem() - 1, round(m.time_boot_ms / 2)
        if 0 <= k < 5 and tick < len(view.t):
            errors.append(math.hypot(m.x - view.y[tick, k], m.y - view.x[tick, k]))  # NED: x north, y east
    assert len(errors) > 100 and max(errors) < 0.02, max(errors)
    # Disarm: accepted, and robot 2's voltages are zero from then on.
    assert s.ack_disarm.result == mav.MAV_RESULT_ACCEPTED
    u2 = view.u[:, 2, :]
    zero = np.flatnonzero(np.any(u2 != 0, axis=1))[-1] + 1
    assert zero < len(u2) - 100 and np.all(u2[zero:] == 0)
    robot1 = json.loads((tmp_path / "timing" / "robot1.json").read_text())
    assert s.echo.param_value == pytest.approx(1.2) and robot1["gains"]["k3"] == pytest.approx(1.2)
    assert s.names == set(GAIN_PARAMETERS) and s.param_count == len(s.names)
    robot2 = json.loads((tmp_path / "timing" / "robot2.json").read_text())
    assert robot2["mavlink"]["armed"] is False
    assert max(r["mavlink_us"]["p50_us"] for r in outcome.record.timing["robots"]) < 500


def test_signing_refuses_an_unsigned_disarm(tmp_path: Path, gcs) -> None:  # noqa: ANN001
    scenario = _scenario(gcs, 4.0, signing_key=bytes(range(32)))
    mav = mavutil.mavlink

    def script(s: Script) -> None:
        s.recv("HEARTBEAT", lambda m: m.get_srcSystem() == 2)
        for arm in (1, 0):  # an unsigned arm, then an unsigned disarm: neither is acknowledged or obeyed
            s.gcs.mav.command_long_send(2, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, 0, 0, 0, 0, 0, 0)
            with pytest.raises(AssertionError):
                s.recv("COMMAND_ACK", lambda m: m.get_srcSystem() == 2, timeout_s=2.0)

    s = Script(gcs, script)
    outcome = run_rig(scenario, "lockstep", tmp_path, progress=False, on_started=lambda _ports: s.start())
    s.join(30)
    assert s.error is None, s.error
    assert outcome.failure is None, outcome.failure
    robot1 = json.loads((tmp_path / "timing" / "robot1.json").read_text())
    assert robot1["mavlink"]["armed"] is True and robot1["mavlink"]["stats"]["refused_unsigned"] >= 2
    view = TruthView.of(outcome.record.truth, scenario.robot_count)
    assert np.any(view.u[-10:, 1, :] != 0)  # still driving


def test_leader_flies_an_uploaded_mission_while_the_followers_keep_formation(tmp_path: Path, gcs) -> None:  # noqa: ANN001
    scenario = _scenario(gcs, 28.0)  # the last waypoint is reached at about 24 s
    mav = mavutil.mavlink
    waypoints = [(3.0, 1.5), (4.0, 2.5), (3.0, 3.5)]  # world x east, y north [m]

    def script(s: Script) -> None:
        s.recv("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        s.gcs.mav.mission_count_send(1, 1, len(waypoints), mav.MAV_MISSION_TYPE_MISSION)
        for _ in waypoints:
            req = s.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST"], lambda m: m.get_srcSystem() == 1)
            east, north = waypoints[req.seq]
            s.gcs.mav.mission_item_int_send(1, 1, req.seq, mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_WAYPOINT,
                                            0, 1, 0, 0, 0, 0, round(north * 1e4), round(east * 1e4), 0,
                                            mav.MAV_MISSION_TYPE_MISSION)
        s.ack = s.recv("MISSION_ACK", lambda m: m.get_srcSystem() == 1)
        s.reached = {s.recv("MISSION_ITEM_REACHED", lambda m: m.get_srcSystem() == 1, 60.0).seq for _ in waypoints}

    s = Script(gcs, script)
    outcome = run_rig(scenario, "lockstep", tmp_path, progress=False, on_started=lambda _ports: s.start())
    s.join(30)
    assert s.error is None, s.error
    assert outcome.failure is None, outcome.failure
    assert s.ack.type == mav.MAV_MISSION_ACCEPTED and s.reached == set(range(len(waypoints)))
    view = TruthView.of(outcome.record.truth, scenario.robot_count)
    hx, hy = view.points(scenario.offset_m)
    for wx, wy in waypoints:
        assert np.min(np.hypot(hx[:, 0] - wx, hy[:, 0] - wy)) < 0.1, (wx, wy)
    result = evaluate(scenario, outcome.record.truth)["objectives"]
    assert result["i_connectivity"]["pass"] and result["ii_collision"]["pass"]
    assert result["iii_formation"]["pass"], result["iii_formation"]


@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed")
def test_mavproxy_lists_the_vehicles_and_downloads_parameters(tmp_path: Path) -> None:
    port = _free_udp_port()
    # Three robots (the swap scenario), not five: MAVProxy's view of several vehicles on one link
    # is the same, and the rig's lockstep ticks cost less, so the run leaves MAVProxy more wall time.
    scenario = load_scenario(SWAP).with_overrides(duration_s=20.0)
    scenario = scenario.with_overrides(mavlink=dataclasses.replace(scenario.mavlink, ground_port=port))
    log_path = tmp_path / "mavproxy.log"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MAVLINK20", "MAVLINK_DIALECT")}
    env.update(HOME=str(tmp_path), PYTHONUNBUFFERED="1")
    command = [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}", "--no-state",
               "--default-modules=param,cmdlong", "--cmd=set param_ftp false", "--source-system=255"]
    log = open(log_path, "w")  # noqa: SIM115
    proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path,
                            env=env, text=True)
    found: dict[str, bool] = {}

    def drive(_ports: object) -> None:
        def run() -> None:
            def expect(pattern: str, timeout_s: float = 20.0) -> bool:
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    if re.search(pattern, log_path.read_text()):
                        return True
                    time.sleep(0.1)
                return False
            found["vehicles"] = all(expect(rf"Detected vehicle {k}:1 on link")
                                    for k in range(1, scenario.robot_count + 1))
            proc.stdin.write("vehicle 2\n")
            proc.stdin.flush()
            found["params"] = expect(rf"Received {len(GAIN_PARAMETERS)} parameters", 20.0)
        threading.Thread(target=run, daemon=True).start()

    try:
        outcome = run_rig(scenario, "lockstep", tmp_path / "run", progress=False, on_started=drive)
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        log.close()
    assert proc.poll() is not None, f"MAVProxy (pid {proc.pid}) is still running"
    assert outcome.failure is None, outcome.failure
    assert found == {"vehicles": True, "params": True}, log_path.read_text()[-3000:]


def test_mcap_export_has_every_mavlink_message_in_and_out_at_its_tick(tmp_path: Path, gcs) -> None:  # noqa: ANN001
    """A ground station talks to the running rig; the run's MCAP holds each message both ways, as the tlogs
    hold them (read with mavutil), on the simulated axis, and a reply after the command it answers."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from hil.mcap_export import write_mcap
    from hil.rundir import write_run_directory

    scenario = _scenario(gcs, 3.0)
    mav = mavutil.mavlink

    def script(s: Script) -> None:
        # Half a second into the run, so the messages below are placed after tick 0 (a heartbeat
        # may be out before the first SYNC).
        s.recv("LOCAL_POSITION_NED", lambda m: m.get_srcSystem() == 2 and m.time_boot_ms > 500)
        s.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # no target: broadcast
        s.gcs.mav.param_set_send(2, 1, b"FORM_K3", 1.1, mav.MAV_PARAM_TYPE_REAL32)
        s.echo = s.recv("PARAM_VALUE", lambda m: m.get_srcSystem() == 2 and m.param_id == "FORM_K3")
        s.ack = _command(s, 3, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    s = Script(gcs, script)
    outcome = run_rig(scenario, "lockstep", tmp_path, progress=False, on_started=lambda _ports: s.start())
    s.join(30)
    assert s.error is None, s.error
    assert outcome.failure is None, outcome.failure
    write_run_directory(outcome.record, tmp_path, plots=False, truth_written=True)
    path = write_mcap(tmp_path, can=False)  # the CAN channels left out; their SYNC frames still place MAVLink

    def tlog(name: str) -> list:
        log = mavutil.mavlink_connection(str(tmp_path / "mavlink" / name), dialect="common")
        found = []
        while (m := log.recv_match()) is not None:
            found.append(m)
        log.close()
        return found

    sent_by_ground, sent_by_vehicles = tlog("from_ground.tlog"), tlog("from_vehicles.tlog")
    messages: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            if channel.topic.startswith("/mavlink/"):
                assert schema.name == "formation_sil.MavlinkMessage"
                messages.setdefault(channel.topic, []).append((message.log_time, decoded))
    ground = [m for topic, ms in messages.items() if topic.endswith("/in") for m in ms]
    vehicles = [m for topic, ms in messages.items() if topic.endswith("/out") for m in ms]
    assert len(ground) == len(sent_by_ground) and len(vehicles) == len(sent_by_vehicles)
    for topic, ms in messages.items():
        assert [t for t, _ in ms] == sorted(t for t, _ in ms), topic
    assert {m.name for _, m in messages["/mavlink/broadcast/in"]} == {"HEARTBEAT"}
    (t_set, param_set), = [(t, m) for t, m in messages["/mavlink/robot1/in"] if m.name == "PARAM_SET"]
    assert param_set.direction == "in" and param_set.sysid == 255 and param_set.target_system == 2
    assert json.loads(param_set.fields_json)["param_id"] == "FORM_K3"
    commands = [(t, m) for t, m in messages["/mavlink/robot2/in"] if m.name == "COMMAND_LONG"]
    assert len(commands) == 1 and [m.get_type() for m in sent_by_ground].count("COMMAND_LONG") == 1
    echo = [t for t, m in messages["/mavlink/robot1/out"] if m.name == "PARAM_VALUE"
            and json.loads(m.fields_json)["param_id"] == "FORM_K3"]
    assert echo and min(echo) >= t_set  # the reply sits at or after the command it answers
    acks = [t for t, m in messages["/mavlink/robot2/out"] if m.name == "COMMAND_ACK"]
    assert acks and min(acks) >= commands[0][0]
    assert 0 < t_set < scenario.duration_s * 1e9 and all(m.plant_tick >= 0 for _, m in ground + vehicles)
