"""The MAVLink vehicle driven by a scripted ground station (a second pymavlink object, in memory)."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

import firmware_py.mavlink_vehicle as mv
from firmware_py.mavlink_vehicle import Arm, MavlinkVehicle, Mode, SetMode, VehicleState

KEY = bytes(range(32))
SYS = 3
STATE = VehicleState(0.0, 30.0, 40.0, 0.0, 1.0, 2.0, 0.5, 23.9, {"e_l": 0.01, "e_phi": -0.02})


class Gcs:
    """Ground station 255/190: packs messages for the vehicle, parses its replies."""

    def __init__(self, key: bytes | None = None, timestamp: int = 1) -> None:
        self.packets: list[bytes] = []
        self.mav = mav.MAVLink(self, 255, 190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = key, True
            self.mav.signing.timestamp = timestamp

    def write(self, data: bytes) -> None:
        self.packets.append(bytes(data))

    def pack(self, msg: mav.MAVLink_message) -> bytes:
        self.mav.send(msg)
        return self.packets.pop()

    def parse(self, datagrams: list[bytes]) -> list[mav.MAVLink_message]:
        msgs = []
        for datagram in datagrams:
            got = self.mav.parse_buffer(datagram)
            assert got is not None and len(got) == 1 and got[0].get_type() != "BAD_DATA", got
            msgs.extend(got)
        return msgs

    def talk(self, vehicle: MavlinkVehicle, msg: mav.MAVLink_message, t_s: float = 1.0) -> list:
        return self.parse(vehicle.receive(self.pack(msg), t_s))

    def command(self, vehicle: MavlinkVehicle, command: int, *params: float, target: int = SYS) -> list:
        p = (list(params) + [0.0] * 7)[:7]
        return self.talk(vehicle, self.mav.command_long_encode(target, 1, command, 0, *p))


def make_vehicle(leader: bool = False, key: bytes | None = None, n_params: int = 3) -> MavlinkVehicle:
    specs = [mv.ParamSpec("K_GAIN", 1.0, 0.0, 0.1 * 10, "gain"), mv.ParamSpec("L_MAX_M", 0.05, 0.0, 0.1, "limit")]
    specs += [mv.ParamSpec(f"P{i:02d}", float(i), -100.0, 100.0) for i in range(n_params - 2)]
    return MavlinkVehicle(mv.MavlinkConfig(system_id=SYS, is_leader=leader, signing_key=key), mv.ParameterTable(specs))


def by_type(msgs: list, name: str) -> list:
    return [m for m in msgs if m.get_type() == name]


def ack(msgs: list) -> tuple[int, int]:
    (a,) = by_type(msgs, "COMMAND_ACK")
    assert (a.target_system, a.target_component) == (255, 190)
    return a.command, a.result


def test_heartbeat_starts_armed_in_formation_then_reports_disarm_and_mode() -> None:
    v, gcs = make_vehicle(), Gcs()
    (hb,) = by_type(gcs.parse(v.telemetry(0.0, STATE)), "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.custom_mode) == (mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_GENERIC, 10)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == mav.MAV_STATE_ACTIVE and hb.get_srcSystem() == SYS
    assert ack(gcs.command(v, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)) == (400, mav.MAV_RESULT_ACCEPTED)
    hold = Mode.HOLD.value
    assert ack(gcs.command(v, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, hold)) == (176, 0)
    assert v.take_actions() == [Arm(False), SetMode(Mode.HOLD)]
    (hb,) = by_type(gcs.parse(v.telemetry(1.0, STATE)), "HEARTBEAT")
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 4
    assert hb.system_status == mav.MAV_STATE_STANDBY and not v.armed and v.mode is Mode.HOLD


def count_telemetry(v: MavlinkVehicle, seconds: float = 10.0, hz: int = 500) -> dict[str, int]:
    counts: dict[str, int] = {}
    for k in range(round(seconds * hz)):
        t = k / hz
        for m in Gcs().parse(v.telemetry(t, STATE._replace(t_s=t))):
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_telemetry_rates_in_simulated_time() -> None:
    counts = count_telemetry(make_vehicle())
    assert counts == {"HEARTBEAT": 10, "ATTITUDE": 100, "LOCAL_POSITION_NED": 100, "GLOBAL_POSITION_INT": 100,
                      "SYS_STATUS": 10, "BATTERY_STATUS": 10, "NAMED_VALUE_FLOAT": 20}
    assert count_telemetry(make_vehicle(leader=True), hz=7)["MISSION_CURRENT"] == 10  # ticks off the deadlines


def test_set_message_interval_and_request_message() -> None:
    v, gcs = make_vehicle(), Gcs()
    assert ack(gcs.command(v, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 500_000))[1] == 0
    assert ack(gcs.command(v, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HEARTBEAT, -1))[1] == 0
    assert ack(gcs.command(v, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000))[1] == mav.MAV_RESULT_DENIED
    counts = count_telemetry(v)
    assert counts["ATTITUDE"] == 20 and "HEARTBEAT" not in counts
    replies = gcs.command(v, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack(replies) == (512, 0) and by_type(replies, "AUTOPILOT_VERSION")[0].uid == SYS
    assert by_type(gcs.command(v, mav.MAV_CMD_REQUEST_MESSAGE, 0), "HEARTBEAT")


def test_ned_and_geodetic_conversion_against_hand_computed_values() -> None:
    gcs = Gcs()
    msgs = gcs.parse(make_vehicle().telemetry(0.0, STATE._replace(t_s=2.5)))
    (att,), (loc,), (glo,) = (by_type(msgs, n) for n in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"))
    assert att.yaw == pytest.approx(math.pi / 2) and att.yawspeed == pytest.approx(-0.5)  # facing east
    assert (loc.x, loc.y, loc.z, loc.vx, loc.vy) == (40.0, 30.0, 0.0, 2.0, 1.0) and loc.time_boot_ms == 2500
    # 40 m north: 40 / 6378137 rad = 3.59326e-4 deg; 30 m east: 30 / (6378137 cos 47.397742 deg) = 3.98128e-4 deg
    assert (glo.lat, glo.lon, glo.alt, glo.relative_alt) == (473981013, 85459921, 488000, 0)
    assert (glo.vx, glo.vy, glo.hdg) == (200, 100, 9000)
    for theta, yaw, hdg in ((math.pi / 2, 0.0, 0), (math.pi, -math.pi / 2, 27000), (-math.pi / 2, math.pi, 18000)):
        (g,) = by_type(gcs.parse(make_vehicle().telemetry(0.0, STATE._replace(theta_rad=theta))),
                       "GLOBAL_POSITION_INT")
        assert mv.yaw_ned_from_theta(theta) == pytest.approx(yaw) and g.hdg == hdg


@given(st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-50, 50))
def test_geodetic_round_trip_and_yaw_range(x: float, y: float, theta: float) -> None:
    lat, lon = mv.world_to_geodetic(x, y, 47.397742, 8.545594)
    assert mv.geodetic_to_world(lat, lon, 47.397742, 8.545594) == pytest.approx((x, y), abs=1e-6)
    assert -math.pi < mv.yaw_ned_from_theta(theta) <= math.pi
    assert math.cos(mv.yaw_ned_from_theta(theta)) == pytest.approx(math.sin(theta), abs=1e-9)  # north component


@given(st.lists(st.floats(), min_size=8, max_size=8))
@example([1e308] * 8)
@example([-math.inf] * 8)
@example([math.nan] * 8)
def test_telemetry_of_any_state_is_sent(values: list[float]) -> None:
    state = VehicleState(0.0, *values[:7], {"e_l": values[7]})
    assert by_type(Gcs().parse(make_vehicle(leader=True).telemetry(0.0, state)), "SYS_STATUS")


def test_arm_disarm_ack_and_action_and_commands_for_others_ignored() -> None:
    v, gcs = make_vehicle(), Gcs()
    assert ack(gcs.command(v, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)) == (400, mav.MAV_RESULT_ACCEPTED)
    assert ack(gcs.command(v, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=0)) == (400, 0)  # broadcast
    assert ack(gcs.command(v, mav.MAV_CMD_COMPONENT_ARM_DISARM, 2)) == (400, mav.MAV_RESULT_DENIED)
    assert gcs.command(v, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=SYS + 1) == []
    assert v.take_actions() == [Arm(False), Arm(True)] and v.armed and v.stats.not_for_us == 1


def test_mode_change_and_guided_refused_on_a_follower() -> None:
    follower, leader, gcs = make_vehicle(), make_vehicle(leader=True), Gcs()
    custom = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    guided = Mode.GUIDED.value
    assert ack(gcs.command(follower, mav.MAV_CMD_DO_SET_MODE, custom, guided)) == (176, mav.MAV_RESULT_DENIED)
    assert ack(gcs.command(follower, mav.MAV_CMD_DO_SET_MODE, custom, 7))[1] == mav.MAV_RESULT_DENIED
    assert ack(gcs.command(follower, mav.MAV_CMD_DO_SET_MODE, 0, 0))[1] == mav.MAV_RESULT_DENIED  # no custom flag
    assert follower.take_actions() == [] and follower.mode is Mode.FORMATION
    assert ack(gcs.command(leader, mav.MAV_CMD_DO_SET_MODE, custom, guided)) == (176, mav.MAV_RESULT_ACCEPTED)
    assert ack(gcs.talk(leader, gcs.mav.set_mode_encode(SYS, custom, Mode.HOLD.value))) == (11, 0)  # legacy SET_MODE
    assert leader.take_actions() == [SetMode(Mode.GUIDED), SetMode(Mode.HOLD)]


def test_unknown_command_is_unsupported() -> None:
    v, gcs = make_vehicle(), Gcs()
    assert ack(gcs.command(v, 31000, 1, 2, 3)) == (31000, mav.MAV_RESULT_UNSUPPORTED)
    msg = gcs.mav.command_int_encode(SYS, 1, 0, 31001, 0, 0, 0, 0, 0, 0, 0, 0, math.nan)
    assert ack(gcs.talk(v, msg)) == (31001, mav.MAV_RESULT_UNSUPPORTED) and v.stats.unknown_commands == 2


def test_full_parameter_download_and_reads() -> None:
    v, gcs = make_vehicle(n_params=40), Gcs()
    values = gcs.talk(v, gcs.mav.param_request_list_encode(SYS, 1))
    assert sorted(m.param_index for m in values) == list(range(40))
    assert {(m.param_count, m.param_type) for m in values} == {(40, mav.MAV_PARAM_TYPE_REAL32)}
    assert {m.param_id: m.param_value for m in values}["P10"] == 10.0
    (by_index,) = gcs.talk(v, gcs.mav.param_request_read_encode(SYS, 1, b"", 3))
    (by_name,) = gcs.talk(v, gcs.mav.param_request_read_encode(SYS, 1, b"L_MAX_M", -1))
    assert (by_index.param_id, by_name.param_index) == ("P01", 1) and by_name.param_value == pytest.approx(0.05)
    assert gcs.talk(v, gcs.mav.param_request_read_encode(SYS, 1, b"NOPE", -1)) == []


def test_param_set_accepted_refused_and_unknown() -> None:
    v, gcs = make_vehicle(), Gcs()
    (echo,) = gcs.talk(v, gcs.mav.param_set_encode(SYS, 1, b"L_MAX_M", 0.1, mav.MAV_PARAM_TYPE_REAL32))
    assert echo.param_id == "L_MAX_M" and echo.param_value == pytest.approx(0.1)
    assert v.take_actions() == [mv.ParamChanged("L_MAX_M", 0.1)] and v.params.get("L_MAX_M") == 0.1  # the bound
    (echo,) = gcs.talk(v, gcs.mav.param_set_encode(SYS, 1, b"K_GAIN", 5.0, mav.MAV_PARAM_TYPE_REAL32))
    assert echo.param_value == 1.0 and v.take_actions() == [] and v.stats.param_refused == 1
    (echo,) = gcs.talk(v, gcs.mav.param_set_encode(SYS, 1, b"K_GAIN", math.nan, mav.MAV_PARAM_TYPE_REAL32))
    assert echo.param_value == 1.0 and v.params.get("K_GAIN") == 1.0
    (text,) = gcs.talk(v, gcs.mav.param_set_encode(SYS, 1, b"NOPE", 1.0, mav.MAV_PARAM_TYPE_REAL32))
    assert text.get_type() == "STATUSTEXT" and "NOPE" in text.text and v.stats.param_unknown == 1


def test_parameter_table_and_config_validation() -> None:
    table = mv.ParameterTable([mv.ParamSpec("A", 1.0, 0.0, 2.0), mv.ParamSpec("B", 0.0, -1.0, 1.0)])
    assert (table.names(), table.count, table.index("B"), table.by_index(0)) == (["A", "B"], 2, 1, "A")
    assert table.set("A", 2.0) == 2.0 and table.get("A") == 2.0
    with pytest.raises(mv.ParameterError, match=r"A = 2.5 outside its range \[0.0, 2.0\]"):
        table.set("A", 2.5)
    for bad in (lambda: mv.ParamSpec("X" * 17, 0, 0, 1), lambda: mv.ParamSpec("X", 2, 0, 1),
                lambda: mv.ParameterTable([mv.ParamSpec("A", 0, 0, 1)] * 2), lambda: table.get("C"),
                lambda: mv.MavlinkConfig(system_id=0), lambda: mv.MavlinkConfig(system_id=1, signing_key=b"k")):
        with pytest.raises(ValueError):
            bad()


LOCAL_ITEMS = [(10.0, 0.0), (10.0, 20.0), (-5.5, 20.0), (0.0, 0.0)]  # (north, east) [m]


def item(gcs: Gcs, seq: int, x: int, y: int, frame: int = mav.MAV_FRAME_LOCAL_NED, command: int = 16):
    return gcs.mav.mission_item_int_encode(SYS, 1, seq, frame, command, 0, 1, 0, 0, 0, 0, x, y, 0.0)


def upload(v: MavlinkVehicle, gcs: Gcs, items: list) -> list:
    """Answer each MISSION_REQUEST_INT with the item it asks for; returns the vehicle's last replies."""
    replies = gcs.talk(v, gcs.mav.mission_count_encode(SYS, 1, len(items)))
    while replies and replies[0].get_type() == "MISSION_REQUEST_INT":
        replies = gcs.talk(v, items[replies[0].seq])
    return replies


@pytest.mark.parametrize("frame", [mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT])
def test_mission_upload_of_four_waypoints_then_download(frame: int) -> None:
    v, gcs = make_vehicle(leader=True), Gcs()
    if frame == mav.MAV_FRAME_LOCAL_NED:  # x north, y east in m * 1e4
        xy = [(round(n * 1e4), round(e * 1e4)) for n, e in LOCAL_ITEMS]
    else:  # degE7
        xy = [tuple(round(d * 1e7) for d in mv.world_to_geodetic(e, n, 47.397742, 8.545594)) for n, e in LOCAL_ITEMS]
    (done,) = upload(v, gcs, [item(gcs, i, x, y, frame) for i, (x, y) in enumerate(xy)])
    assert done.get_type() == "MISSION_ACK" and done.type == mav.MAV_MISSION_ACCEPTED
    (action,) = v.take_actions()
    assert [pytest.approx(p, abs=0.01) for p in action.waypoints] == [(e, n) for n, e in LOCAL_ITEMS]
    (count,) = gcs.talk(v, gcs.mav.mission_request_list_encode(SYS, 1))
    (back,) = gcs.talk(v, gcs.mav.mission_request_int_encode(SYS, 1, 2))
    assert count.count == 4 and (back.seq, back.frame, back.x, back.y) == (2, frame, *xy[2])


@pytest.mark.parametrize("bad, result", [
    (dict(seq=2), mav.MAV_MISSION_INVALID_SEQUENCE),
    (dict(command=mav.MAV_CMD_NAV_LOITER_UNLIM), mav.MAV_MISSION_UNSUPPORTED),
    (dict(frame=mav.MAV_FRAME_BODY_NED), mav.MAV_MISSION_UNSUPPORTED_FRAME),
    (dict(x=round(20_000 * 1e4)), mav.MAV_MISSION_INVALID_PARAM5_X),
    (dict(y=0x7FFFFFFF), mav.MAV_MISSION_INVALID_PARAM6_Y),
    (dict(frame=mav.MAV_FRAME_GLOBAL_INT, x=910_000_000), mav.MAV_MISSION_INVALID_PARAM5_X),
    (dict(frame=mav.MAV_FRAME_GLOBAL_INT, x=473_977_420, y=1_900_000_000), mav.MAV_MISSION_INVALID_PARAM6_Y),
])
def test_bad_mission_item_refused_and_upload_dropped(bad: dict, result: int) -> None:
    v, gcs = make_vehicle(leader=True), Gcs()
    fields = dict(seq=1, x=0, y=0, frame=mav.MAV_FRAME_LOCAL_NED, command=16) | bad
    items = [item(gcs, 0, 0, 0), item(gcs, **fields), item(gcs, 2, 0, 0)]
    gcs.talk(v, gcs.mav.mission_count_encode(SYS, 1, 3))
    replies = gcs.talk(v, items[0])
    assert replies[0].get_type() == "MISSION_REQUEST_INT" and replies[0].seq == 1
    (refusal,) = gcs.talk(v, items[1])
    assert refusal.get_type() == "MISSION_ACK" and refusal.type == result
    assert gcs.talk(v, items[2]) == [] and v.take_actions() == [] and v.stats.mission_errors == 1


def test_mission_count_limits_follower_float_items_and_timeout() -> None:
    leader, follower, gcs = make_vehicle(leader=True), make_vehicle(), Gcs()
    (a,) = gcs.talk(follower, gcs.mav.mission_count_encode(SYS, 1, 2))
    assert a.type == mav.MAV_MISSION_UNSUPPORTED
    (a,) = gcs.talk(leader, gcs.mav.mission_count_encode(SYS, 1, 65))
    assert a.type == mav.MAV_MISSION_NO_SPACE
    gcs.talk(leader, gcs.mav.mission_count_encode(SYS, 1, 1))
    nan_item = gcs.mav.mission_item_encode(SYS, 1, 0, 1, 16, 0, 1, 0, 0, 0, 0, math.nan, 0.0, 0.0)
    assert gcs.talk(leader, nan_item)[0].type == mav.MAV_MISSION_INVALID_PARAM5_X
    assert gcs.talk(leader, gcs.mav.mission_count_encode(SYS, 1, 1), t_s=10.0)[0].seq == 0
    assert by_type(gcs.parse(leader.telemetry(11.2, STATE)), "MISSION_REQUEST_INT")[0].seq == 0  # re-request
    leader.telemetry(16.5, STATE)
    assert leader.stats.mission_timeouts == 1 and gcs.talk(leader, item(gcs, 0, 0, 0), t_s=16.6) == []
    float_item = gcs.mav.mission_item_encode(SYS, 1, 0, 1, 16, 0, 1, 0, 0, 0, 0, 4.0, 3.0, 0.0)
    gcs.talk(leader, gcs.mav.mission_count_encode(SYS, 1, 1), t_s=17.0)
    assert gcs.talk(leader, float_item, t_s=17.1)[0].type == mav.MAV_MISSION_ACCEPTED
    assert leader.take_actions() == [mv.MissionUploaded(((3.0, 4.0),))]


def test_guided_target_only_for_the_leader_in_guided() -> None:
    leader, follower, gcs = make_vehicle(leader=True), make_vehicle(), Gcs()

    def target(v: MavlinkVehicle, mask: int = 0) -> list:
        msg = gcs.mav.set_position_target_local_ned_encode(0, SYS, 1, mav.MAV_FRAME_LOCAL_NED, mask, 5.0, 2.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0, 0)
        return gcs.talk(v, msg)

    assert target(leader) == [] and target(follower) == [] and leader.take_actions() == []
    gcs.command(leader, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.GUIDED.value)
    leader.take_actions()
    assert target(leader) == [] and target(leader, mask=mav.POSITION_TARGET_TYPEMASK_X_IGNORE) == []
    assert leader.take_actions() == [mv.GuidedTarget(x_m=2.0, y_m=5.0)]
    assert leader.stats.guided_refused == 2 and follower.stats.guided_refused == 1


def test_garbage_datagrams_never_raise_and_are_counted() -> None:
    v, gcs = make_vehicle(), Gcs()
    good = gcs.pack(gcs.mav.command_long_encode(SYS, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    for datagram in (b"\x00\x01garbage", good[:-4], bytes(bad_crc), b"\xfd\xff", b""):
        assert v.receive(datagram, 1.0) == []
    assert v.stats.parse_errors == 4 and v.take_actions() == []
    assert ack(gcs.parse(v.receive(b"junk" + good, 1.0)))[1] == 0  # a good message after garbage still counts


HANDLED = [getattr(mav, f"MAVLink_{name}_message") for name in (
    "command_long", "command_int", "set_mode", "param_set", "param_request_read", "mission_count", "mission_item_int",
    "mission_item", "mission_request_int", "set_position_target_local_ned", "set_position_target_global_int")]
_FMT = {"float": "f", "int32_t": "i", "uint32_t": "I", "uint16_t": "H", "int16_t": "h", "uint8_t": "B", "int8_t": "b",
        "char": "c", "double": "d", "uint64_t": "Q", "int64_t": "q"}


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(HANDLED), st.binary(min_size=4, max_size=60), st.booleans())
def test_random_bytes_and_well_framed_random_payloads_never_raise(cls: type, payload: bytes, to_us: bool) -> None:
    """Random bytes, and valid frames (right CRC) of every handled message with arbitrary (NaN, huge) fields."""
    v, gcs = make_vehicle(leader=True), Gcs()
    v.receive(payload, 1.0)
    payload = bytearray(payload[: cls.unpacker.size])
    if to_us:  # address this vehicle, in sequence, so that the handlers run to the end
        for name, value in (("target_system", SYS), ("target_component", 1), ("seq", 0)):
            if name in cls.ordered_fieldnames:
                i = cls.ordered_fieldnames.index(name)
                pos = struct.calcsize("<" + "".join(_field_fmt(cls, f) for f in cls.ordered_fieldnames[:i]))
                packed = struct.pack("<" + _field_fmt(cls, name), value)
                payload[pos: pos + len(packed)] = packed[: max(len(payload) - pos, 0)]
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190, cls.id & 0xFFFF, cls.id >> 16)
    crc = mav.x25crc(header[1:] + payload + bytes([cls.crc_extra])).crc
    v.mode, errors = Mode.GUIDED, v.stats.parse_errors
    v.receive(gcs.pack(gcs.mav.mission_count_encode(SYS, 1, 2)), 1.0)  # an upload in progress
    v.receive(header + payload + struct.pack("<H", crc), 1.0)
    v.telemetry(1.0, STATE)
    assert v.stats.handler_errors == 0 and v.stats.parse_errors == errors


def _field_fmt(cls: type, name: str) -> str:
    """struct format of one field (wire order: ordered_fieldnames; types listed in fieldnames order)."""
    length = cls.array_lengths[cls.ordered_fieldnames.index(name)]
    return _FMT[cls.fieldtypes[cls.fieldnames.index(name)]] * max(length, 1)


def test_signing_accepts_signed_refuses_unsigned_and_wrong_key() -> None:
    v, gcs = make_vehicle(key=KEY), Gcs(key=KEY)
    arm = gcs.mav.command_long_encode(SYS, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
    signed = gcs.pack(arm)
    replies = v.receive(signed, 1.0)
    assert ack(gcs.parse(replies)) == (400, 0) and v.take_actions() == [Arm(False)]
    assert all(r[2] & mav.MAVLINK_IFLAG_SIGNED for r in replies + v.telemetry(1.0, STATE))
    assert gcs.parse(v.telemetry(2.0, STATE))  # the station verifies the vehicle's signatures
    assert v.receive(signed, 1.1) == [] and v.stats.bad_signature == 1  # replayed
    assert v.receive(Gcs().pack(arm), 1.2) == [] and v.stats.refused_unsigned == 1
    # Same stream (link 0, 255/190), wrong key, timestamp far ahead: refused, and it does not lock the station out.
    assert v.receive(Gcs(key=bytes(32), timestamp=10**9).pack(arm), 1.3) == [] and v.stats.bad_signature == 2
    assert ack(gcs.parse(v.receive(gcs.pack(arm), 1.4))) == (400, 0) and v.take_actions() == [Arm(False)]
    received = v.stats.received
    v.receive(Gcs().pack(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0)), 1.5)  # unsigned HEARTBEAT: allowed
    assert v.stats.received == received + 1 and v.take_actions() == []


def test_a_motor_fault_is_reported_in_sys_status_and_by_statustext() -> None:
    gs, vehicle = Gcs(), make_vehicle()
    healthy = by_type(gs.parse(vehicle.telemetry(0.0, STATE)), "SYS_STATUS")[0]
    motors = mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert healthy.onboard_control_sensors_health & motors
    faulted = by_type(gs.parse(vehicle.telemetry(1.0, STATE._replace(motor_fault=True))), "SYS_STATUS")[0]
    assert faulted.onboard_control_sensors_present & motors and not faulted.onboard_control_sensors_health & motors
    (text,) = gs.parse([vehicle.status_text("Motor driver over-current: holding", critical=True)])
    assert text.get_type() == "STATUSTEXT" and text.severity == mav.MAV_SEVERITY_CRITICAL
    assert text.text == "Motor driver over-current: holding"
