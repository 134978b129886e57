"""VescCanCodec against the VESC firmware's own byte layouts and against cantools."""

from __future__ import annotations

import doctest
import importlib.resources
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

import protocols.vesc_codec
from protocols.can_codec import Sync, Wheel
from protocols.can_layout import DbcLayoutError, FrameLengthError, SignalRangeError, UnknownFrameError
from protocols.vesc_codec import (
    SetDuty,
    VescCanCodec,
    VescCommand,
    VescStatus,
    VescStatus4,
    VescStatus5,
    vesc_id,
)

CODEC = VescCanCodec.load_file()
DB = CODEC.database
FRAMES = [message.name for message in DB.messages]
DBC_TEXT = (importlib.resources.files("protocols") / "vesc.dbc").read_text(encoding="utf-8")


def to_typed(frame: str, v: dict) -> object:
    wheel = Wheel.RIGHT if frame.endswith("Right") else Wheel.LEFT
    if frame == "Sync":
        return Sync(v["tick"], v["sim_time_us"])
    if frame.startswith("VescSetDuty"):
        return SetDuty(wheel, v["duty"])
    if frame.startswith("VescStatus4"):
        return VescStatus4(wheel, v["temp_fet"], v["temp_motor"], v["current_in"], v["pid_pos"])
    if frame.startswith("VescStatus5"):
        return VescStatus5(wheel, v["tachometer"], v["v_in"])
    return VescStatus(wheel, v["erpm"], v["current"], v["duty"])


def signal_values(frame: str) -> st.SearchStrategy[dict]:
    strategies = {}
    for signal in DB.get_message_by_name(frame).signals:
        if signal.scale == 1 and signal.offset == 0:
            strategies[signal.name] = st.integers(int(signal.minimum), int(signal.maximum))
        else:
            strategies[signal.name] = st.floats(signal.minimum, signal.maximum)
    return st.fixed_dictionaries(strategies)


def buffer_append(*fields: tuple[str, int]) -> bytes:
    """The VESC firmware's buffer_append_int16/int32: big-endian two's complement."""
    return b"".join(struct.pack(">h" if kind == "int16" else ">i", value) for kind, value in fields)


@pytest.mark.parametrize("frame", FRAMES)
@given(data=st.data())
def test_every_frame_matches_cantools_and_round_trips(frame: str, data: st.DataObject) -> None:
    values = data.draw(signal_values(frame))
    message = to_typed(frame, values)
    frame_id, payload = CODEC.encode(message)
    dbc = DB.get_message_by_name(frame)
    assert frame_id == dbc.frame_id
    assert CODEC.is_extended(frame_id) == dbc.is_extended_frame
    assert payload == bytes(dbc.encode(values, strict=True))
    decoded = CODEC.decode(frame_id, payload)
    assert CODEC.encode(decoded) == (frame_id, payload)
    reference = dbc.decode(payload, decode_choices=False)
    assert list(decoded)[1 if frame != "Sync" else 0:] == [reference[s.name] for s in dbc.signals]


def test_known_bytes_from_the_vesc_sources_scaling() -> None:
    """Frames as comm_can.c builds them: (command << 8) | id, value * scale, big-endian."""
    # comm_can_set_duty(1, 0.5): buffer_append_int32((int32_t)(0.5 * 100000.0))
    assert CODEC.encode(SetDuty(Wheel.RIGHT, 0.5)) == (0x001, buffer_append(("int32", 50_000)))
    assert CODEC.encode(SetDuty(Wheel.LEFT, -0.25)) == (0x002, bytes.fromhex("ffff9e58"))
    # comm_can_send_status1: rpm int32, current * 1e1 int16, duty * 1e3 int16
    assert CODEC.encode(VescStatus(Wheel.RIGHT, 1234, 2.5, -0.1)) == (
        0x901, buffer_append(("int32", 1234), ("int16", 25), ("int16", -100)))
    assert CODEC.encode(VescStatus(Wheel.RIGHT, 1234, 2.5, -0.1))[1].hex() == "000004d20019ff9c"
    # comm_can_send_status4: temps * 1e1, current in * 1e1, pid pos * 50
    assert CODEC.encode(VescStatus4(Wheel.LEFT, 25.0, 31.5, -1.2, 180.0)) == (
        0x1002, buffer_append(("int16", 250), ("int16", 315), ("int16", -12), ("int16", 9000)))
    # comm_can_send_status5: tachometer int32, v_in * 1e1 int16, then int16 0 (reserved)
    assert CODEC.encode(VescStatus5(Wheel.RIGHT, -70_000, 12.3)) == (
        0x1B01, buffer_append(("int32", -70_000), ("int16", 123), ("int16", 0)))
    # documentation/comm_can.md's example id: SET_CURRENT (1) to VESC 23 is 0x0117.
    assert vesc_id(VescCommand.STATUS, 23) == 0x0917 and vesc_id(VescCommand.SET_DUTY, 23) == 0x0017


def test_ids_follow_the_vesc_rule_and_sync_is_standard() -> None:
    ids = CODEC.ids
    assert (ids.controller_id_right, ids.controller_id_left) == (1, 2)
    for wheel_id, (duty, s1, s4, s5) in ((1, (ids.set_duty_right, ids.status_right, ids.status_4_right,
                                                ids.status_5_right)),
                                         (2, (ids.set_duty_left, ids.status_left, ids.status_4_left,
                                              ids.status_5_left))):
        assert (duty, s1, s4, s5) == tuple(vesc_id(c, wheel_id) for c in VescCommand)
        assert all(CODEC.is_extended(i) for i in (duty, s1, s4, s5))
    assert ids.sync == 128 and not CODEC.is_extended(ids.sync)
    assert ids.commands == {1, 2}


def test_strictness() -> None:
    with pytest.raises(SignalRangeError, match="duty"):
        CODEC.encode(SetDuty(Wheel.RIGHT, 1.5))
    with pytest.raises(FrameLengthError):
        CODEC.decode(0x001, bytes(8))
    with pytest.raises(UnknownFrameError):
        CODEC.decode(0x003, bytes(4))
    with pytest.raises(SignalRangeError):  # a duty beyond +-1 in a status frame: not a VESC's
        CODEC.decode(0x901, buffer_append(("int32", 0), ("int16", 0), ("int16", 1001)))


@pytest.mark.parametrize(("old", "new", "match"), [
    ("BO_ 2147485953 VescStatusRight", "BO_ 2147485955 VescStatusRight", "controller id"),
    ("BO_ 2147483649 VescSetDutyRight", "BO_ 2147483904 VescSetDutyRight", "command id 0"),
    (" SG_ v_in : 39|16@0-", " SG_ v_in : 38|16@0-", "big-endian"),
])
def test_bad_dbcs_are_refused(old: str, new: str, match: str) -> None:
    assert old in DBC_TEXT
    with pytest.raises(DbcLayoutError, match=match):
        VescCanCodec.load_string(DBC_TEXT.replace(old, new, 1))


def test_docstring_examples() -> None:
    assert doctest.testmod(protocols.vesc_codec).failed == 0
