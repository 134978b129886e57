"""The MCAP export of a run directory: read back with the mcap reader and the protobuf decoder.

One 1 s lockstep rig run (with CAN logs) and one in-process run (none) are
exported once per module; the tests compare what the file holds with the
run directory it came from: ``truth.csv``, the candump logs and the summary.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import SeekingReader
from mcap_protobuf.decoder import DecoderFactory
from run_dirs import inprocess_run_dir, lockstep_run_dir

from hil.canlog import decode_log, read_candump
from hil.mcap_export import DEFAULT_NAME, _read_log, layout_path, main, write_mcap
from hil.metrics import TruthView
from hil.rundir import RunDirectoryError, read_summary, read_truth_csv
from protocols.can_codec import RobotCanCodec
from runtime.clock import FleetSlot
from runtime.scenario import load_scenario
from runtime.tracelog import read_trace, trace_path

pytestmark = [pytest.mark.timeout(240)]
CODEC = RobotCanCodec.load_file()


class Export:
    """An exported run: its directory, the file, and every message decoded, by topic, in file order."""

    def __init__(self, run: Path, path: Path) -> None:
        self.run, self.path = run, path
        with open(path, "rb") as f:
            reader = SeekingReader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            self.summary = reader.get_summary()
            self.header = reader.get_header()
            self.metadata = {m.name: m.metadata for m in reader.iter_metadata()}
            self.attachments = {a.name: a.data for a in reader.iter_attachments()}
            self.file_order: list[int] = []  # log times in the order written
            self.messages: dict[str, list[tuple[int, int, Any]]] = defaultdict(list)
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
                self.file_order.append(message.log_time)
                self.messages[channel.topic].append((message.log_time, message.publish_time, decoded))
        assert self.summary is not None
        self.topics = {c.topic: c for c in self.summary.channels.values()}
        self.schema_of = {c.topic: self.summary.schemas[c.schema_id].name for c in self.summary.channels.values()}


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory: pytest.TempPathFactory) -> Export:
    run = lockstep_run_dir(tmp_path_factory)
    return Export(run, write_mcap(run))


@pytest.fixture(scope="module")
def inprocess(tmp_path_factory: pytest.TempPathFactory) -> Export:
    run = inprocess_run_dir(tmp_path_factory)
    assert main([str(run), "--quiet"]) == 0
    return Export(run, run / DEFAULT_NAME)


def _truth(run: Path) -> np.ndarray:
    return read_truth_csv(run / "truth.csv")[1]


def test_default_path_channels_and_schemas(lockstep: Export) -> None:
    assert lockstep.path == lockstep.run / DEFAULT_NAME
    assert lockstep.header.profile == "formation-sil"
    n = load_scenario(lockstep.run / "scenario.toml").robot_count
    expected = {"/tf": "foxglove.FrameTransforms", "/scene/static": "foxglove.SceneUpdate",
                "/scene/formation": "foxglove.SceneUpdate", "/formation/pairs": "formation_sil.PairDistances",
                "/objectives": "formation_sil.Objectives"}
    for k in range(n):
        expected |= {f"/robot{k}/pose": "foxglove.PoseInFrame", f"/robot{k}/wheels": "formation_sil.WheelState",
                     f"/timing/robot{k}": "formation_sil.FirmwareTiming",
                     f"/can/vcan{k}/raw": "formation_sil.CanFrame"}
        expected |= _firmware_channels(k)
        expected[f"/mavlink/robot{k}/out"] = "formation_sil.MavlinkMessage"  # no ground station: nothing in
        expected |= {f"/can/vcan{k}/{name}": f"formation_sil.dbc.{name}"
                     for name in ("Sync", "MotorVoltageCmd", "WheelFeedbackRight", "WheelFeedbackLeft",
                                  "DriverStatusRight", "DriverStatusLeft")}
    expected |= {f"/formation/errors/robot{i}": "formation_sil.FormationError" for i in range(1, n)}
    assert lockstep.schema_of == expected
    assert all(c.message_encoding == "protobuf" for c in lockstep.topics.values())
    assert {s.encoding for s in lockstep.summary.schemas.values()} == {"protobuf"}


def _firmware_channels(k: int) -> dict[str, str]:
    channels = {f"/robot{k}/estimate": "foxglove.PoseInFrame", f"/robot{k}/firmware": "formation_sil.FirmwareState",
                f"/robot{k}/neighbours": "formation_sil.NeighbourStates",
                f"/robot{k}/published": "formation_sil.NeighbourState"}
    if k > 0:
        channels[f"/robot{k}/firmware_errors"] = "formation_sil.FirmwareFormationError"
    return channels


def test_messages_are_in_time_order(lockstep: Export) -> None:
    assert lockstep.file_order == sorted(lockstep.file_order)  # the whole file, as written
    for topic, messages in lockstep.messages.items():
        times = [t for t, _, _ in messages]
        assert times == sorted(times), topic
    stats = lockstep.summary.statistics
    assert stats.message_count == len(lockstep.file_order)
    assert stats.message_start_time == 0
    assert {lockstep.summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()} == \
        {topic: len(m) for topic, m in lockstep.messages.items()}


def test_poses_and_transforms_are_the_truth_rows(lockstep: Export) -> None:
    truth = _truth(lockstep.run)
    s = load_scenario(lockstep.run / "scenario.toml")
    view = TruthView.of(truth, s.robot_count)
    times = np.round(view.t * 1e9).astype(np.int64).tolist()
    for k in range(s.robot_count):
        poses = lockstep.messages[f"/robot{k}/pose"]
        assert [t for t, _, _ in poses] == times
        for row, (t_ns, _, pose) in enumerate(poses):
            assert pose.frame_id == "world"
            assert pose.timestamp.ToNanoseconds() == t_ns
            assert (pose.pose.position.x, pose.pose.position.y) == (view.x[row, k], view.y[row, k])
            q = pose.pose.orientation
            assert math.isclose(2 * math.atan2(q.z, q.w), view.theta[row, k], abs_tol=1e-12)
        wheels = lockstep.messages[f"/robot{k}/wheels"]
        assert [(w.u_r_v, w.u_l_v) for _, _, w in wheels] == [tuple(u) for u in view.u[:, k].tolist()]
    transforms = lockstep.messages["/tf"]
    assert len(transforms) == len(truth)
    last = transforms[-1][2].transforms
    assert [t.child_frame_id for t in last] == [f"robot{k}" for k in range(s.robot_count)]
    assert [t.translation.x for t in last] == view.x[-1].tolist()


def test_raw_can_is_every_candump_line_and_decodes_as_the_log(lockstep: Export) -> None:
    logs = sorted((lockstep.run / "can").glob("*.log"))
    assert logs
    for log in logs:
        bus = log.stem
        frames = read_candump(log)  # python-can's reader, the reference
        raw = lockstep.messages[f"/can/{bus}/raw"]
        assert len(raw) == len(frames) == len(log.read_text().splitlines())
        for (_, publish_ns, msg), frame in zip(raw, frames, strict=True):
            assert (msg.id, msg.dlc, msg.data, msg.bus) == (frame.arbitration_id, frame.dlc,
                                                             bytes(frame.data).hex().upper(), bus)
            assert msg.receive_time.ToNanoseconds() == publish_ns
            assert abs(publish_ns * 1e-9 - frame.timestamp) < 1e-6
            assert msg.decode_error == ""
        counts = decode_log(log, CODEC).counts
        decoded = Counter({name: len(lockstep.messages[f"/can/{bus}/{name}"]) for name in counts})
        assert decoded == counts
        commands = [m for _, _, m in lockstep.messages[f"/can/{bus}/MotorVoltageCmd"]]
        first = next(CODEC.decode(f.arbitration_id, bytes(f.data)) for f in frames
                     if f.arbitration_id == CODEC.ids.motor_voltage_cmd)  # the command of tick 0
        assert math.isclose(commands[0].voltage_right, first.right_v) and commands[0].enable == 1
        status = [m for _, _, m in lockstep.messages[f"/can/{bus}/DriverStatusRight"]]
        assert {m.state_label for m in status} <= {"idle", "running", "fault"}
        assert all(m.bus_voltage == pytest.approx(12.0) for m in status)


def test_can_frames_sit_at_their_tick_on_the_simulated_axis(lockstep: Export) -> None:
    truth = _truth(lockstep.run)
    times = np.round(truth[:, 0] * 1e9).astype(np.int64).tolist()
    for bus in ("vcan0", "vcan3"):
        syncs = lockstep.messages[f"/can/{bus}/Sync"]
        assert [t for t, _, _ in syncs] == times  # SYNC(k) at truth row k's t
        assert [m.tick for _, _, m in syncs] == list(range(len(truth)))
        assert all(m.plant_tick == m.tick for _, _, m in syncs)
        raw = lockstep.messages[f"/can/{bus}/raw"]
        for t_ns, _, msg in raw:
            assert t_ns == times[msg.plant_tick]  # a frame sits at its tick
        by_tick = defaultdict(list)
        for _, _, msg in raw:
            by_tick[msg.plant_tick].append(msg.message)
        # the plant's feedback (and, on the robot's own ticks, status: runtime.clock.FleetSlot) close with
        # SYNC; the firmware's command for that tick follows it
        robot = int(bus.removeprefix("vcan"))
        status_tick = FleetSlot.for_robot(10, robot, 5).slot  # 50 Hz status at 500 Hz, in robot k's slot
        assert by_tick[status_tick] == ["WheelFeedbackRight", "WheelFeedbackLeft", "DriverStatusRight",
                                        "DriverStatusLeft", "Sync", "MotorVoltageCmd"]
        assert by_tick[status_tick + 1] == ["WheelFeedbackRight", "WheelFeedbackLeft", "Sync", "MotorVoltageCmd"]


def test_errors_and_objectives_agree_with_the_summary(lockstep: Export) -> None:
    summary = read_summary(lockstep.run / "summary.json")
    objectives = [m for _, _, m in lockstep.messages["/objectives"]]
    assert len(objectives) == len(_truth(lockstep.run))
    last = objectives[-1]
    o = summary["objectives"]
    assert last.min_connectivity_margin_m == pytest.approx(o["i_connectivity"]["worst_margin_m"], abs=1e-12)
    assert last.min_collision_distance_m == pytest.approx(o["ii_collision"]["min_distance_m"], abs=1e-12)
    assert last.connectivity_kept is o["i_connectivity"]["pass"]
    assert last.no_collision is o["ii_collision"]["pass"]
    margins = [m.min_connectivity_margin_m for m in objectives]
    assert margins == sorted(margins, reverse=True)  # a running minimum
    assert math.isnan(last.steady_max_distance_error_m)  # 1 s: no tick after 20 s yet
    edges = {(e["i"], e["j"]): e for e in summary["edges"] if e["kind"] == "formation"}
    for (child, parent), edge in edges.items():
        errors = lockstep.messages[f"/formation/errors/robot{child}"]
        final = errors[-1][2]
        assert (final.follower, final.parent) == (child, parent)
        assert final.distance_error_m == pytest.approx(edge["final_distance_error_m"], abs=1e-12)
        assert final.bearing_error_rad == pytest.approx(edge["final_bearing_error_rad"], abs=1e-12)
        assert final.desired_distance_m == pytest.approx(edge["l_d_m"])
    pairs = lockstep.messages["/formation/pairs"][-1][2]
    assert {(p.i, p.j) for p in pairs.pairs} == {(min(e["i"], e["j"]), max(e["i"], e["j"])) for e in summary["edges"]}
    distance = {p.name: p.distance_m for p in pairs.pairs}
    assert min(distance.values()) == pytest.approx(last.min_pair_distance_m)


def test_scene_layout_and_attachments(lockstep: Export) -> None:
    (_, _, static), = lockstep.messages["/scene/static"]
    ids = {e.id for e in static.entities}
    n = load_scenario(lockstep.run / "scenario.toml").robot_count
    assert ids == {f"robot{k}" for k in range(n)} | {"leader_path"}
    assert all(e.frame_locked for e in static.entities if e.id.startswith("robot"))
    scenes = lockstep.messages["/scene/formation"]
    assert len(scenes) == 50 + 1  # 50 Hz over 1 s, and the last tick
    assert len(scenes[0][2].entities[0].spheres) == n - 1  # the followers' desired points
    layout = json.loads(layout_path().read_text())
    text = json.dumps(layout["configById"])
    named = set(re.findall(r'"(/[A-Za-z0-9_/]+)', text))
    assert named and named <= set(lockstep.topics), named - set(lockstep.topics)
    assert {"3D!fleet", "RawMessages!can", "RawMessages!mavlink", "Plot!dead_reckoning"} <= set(layout["configById"])
    assert {"scenario.toml", "summary.json", "foxglove_layout.json", "can/bus_stats.json"} <= set(
        lockstep.attachments)
    assert lockstep.attachments["foxglove_layout.json"] == layout_path().read_bytes()
    run = lockstep.metadata["run"]
    assert run["mode"] == "lockstep" and run["robots"] == str(n)


def test_inprocess_run_has_no_can_channels(inprocess: Export) -> None:
    assert not [t for t in inprocess.topics if t.startswith(("/can/", "/timing/", "/mavlink/"))]
    truth = _truth(inprocess.run)
    assert len(inprocess.messages["/robot0/pose"]) == len(truth)
    assert inprocess.metadata["run"]["mode"] == "inprocess"


def test_inprocess_run_has_the_firmware_channels_and_the_rigs_values(inprocess: Export, lockstep: Export) -> None:
    """The in-process runner writes the same traces: same channels, and (same seed, same law, deterministic
    lockstep) the same estimate, errors, voltages and published states, bit for bit."""
    n = load_scenario(inprocess.run / "scenario.toml").robot_count
    here = {k: read_trace(trace_path(inprocess.run, k)) for k in range(n)}
    sent_here = {s for trace in here.values() for _, s in trace.published}
    for k in range(n):
        for topic, schema in _firmware_channels(k).items():
            assert inprocess.schema_of[topic] == schema
        rig = read_trace(trace_path(lockstep.run, k))
        assert np.array_equal(rig.ticks, here[k].ticks) and np.array_equal(rig.flags, here[k].flags)
        assert np.array_equal(rig.values, here[k].values, equal_nan=True)
        assert rig.published == here[k].published
        # In process a firmware is handed every robot's latest state; on the rig the latest to have arrived
        # of the robots it watches (spatial subscriptions, README "Scale"), which the law treats the same.
        # Either way, states the in-process senders published.
        assert all(state in sent_here for _, states in rig.neighbours for state in states)
        assert len(rig.neighbours) == len(here[k].neighbours)


def test_estimate_one_per_tick_within_dead_reckoning_error_of_the_truth(lockstep: Export) -> None:
    truth = _truth(lockstep.run)
    s = load_scenario(lockstep.run / "scenario.toml")
    view = TruthView.of(truth, s.robot_count)
    times = np.round(view.t * 1e9).astype(np.int64).tolist()
    for k in range(s.robot_count):
        trace = read_trace(trace_path(lockstep.run, k))
        assert trace.ticks.tolist() == list(range(len(truth))) and trace.cut_short_bytes == 0
        estimates = lockstep.messages[f"/robot{k}/estimate"]
        states = lockstep.messages[f"/robot{k}/firmware"]
        assert [t for t, _, _ in estimates] == [t for t, _, _ in states] == times  # one per tick, at its time
        x = np.array([[p.pose.position.x, p.pose.position.y] for _, _, p in estimates])
        error = np.hypot(x[:, 0] - view.x[:, k], x[:, 1] - view.y[:, k])
        # Dead reckoning from quantised encoder counts over 1 s: micrometres, and never zero after the start.
        assert error.max() < 1e-4 and error[-1] > 0
        assert [m.position_error_m for _, _, m in states] == pytest.approx(error.tolist(), abs=1e-12)
        theta = np.array([m.theta_rad for _, _, m in states])
        assert np.abs(np.remainder(theta - view.theta[:, k] + np.pi, 2 * np.pi) - np.pi).max() < 1e-3
        assert [t for _, t, _ in states] == trace.wall_ns.tolist()  # publish time: when it was recorded
        # The voltages it computed are what its CAN command carried, to the frame's 1 mV.
        commands = lockstep.messages[f"/can/vcan{k}/MotorVoltageCmd"]
        assert len(commands) == len(states)
        for (_, _, state), (_, _, command) in zip(states, commands, strict=True):
            assert state.tick == command.plant_tick
            assert abs(state.right_v - command.voltage_right) <= 0.0005 + 1e-9
            assert abs(state.left_v - command.voltage_left) <= 0.0005 + 1e-9
            assert state.armed and command.enable == 1


def test_firmware_errors_are_its_own_and_near_the_truths(lockstep: Export) -> None:
    s = load_scenario(lockstep.run / "scenario.toml")
    for spec in s.followers:
        k = spec.index
        errors = lockstep.messages[f"/robot{k}/firmware_errors"]
        truth_errors = lockstep.messages[f"/formation/errors/robot{k}"]
        assert [t for t, _, _ in errors] == [t for t, _, _ in truth_errors]
        trace = read_trace(trace_path(lockstep.run, k))
        assert [m.distance_error_m for _, _, m in errors] == trace.field("e_l_m").tolist()
        assert all(m.parent_known and m.parent == spec.parent for _, _, m in errors)
        for (_, _, mine), (_, _, true) in zip(errors, truth_errors, strict=True):
            assert mine.truth_distance_error_m == true.distance_error_m
            # Its estimate and the parent's state of the last exchange (up to 10 ticks old, extrapolated with
            # its velocity) against the truth: millimetres while the fleet accelerates from rest.
            assert abs(mine.distance_error_m - true.distance_error_m) < 5e-3
            assert abs(mine.bearing_error_rad - true.bearing_error_rad) < 5e-3


def _state_fields(state: Any) -> dict[str, Any]:
    """A decoded NeighbourState's fields but its age (the two schemas' classes are not comparable as such)."""
    fields = {f.name: v for f, v in state.ListFields() if f.name not in ("age_s", "timestamp")}
    return {**fields, "timestamp": state.timestamp.ToNanoseconds()}


def test_neighbour_states_are_what_their_senders_published(lockstep: Export) -> None:
    """Every state a firmware was handed is, field for field, one its sender's trace says it published."""
    n = load_scenario(lockstep.run / "scenario.toml").robot_count
    published = {k: {m.stamp_ns: m for _, _, m in lockstep.messages[f"/robot{k}/published"]} for k in range(n)}
    every = load_scenario(lockstep.run / "scenario.toml").exchange_every
    for k in range(n):
        messages = lockstep.messages[f"/robot{k}/neighbours"]
        # Lockstep: a new set at tick 0 (the start states) and at each tick after an exchange tick.
        assert [m.tick for _, _, m in messages] == [0, *range(1, len(_truth(lockstep.run)), every)]
        compared = 0
        for t_ns, _, message in messages:
            assert sorted(st.robot for st in message.states) == [j for j in range(n) if j != k]
            for state in message.states:
                sent = published[state.robot][state.stamp_ns]
                assert _state_fields(state) == _state_fields(sent)  # every field, bit for bit
                assert state.age_s == pytest.approx((t_ns - state.stamp_ns) * 1e-9)
                compared += 1
        assert compared == (n - 1) * len(messages)


def test_mavlink_channels_are_every_tlog_packet_at_its_tick(lockstep: Export) -> None:
    """No ground station in this run: the vehicles' telemetry only, robot by robot, as mavutil reads the tlog."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(lockstep.run / "mavlink" / "from_vehicles.tlog"), dialect="common")
    packets = []
    while (msg := log.recv_match()) is not None:
        packets.append(msg)
    log.close()
    assert packets and (lockstep.run / "mavlink" / "from_ground.tlog").stat().st_size == 0
    n = load_scenario(lockstep.run / "scenario.toml").robot_count
    total = 0
    for k in range(n):
        messages = lockstep.messages[f"/mavlink/robot{k}/out"]
        mine = [m for m in packets if m.get_srcSystem() == k + 1]
        assert [m.name for _, _, m in messages] == [m.get_type() for m in mine]
        assert [m.raw for _, _, m in messages] == [bytes(m.get_msgbuf()).hex().upper() for m in mine]
        assert [p for _, p, _ in messages] == [round(m._timestamp * 1e6) * 1000 for m in mine]
        assert {m.direction for _, _, m in messages} == {"out"} and {m.sysid for _, _, m in messages} == {k + 1}
        assert "HEARTBEAT" in {m.name for _, _, m in messages}
        for t_ns, _, m in messages:
            fields = json.loads(m.fields_json)
            assert m.timestamp.ToNanoseconds() == t_ns == m.plant_tick * 2_000_000
            if "time_boot_ms" in fields:  # simulated time at the tick it was sent: placed at or just after it
                assert 0 <= t_ns * 1e-6 - fields["time_boot_ms"] <= 50.0, (m.name, t_ns, fields)
        total += len(messages)
    assert total == len(packets)


def test_fast_candump_reader_matches_python_can(lockstep: Export, tmp_path: Path) -> None:
    log = lockstep.run / "can" / "vcan1.log"
    lazy, dropped = _read_log(log)
    frames = list(lazy)
    reference = read_candump(log)
    assert dropped == 0
    assert [(f.can_id, f.data, f.channel) for f in frames] == \
        [(m.arbitration_id, bytes(m.data), m.channel) for m in reference]
    assert all(abs(f.wall_ns * 1e-9 - m.timestamp) < 1e-6 for f, m in zip(frames, reference, strict=True))
    # A line it does not parse itself (a remote frame) goes through python-can's reader,
    # and a cut-short last line (a process stopped mid-write) is dropped and counted.
    other = tmp_path / "vcan9.log"
    other.write_text("(1.000000) vcan9 123#R\n(1.500000) vcan9 080#0100000002000000 R\n(2.0000")
    lazy, dropped = _read_log(other)
    frames = list(lazy)
    assert dropped == 1
    assert [(f.can_id, f.remote, f.wall_ns) for f in frames] == [(0x123, True, 1_000_000_000),
                                                                (0x80, False, 1_500_000_000)]


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.mcap"))
    return dst


@pytest.mark.parametrize("damage, message", [
    ("no_dir", "no such directory"),
    ("no_truth", "is not a run directory (no truth.csv)"),
    ("cut_truth", "truth.csv line"),
    ("bad_scenario", "scenario.toml"),
    ("bad_log", "vcan2.log line 3: not a candump -L line"),
])
def test_missing_or_corrupt_run_dir_is_a_clear_error(lockstep: Export, tmp_path: Path, damage: str, message: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "missing" if damage == "no_dir" else _copy_run(lockstep.run, tmp_path / "run")
    if damage == "no_truth":
        (run / "truth.csv").unlink()
    elif damage == "cut_truth":
        text = (run / "truth.csv").read_text()
        (run / "truth.csv").write_text(text[: len(text) // 2])
    elif damage == "bad_scenario":
        (run / "scenario.toml").write_text("duration_s = -1\n")
    elif damage == "bad_log":
        lines = (run / "can" / "vcan2.log").read_text().splitlines(keepends=True)
        lines[2] = "this is not a frame\n"
        (run / "can" / "vcan2.log").write_text("".join(lines))
    with pytest.raises(RunDirectoryError, match=re.escape(message)):
        write_mcap(run)
    assert main([str(run)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mcap_export: ") and err.count("\n") == 1 and message in err
    if run.exists():
        assert not list(run.glob("*.mcap")) and not list(run.glob(".*.partial"))  # nothing left half-written


def test_no_can_option_and_unwritable_output(lockstep: Export, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "light.mcap"
    assert main([str(lockstep.run), "--out", str(out), "--no-can", "--scene-rate", "10"]) == 0
    light = Export(lockstep.run, out)
    assert not [t for t in light.topics if t.startswith("/can/")]
    assert len(light.messages["/scene/formation"]) == 10 + 1
    assert "wrote" in capsys.readouterr().err
    assert main([str(lockstep.run), "--out", str(tmp_path / "no" / "such" / "dir" / "x.mcap")]) == 2
    assert "cannot write" in capsys.readouterr().err
