"""Fast, strict codec for the VESC CAN bus, compiled from ``vesc.dbc``.

The VESC profile's counterpart of :class:`protocols.can_codec.RobotCanCodec`:
``protocols/vesc.dbc`` is the one definition of the frames (the VESC
firmware's own, github.com/vedderb/bldc: ``documentation/comm_can.md``,
``comm/comm_can.c``, ``datatypes.h``), compiled once into ``struct``
layouts by :mod:`protocols.can_layout`. Every VESC frame has a 29-bit id
``(command id << 8) | controller id`` (:func:`vesc_id`) and big-endian
scaled integers; the VESC protocol has no CRC and no rolling counter. Two
controllers per robot, one per wheel; the lockstep ``Sync`` of the rig
(standard 11-bit id, the reference bus's frame) rides on the same bus.

Value rules as :mod:`protocols.can_codec` (``round`` to the nearest LSB on
encode, ``raw * scale`` on decode, DBC ranges enforced both ways). The
VESC itself truncates toward zero when it scales (``(int32_t)(x * 1e5)``);
the emulated VESC (``plant/vesc.py``) truncates its values before encoding,
so its bytes are the real one's.

Exceptions: those of :mod:`protocols.can_layout` (``CanCodecError`` and
its subclasses).
"""

from __future__ import annotations

import enum
import importlib.resources
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

from protocols.can_codec import Sync, Wheel
from protocols.can_layout import (
    CanCodecError,
    DbcLayoutError,
    MessageLayout,
    SignalTypeError,
    UnknownFrameError,
    compile_message,
)

if TYPE_CHECKING:
    from os import PathLike

    from cantools.database.can import Database

__all__ = [
    "CanCodecError",
    "SetDuty",
    "VescCanCodec",
    "VescCommand",
    "VescFrameIds",
    "VescMessage",
    "VescStatus",
    "VescStatus4",
    "VescStatus5",
    "vesc_id",
]

DBC_RESOURCE = "vesc.dbc"
"""Name of the packaged VESC DBC inside the ``protocols`` package."""


class VescCommand(enum.IntEnum):
    """``CAN_PACKET_ID`` values of the frames used here (bldc ``datatypes.h``)."""

    SET_DUTY = 0
    STATUS = 9
    STATUS_4 = 16
    STATUS_5 = 27


def vesc_id(command: VescCommand, controller_id: int) -> int:
    """The 29-bit id of a VESC frame: ``command << 8 | controller_id``.

    >>> hex(vesc_id(VescCommand.STATUS_5, 2))
    '0x1b02'
    """
    if not 0 <= controller_id <= 0xFF:
        raise ValueError(f"VESC controller id must be in [0, 255], got {controller_id!r}")
    return (int(command) << 8) | controller_id


class SetDuty(NamedTuple):
    """``CAN_PACKET_SET_DUTY`` to one wheel's VESC: duty cycle in [-1, 1], LSB 1e-5."""

    wheel: Wheel
    duty: float


class VescStatus(NamedTuple):
    """``CAN_PACKET_STATUS``: electrical RPM (int), motor current [A] (LSB 0.1 A), duty (LSB 0.001)."""

    wheel: Wheel
    erpm: int
    current_a: float
    duty: float


class VescStatus4(NamedTuple):
    """``CAN_PACKET_STATUS_4``: FET and motor temperature [degC], input current [A], PID position [deg]."""

    wheel: Wheel
    temp_fet_c: float
    temp_motor_c: float
    current_in_a: float
    pid_pos_deg: float


class VescStatus5(NamedTuple):
    """``CAN_PACKET_STATUS_5``: tachometer (int32 steps, 6 per electrical revolution), input voltage [V]."""

    wheel: Wheel
    tachometer: int
    input_voltage_v: float


VescMessage = Sync | SetDuty | VescStatus | VescStatus4 | VescStatus5
"""Any typed message of the VESC bus."""


@dataclass(frozen=True, slots=True)
class VescFrameIds:
    """Arbitration ids of the VESC bus frames (29-bit but for ``sync``), read from the DBC."""

    sync: int
    controller_id_right: int
    controller_id_left: int
    set_duty_right: int
    set_duty_left: int
    status_right: int
    status_left: int
    status_4_right: int
    status_4_left: int
    status_5_right: int
    status_5_left: int

    @property
    def commands(self) -> frozenset[int]:
        """The ids the firmware sends each period (one SET_DUTY per wheel)."""
        return frozenset((self.set_duty_right, self.set_duty_left))


# DBC frame name -> (its data signals in the order the typed message passes them, command id, wheel)
_BINDINGS: dict[str, tuple[tuple[str, ...], VescCommand | None, Wheel | None]] = {
    "Sync": (("tick", "sim_time_us"), None, None),
    **{f"VescSetDuty{side}": (("duty",), VescCommand.SET_DUTY, wheel)
       for side, wheel in (("Right", Wheel.RIGHT), ("Left", Wheel.LEFT))},
    **{f"VescStatus{side}": (("erpm", "current", "duty"), VescCommand.STATUS, wheel)
       for side, wheel in (("Right", Wheel.RIGHT), ("Left", Wheel.LEFT))},
    **{f"VescStatus4{side}": (("temp_fet", "temp_motor", "current_in", "pid_pos"), VescCommand.STATUS_4, wheel)
       for side, wheel in (("Right", Wheel.RIGHT), ("Left", Wheel.LEFT))},
    **{f"VescStatus5{side}": (("tachometer", "v_in"), VescCommand.STATUS_5, wheel)
       for side, wheel in (("Right", Wheel.RIGHT), ("Left", Wheel.LEFT))},
}


def _can_database(database: object) -> Database:
    from cantools.database.can import Database as CanDatabase

    if not isinstance(database, CanDatabase):
        raise DbcLayoutError(f"expected a CAN database, got {type(database).__name__}")
    return database


class VescCanCodec:
    """Typed, strict encoder and decoder of the VESC bus, compiled from the DBC.

    Attributes
    ----------
    ids : VescFrameIds
        Arbitration ids of every frame and the two controller ids, from the DBC.
    database : cantools.database.can.Database
        The parsed DBC (for logs and tools; not used on the hot path).

    Examples
    --------
    >>> codec = VescCanCodec.load_file()
    >>> frame_id, data = codec.encode(SetDuty(Wheel.RIGHT, 0.5))
    >>> hex(frame_id), data.hex(), codec.is_extended(frame_id)
    ('0x1', '0000c350', True)
    >>> codec.decode(*codec.encode(VescStatus(Wheel.LEFT, 1234, 2.5, -0.1)))
    VescStatus(wheel=<Wheel.LEFT: 'left'>, erpm=1234, current_a=2.5, duty=-0.1)
    """

    __slots__ = ("ids", "database", "_layouts", "_encode_layout", "_decoders", "_extended")

    def __init__(self, database: Database) -> None:
        """Compile ``database`` (a cantools CAN database holding the VESC bus frames).

        Raises
        ------
        DbcLayoutError
            If a frame or signal is missing or extra, a layout cannot be expressed with
            ``struct``, a VESC frame's id is not ``command << 8 | controller id`` with its
            wheel's controller id, or Sync is not a standard-id frame.
        """
        self.database = database
        messages = {message.name: message for message in database.messages}
        if set(messages) != set(_BINDINGS):
            raise DbcLayoutError(f"DBC frames {sorted(messages)} differ from the typed "
                                 f"messages' {sorted(_BINDINGS)}")
        layouts = {name: compile_message(messages[name], order, crc_required=False, extended_allowed=True)
                   for name, (order, _, _) in _BINDINGS.items()}
        controller: dict[Wheel, int] = {}
        for name, (_, command, wheel) in _BINDINGS.items():
            layout = layouts[name]
            if command is None or wheel is None:
                if layout.is_extended:
                    raise DbcLayoutError(f"DBC message {name}: the rig's Sync must have an 11-bit id")
                continue
            if not layout.is_extended or layout.frame_id >> 8 != command:
                raise DbcLayoutError(f"DBC message {name} (0x{layout.frame_id:X}): a VESC frame needs the 29-bit "
                                     f"id (command id {int(command)} << 8) | controller id")
            cid = layout.frame_id & 0xFF
            if controller.setdefault(wheel, cid) != cid:
                raise DbcLayoutError(f"DBC message {name}: controller id {cid} differs from the {wheel.value} "
                                     f"wheel's other frames' ({controller[wheel]})")
        if controller[Wheel.RIGHT] == controller[Wheel.LEFT]:
            raise DbcLayoutError("DBC: both wheels' VESCs have the same controller id")
        self._layouts = layouts
        self.ids = VescFrameIds(
            sync=layouts["Sync"].frame_id,
            controller_id_right=controller[Wheel.RIGHT], controller_id_left=controller[Wheel.LEFT],
            set_duty_right=layouts["VescSetDutyRight"].frame_id, set_duty_left=layouts["VescSetDutyLeft"].frame_id,
            status_right=layouts["VescStatusRight"].frame_id, status_left=layouts["VescStatusLeft"].frame_id,
            status_4_right=layouts["VescStatus4Right"].frame_id, status_4_left=layouts["VescStatus4Left"].frame_id,
            status_5_right=layouts["VescStatus5Right"].frame_id, status_5_left=layouts["VescStatus5Left"].frame_id,
        )
        self._encode_layout: dict[tuple[type, Wheel | None], MessageLayout] = {(Sync, None): layouts["Sync"]}
        typed = {VescCommand.SET_DUTY: SetDuty, VescCommand.STATUS: VescStatus,
                 VescCommand.STATUS_4: VescStatus4, VescCommand.STATUS_5: VescStatus5}
        self._decoders: dict[int, Callable[[Any], VescMessage]] = {layouts["Sync"].frame_id: self._decode_sync}
        for name, (_, command, wheel) in _BINDINGS.items():
            if command is None:
                continue
            kind = typed[command]
            self._encode_layout[(kind, wheel)] = layouts[name]
            self._decoders[layouts[name].frame_id] = _decoder(kind, wheel, layouts[name])
        self._extended = frozenset(layout.frame_id for layout in layouts.values() if layout.is_extended)

    @classmethod
    def load_file(cls, path: str | PathLike[str] | None = None) -> VescCanCodec:
        """Load and compile a DBC file; ``None`` loads the packaged ``vesc.dbc``."""
        if path is None:
            text = importlib.resources.files(__package__).joinpath(DBC_RESOURCE).read_text(encoding="utf-8")
            return cls.load_string(text)
        import cantools.database  # deferred: importing cantools pulls in python-can

        return cls(_can_database(cantools.database.load_file(path, database_format="dbc", strict=True)))

    @classmethod
    def load_string(cls, text: str) -> VescCanCodec:
        """Load and compile DBC text."""
        import cantools.database  # deferred: importing cantools pulls in python-can

        return cls(_can_database(cantools.database.load_string(text, database_format="dbc", strict=True)))

    def is_extended(self, arbitration_id: int) -> bool:
        """Whether the frame with this id is sent with a 29-bit id (every VESC frame; not Sync)."""
        return arbitration_id in self._extended

    # ---------------------------------------------------------------- hot path

    def encode(self, message: VescMessage) -> tuple[int, bytes]:
        """Encode a typed message into ``(arbitration_id, data)``.

        Raises
        ------
        SignalRangeError
            If a value is outside its signal's DBC range (or NaN).
        SignalTypeError
            If a value has the wrong type, or ``message`` is not a typed message of this bus.
        """
        wheel = message[0] if not isinstance(message, Sync) else None
        try:
            layout = self._encode_layout[(type(message), wheel)]  # type: ignore[index]
        except (KeyError, TypeError):
            raise SignalTypeError(f"not a VESC bus message: {message!r}") from None
        values = message[1:] if wheel is not None else message
        return layout.frame_id, layout.pack(*values)

    def decode(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> VescMessage:
        """Decode one frame's data into its typed message.

        Raises
        ------
        UnknownFrameError
            If the DBC defines no frame with ``arbitration_id``.
        FrameLengthError
            If ``len(data)`` differs from the DBC length.
        SignalRangeError
            If a raw value is outside its DBC range.
        """
        try:
            decoder = self._decoders[arbitration_id]
        except KeyError:
            raise UnknownFrameError(arbitration_id) from None
        return decoder(data)

    def _decode_sync(self, data: bytes) -> Sync:
        tick, sim_time_us = self._layouts["Sync"].unpack(data)
        return Sync(tick, sim_time_us)


def _decoder(kind: Any, wheel: Wheel | None, layout: MessageLayout) -> Callable[[Any], VescMessage]:
    unpack = layout.unpack

    def decode(data: Any) -> VescMessage:
        return kind(wheel, *unpack(data))  # type: ignore[no-any-return]

    return decode
