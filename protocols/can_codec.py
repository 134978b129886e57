"""Fast, strict codec for the robot CAN bus, compiled from ``robot.dbc``.

The DBC (``protocols/robot.dbc``) is the single definition of the frames.
:class:`RobotCanCodec` reads it once with cantools and compiles each
message's layout into a :class:`struct.Struct` plus its scale factors and
ranges (see :mod:`protocols.can_layout`), so that the hot path is one
``struct`` call, a few integer operations and a table-driven CRC, and no
byte layout is written out in Python. The typed messages (:class:`Sync`,
:class:`VoltageCommand`, :class:`WheelFeedback`, :class:`DriverStatus`)
only say which signal feeds which field; the DBC says where it sits.

Rules (identical to cantools' ``encode_message(..., strict=True)`` and
``decode_message``, so both give the same bytes and values):

- Quantisation: ``raw = round((value - offset) / scale)``, Python's
  ``round`` (nearest LSB, ties to even) on the IEEE-754 double quotient;
  raw integer signals (scale 1, offset 0) take an ``int`` as it is and
  refuse a float. Decoding gives ``raw * scale + offset``. The same value
  always gives the same bytes.
- Range: a value outside its signal's DBC ``[minimum, maximum]`` (or NaN)
  raises :class:`SignalRangeError` naming the signal, its unit and range.
  Decoding refuses raw values outside the DBC range too (an undefined
  driver state, for instance).
- Integrity: the ``crc`` signal (last byte) is CRC-8/SAE-J1850
  (:func:`crc8_sae_j1850`) over the bytes before it: ``encode`` computes
  it, ``decode`` checks it and the length. Reserved bits are sent as 0 and
  ignored on receipt (the CRC covers them).
- Counters: ``counter`` is a plain field here; the sender draws it from a
  :class:`RollingCounter`, the receiver judges it with a :class:`CounterCheck`.

Exceptions (defined in :mod:`protocols.can_layout`, re-exported here)::

    CanCodecError(ValueError)
    +-- DbcLayoutError       the DBC cannot be compiled, or does not match the typed messages
    +-- UnknownFrameError    decode of an arbitration id the DBC does not define
    +-- FrameLengthError     data length differs from the DBC message length
    +-- FrameCrcError        CRC byte does not match the bytes before it
    +-- SignalRangeError     physical value outside its signal's DBC range
    +-- SignalTypeError      value of the wrong type (also a TypeError)

This module imports no I/O; cantools (which pulls in python-can) is
imported only when a DBC is loaded.
"""

from __future__ import annotations

import enum
import importlib.resources
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

from protocols.can_layout import (
    CanCodecError,
    DbcLayoutError,
    FrameCrcError,
    FrameLengthError,
    MessageLayout,
    SignalRangeError,
    SignalTypeError,
    UnknownFrameError,
    compile_message,
    crc8_sae_j1850,
)

if TYPE_CHECKING:
    from os import PathLike

    from cantools.database.can import Database, Message

__all__ = [
    "CanCodecError",
    "CanMessage",
    "CounterCheck",
    "DbcLayoutError",
    "DriverFault",
    "DriverState",
    "DriverStatus",
    "FrameCrcError",
    "FrameIds",
    "FrameLengthError",
    "RobotCanCodec",
    "RollingCounter",
    "SignalRangeError",
    "SignalTypeError",
    "Sync",
    "UnknownFrameError",
    "VoltageCommand",
    "Wheel",
    "WheelFeedback",
    "crc8_sae_j1850",
    "delta_int32",
    "wrap_int32",
    "wrap_uint32",
]

DBC_RESOURCE = "robot.dbc"
"""Name of the packaged DBC inside the ``protocols`` package."""

# --------------------------------------------------------------------------
# Rolling counters and wrapping integers


class RollingCounter:
    """Sender side of a rolling 8-bit frame counter: 0, 1, ..., 255, 0, ...

    >>> counter = RollingCounter(start=254)
    >>> [counter.next() for _ in range(3)]
    [254, 255, 0]
    """

    __slots__ = ("_value",)

    def __init__(self, start: int = 0) -> None:
        if not 0 <= start <= 255:
            raise ValueError(f"rolling counter start must be in [0, 255], got {start!r}")
        self._value = start

    def next(self) -> int:
        """Return the counter for the next frame and advance (255 wraps to 0)."""
        value = self._value
        self._value = (value + 1) & 0xFF
        return value


class CounterCheck:
    """Receiver side of a rolling 8-bit frame counter.

    :meth:`check` accepts a frame when its counter is the successor (mod 256)
    of the last one seen; the first frame after construction or
    :meth:`reset` is always accepted. A repeated counter is refused and
    counted in :attr:`repeated`. Any other counter is refused, the frames
    it skipped (``(counter - last - 1) mod 256``) are added to :attr:`lost`,
    and it becomes the new reference, so the next in-sequence frame is
    accepted again.

    >>> check = CounterCheck()
    >>> [check.check(c) for c in (255, 0, 0, 3, 4)]
    [True, True, False, False, True]
    >>> check.repeated, check.lost
    (1, 2)
    """

    __slots__ = ("_last", "accepted", "lost", "repeated")

    def __init__(self) -> None:
        self._last: int | None = None
        self.accepted = 0
        """Frames accepted."""
        self.lost = 0
        """Frames presumed lost, summed over every gap."""
        self.repeated = 0
        """Frames refused because they repeated the last counter."""

    @property
    def last(self) -> int | None:
        """Counter of the last frame seen (accepted or not), None before the first."""
        return self._last

    def reset(self) -> None:
        """Forget the sequence (not the statistics): the next frame is accepted."""
        self._last = None

    def check(self, counter: int) -> bool:
        """Judge one received counter; True if it is the expected successor.

        Raises
        ------
        ValueError
            If ``counter`` is not in [0, 255].
        """
        if not 0 <= counter <= 255:
            raise ValueError(f"rolling counter must be in [0, 255], got {counter!r}")
        last = self._last
        if last is None or counter == (last + 1) & 0xFF:
            self._last = counter
            self.accepted += 1
            return True
        if counter == last:
            self.repeated += 1
            return False
        self.lost += (counter - last - 1) & 0xFF
        self._last = counter
        return False


def wrap_int32(value: int) -> int:
    """Wrap an unbounded integer count into int32, as ``encoder_counts`` does.

    >>> wrap_int32(2**31)
    -2147483648
    """
    return ((value + 0x8000_0000) & 0xFFFF_FFFF) - 0x8000_0000


def wrap_uint32(value: int) -> int:
    """Wrap an unbounded integer into uint32, as ``tick`` and ``sim_time_us`` do."""
    return value & 0xFFFF_FFFF


def delta_int32(new: int, old: int) -> int:
    """Signed difference ``new - old`` of two wrapping 32-bit counts, in [-2**31, 2**31).

    >>> delta_int32(-2147483648, 2147483647)
    1
    """
    return wrap_int32(new - old)


# --------------------------------------------------------------------------
# Typed messages


class Wheel(enum.Enum):
    """Which wheel (and so which driver and which frame) a message belongs to."""

    RIGHT = "right"
    LEFT = "left"


class DriverState(enum.IntEnum):
    """Driver state machine; values and names match the DBC's ``state`` VAL_ table."""

    IDLE = 0
    RUNNING = 1
    FAULT = 2


class DriverFault(enum.IntFlag):
    """Driver fault bits, one DBC signal each (``DriverStatus*`` byte 1)."""

    WATCHDOG_TIMEOUT = 1
    OVER_CURRENT = 2
    UNDER_VOLTAGE = 4
    BAD_COMMAND = 8


class Sync(NamedTuple):
    """Lockstep SYNC (plant to all) closing the feedback of tick ``tick``.

    Attributes
    ----------
    tick : int
        Plant tick number, uint32 (wraps).
    sim_time_us : int
        Simulated time of the tick [us], uint32 (wraps after about 71.6 min).
    """

    tick: int
    sim_time_us: int


class VoltageCommand(NamedTuple):
    """Voltage command to both wheel drivers (firmware to drivers).

    Attributes
    ----------
    right_v, left_v : float
        Requested motor voltages [V], LSB 1 mV, range [-32.768, 32.767].
    counter : int
        Rolling counter, 0..255.
    enable : bool
        False: drivers output zero volts whatever the voltages say.
    """

    right_v: float
    left_v: float
    counter: int
    enable: bool


class WheelFeedback(NamedTuple):
    """Encoder and current feedback of one wheel (driver to firmware).

    Attributes
    ----------
    wheel : Wheel
        Which driver sent it (selects the frame).
    encoder_counts : int
        Cumulative encoder count, int32, wraps (see :func:`delta_int32`).
    current_a : float
        Motor current [A], LSB 1 mA, range [-32.768, 32.767].
    counter : int
        Rolling counter, 0..255.
    """

    wheel: Wheel
    encoder_counts: int
    current_a: float
    counter: int


class DriverStatus(NamedTuple):
    """Driver heartbeat and status of one wheel (driver to firmware).

    Attributes
    ----------
    wheel : Wheel
        Which driver sent it (selects the frame).
    state : DriverState
        Driver state machine.
    faults : DriverFault
        Active fault bits (empty flag when healthy).
    bus_voltage_v : float
        Measured DC bus voltage [V], LSB 10 mV, range [0, 655.35].
    rejected_commands : int
        Commands refused for CRC, counter or length, saturating uint16.
    counter : int
        Rolling counter, 0..255.
    """

    wheel: Wheel
    state: DriverState
    faults: DriverFault
    bus_voltage_v: float
    rejected_commands: int
    counter: int


CanMessage = Sync | VoltageCommand | WheelFeedback | DriverStatus
"""Any typed message of the robot bus."""


@dataclass(frozen=True, slots=True)
class FrameIds:
    """11-bit arbitration ids of the robot bus frames, read from the DBC."""

    sync: int
    motor_voltage_cmd: int
    wheel_feedback_right: int
    wheel_feedback_left: int
    driver_status_right: int
    driver_status_left: int

    def wheel_feedback(self, wheel: Wheel) -> int:
        """Id of the feedback frame of ``wheel``."""
        return self.wheel_feedback_right if wheel is Wheel.RIGHT else self.wheel_feedback_left

    def driver_status(self, wheel: Wheel) -> int:
        """Id of the status frame of ``wheel``."""
        return self.driver_status_right if wheel is Wheel.RIGHT else self.driver_status_left


# --------------------------------------------------------------------------
# Binding of typed messages to DBC signals (names only; layouts come from the DBC)


_FAULT_SIGNALS = ("fault_watchdog_timeout", "fault_over_current", "fault_under_voltage",
                  "fault_bad_command")  # DriverFault bit 0, 1, 2, 3
_FAULT_MASK = 0b1111
_FEEDBACK_SIGNALS = ("encoder_counts", "current", "counter")
_STATUS_SIGNALS = ("state", *_FAULT_SIGNALS, "bus_voltage", "rejected_commands", "counter")

# DBC frame name -> (its data signals in the order the typed message passes them, has CRC)
_BINDINGS: dict[str, tuple[tuple[str, ...], bool]] = {
    "Sync": (("tick", "sim_time_us"), False),
    "MotorVoltageCmd": (("voltage_right", "voltage_left", "counter", "enable"), True),
    "WheelFeedbackRight": (_FEEDBACK_SIGNALS, True),
    "WheelFeedbackLeft": (_FEEDBACK_SIGNALS, True),
    "DriverStatusRight": (_STATUS_SIGNALS, True),
    "DriverStatusLeft": (_STATUS_SIGNALS, True),
}


def _can_database(database: object) -> Database:
    """cantools loads several database kinds; the robot bus needs a CAN one."""
    from cantools.database.can import Database as CanDatabase

    if not isinstance(database, CanDatabase):
        raise DbcLayoutError(f"expected a CAN database, got {type(database).__name__}")
    return database


def _check_choices(message: Message, signal_name: str, enum_type: type[enum.IntEnum]) -> None:
    """The DBC VAL_ table must name exactly the typed enum's members."""
    choices: dict[Any, Any] = dict(message.get_signal_by_name(signal_name).choices or {})
    dbc = {int(value): str(name).lower() for value, name in choices.items()}
    typed = {member.value: member.name.lower() for member in enum_type}
    if dbc != typed:
        raise DbcLayoutError(f"DBC message {message.name}, signal {signal_name}: VAL_ table "
                             f"{dbc} differs from {enum_type.__name__} {typed}")


# --------------------------------------------------------------------------
# The codec


_STATE_BY_VALUE = {int(member): member for member in DriverState}
_FAULTS_BY_VALUE = tuple(DriverFault(value) for value in range(_FAULT_MASK + 1))


class RobotCanCodec:
    """Typed, strict encoder and decoder of the robot bus, compiled from the DBC.

    Build it with :meth:`load_file` (the packaged ``robot.dbc`` by default)
    or :meth:`load_string`; the DBC is read and compiled once. ``encode`` and
    ``decode`` then take a few microseconds each.

    Attributes
    ----------
    ids : FrameIds
        Arbitration ids of every frame, from the DBC.
    database : cantools.database.can.Database
        The parsed DBC (for logs and tools; not used on the hot path).

    Examples
    --------
    >>> codec = RobotCanCodec.load_file()
    >>> command = VoltageCommand(right_v=1.5, left_v=-0.25, counter=7, enable=True)
    >>> frame_id, data = codec.encode(command)
    >>> hex(frame_id), data.hex()
    ('0x100', 'dc0506ff07010035')
    >>> codec.decode(frame_id, data) == command
    True
    >>> try:
    ...     codec.encode(VoltageCommand(right_v=40.0, left_v=0.0, counter=8, enable=True))
    ... except SignalRangeError as error:
    ...     print(error)
    MotorVoltageCmd.voltage_right = 40.0 V is outside its DBC range [-32.768, 32.767] V
    """

    __slots__ = ("ids", "database", "_sync", "_voltage", "_feedback_right", "_feedback_left",
                 "_status_right", "_status_left", "_encoders", "_decoders")

    def __init__(self, database: Database) -> None:
        """Compile ``database`` (a cantools CAN database holding the robot bus frames).

        Raises
        ------
        DbcLayoutError
            If a frame or signal the typed messages need is missing or extra,
            or a layout cannot be expressed with ``struct``.
        """
        self.database = database
        messages = {message.name: message for message in database.messages}
        if set(messages) != set(_BINDINGS):
            raise DbcLayoutError(f"DBC frames {sorted(messages)} differ from the typed "
                                 f"messages' {sorted(_BINDINGS)}")
        for name in ("DriverStatusRight", "DriverStatusLeft"):
            _check_choices(messages[name], "state", DriverState)
        layouts = {name: compile_message(messages[name], order, crc_required=crc)
                   for name, (order, crc) in _BINDINGS.items()}
        if len({layout.frame_id for layout in layouts.values()}) != len(layouts):
            raise DbcLayoutError("DBC frames share an arbitration id")
        self._sync = layouts["Sync"]
        self._voltage = layouts["MotorVoltageCmd"]
        self._feedback_right = layouts["WheelFeedbackRight"]
        self._feedback_left = layouts["WheelFeedbackLeft"]
        self._status_right = layouts["DriverStatusRight"]
        self._status_left = layouts["DriverStatusLeft"]
        self.ids = FrameIds(
            sync=self._sync.frame_id,
            motor_voltage_cmd=self._voltage.frame_id,
            wheel_feedback_right=self._feedback_right.frame_id,
            wheel_feedback_left=self._feedback_left.frame_id,
            driver_status_right=self._status_right.frame_id,
            driver_status_left=self._status_left.frame_id,
        )
        self._encoders: dict[type, Callable[[Any], tuple[int, bytes]]] = {
            Sync: self._encode_sync,
            VoltageCommand: self._encode_voltage,
            WheelFeedback: self._encode_feedback,
            DriverStatus: self._encode_status,
        }
        self._decoders: dict[int, Callable[[Any], CanMessage]] = {
            self._sync.frame_id: self._decode_sync,
            self._voltage.frame_id: self._decode_voltage,
            self._feedback_right.frame_id: self._decode_feedback_right,
            self._feedback_left.frame_id: self._decode_feedback_left,
            self._status_right.frame_id: self._decode_status_right,
            self._status_left.frame_id: self._decode_status_left,
        }

    @classmethod
    def load_file(cls, path: str | PathLike[str] | None = None) -> RobotCanCodec:
        """Load and compile a DBC file; ``None`` loads the packaged ``robot.dbc``.

        Raises
        ------
        DbcLayoutError
            See :class:`RobotCanCodec`. Parse errors come from cantools.
        """
        if path is None:
            text = importlib.resources.files(__package__).joinpath(DBC_RESOURCE).read_text(
                encoding="utf-8")
            return cls.load_string(text)
        import cantools.database  # deferred: importing cantools pulls in python-can

        return cls(_can_database(cantools.database.load_file(path, database_format="dbc", strict=True)))

    @classmethod
    def load_string(cls, text: str) -> RobotCanCodec:
        """Load and compile DBC text.

        Raises
        ------
        DbcLayoutError
            See :class:`RobotCanCodec`. Parse errors come from cantools.
        """
        import cantools.database  # deferred: importing cantools pulls in python-can

        return cls(_can_database(cantools.database.load_string(text, database_format="dbc", strict=True)))

    # ---------------------------------------------------------------- hot path

    def encode(self, message: CanMessage) -> tuple[int, bytes]:
        """Encode a typed message into ``(arbitration_id, data)``, CRC included.

        Values are quantised to the nearest LSB (see the module docstring).

        Raises
        ------
        SignalRangeError
            If a value is outside its signal's DBC range (or NaN).
        SignalTypeError
            If a value has the wrong type, or ``message`` is not a typed message.
        """
        try:
            encoder = self._encoders[type(message)]
        except KeyError:
            raise SignalTypeError(f"not a robot bus message: {message!r}") from None
        return encoder(message)

    def decode(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> CanMessage:
        """Decode one frame's data into its typed message.

        Raises
        ------
        UnknownFrameError
            If the DBC defines no frame with ``arbitration_id``.
        FrameLengthError
            If ``len(data)`` differs from the DBC length (8).
        FrameCrcError
            If the CRC byte does not match.
        SignalRangeError
            If a raw value is outside its DBC range (for example an undefined state).
        """
        try:
            decoder = self._decoders[arbitration_id]
        except KeyError:
            raise UnknownFrameError(arbitration_id) from None
        return decoder(data)

    def is_extended(self, arbitration_id: int) -> bool:
        """Whether the frame with this id is sent with a 29-bit id: never on this bus."""
        return False

    @property
    def current_sense_limit_a(self) -> float:
        """The largest current magnitude [A] a feedback frame carries (its DBC range): what a
        driver's current sensing saturates at."""
        spec = next(s for s in self._feedback_right.signals if s.name == "current")
        return min(-spec.minimum, spec.maximum)

    def _encode_sync(self, message: Sync) -> tuple[int, bytes]:
        layout = self._sync
        return layout.frame_id, layout.pack(message.tick, message.sim_time_us)

    def _encode_voltage(self, message: VoltageCommand) -> tuple[int, bytes]:
        layout = self._voltage
        return layout.frame_id, layout.pack(
            message.right_v, message.left_v, message.counter, message.enable)

    def _encode_feedback(self, message: WheelFeedback) -> tuple[int, bytes]:
        layout = self._wheel_layout(message.wheel, self._feedback_right, self._feedback_left)
        return layout.frame_id, layout.pack(
            message.encoder_counts, message.current_a, message.counter)

    def _encode_status(self, message: DriverStatus) -> tuple[int, bytes]:
        layout = self._wheel_layout(message.wheel, self._status_right, self._status_left)
        faults = message.faults
        if not isinstance(faults, int):
            raise SignalTypeError(f"{layout.name}: faults must be DriverFault, got {faults!r}")
        bits = int(faults)
        if not 0 <= bits <= _FAULT_MASK:
            raise SignalRangeError(layout.name, "faults", faults, 0, _FAULT_MASK, "")
        return layout.frame_id, layout.pack(
            message.state, bits & 1, (bits >> 1) & 1, (bits >> 2) & 1, bits >> 3,
            message.bus_voltage_v, message.rejected_commands, message.counter)

    @staticmethod
    def _wheel_layout(wheel: Wheel, right: MessageLayout, left: MessageLayout) -> MessageLayout:
        if wheel is Wheel.RIGHT:
            return right
        if wheel is Wheel.LEFT:
            return left
        raise SignalTypeError(f"wheel must be a Wheel, got {wheel!r}")

    def _decode_sync(self, data: bytes) -> Sync:
        tick, sim_time_us = self._sync.unpack(data)
        return Sync(tick, sim_time_us)

    def _decode_voltage(self, data: bytes) -> VoltageCommand:
        right_v, left_v, counter, enable = self._voltage.unpack(data)
        return VoltageCommand(right_v, left_v, counter, enable == 1)

    def _decode_feedback_right(self, data: bytes) -> WheelFeedback:
        return WheelFeedback(Wheel.RIGHT, *self._feedback_right.unpack(data))

    def _decode_feedback_left(self, data: bytes) -> WheelFeedback:
        return WheelFeedback(Wheel.LEFT, *self._feedback_left.unpack(data))

    def _decode_status_right(self, data: bytes) -> DriverStatus:
        return _status(Wheel.RIGHT, self._status_right.unpack(data))

    def _decode_status_left(self, data: bytes) -> DriverStatus:
        return _status(Wheel.LEFT, self._status_left.unpack(data))


def _status(wheel: Wheel, values: tuple[Any, ...]) -> DriverStatus:
    state, watchdog, over_current, under_voltage, bad_command, bus_v, rejected, counter = values
    faults = watchdog | over_current << 1 | under_voltage << 2 | bad_command << 3
    return DriverStatus(wheel, _STATE_BY_VALUE[state], _FAULTS_BY_VALUE[faults], bus_v,
                        rejected, counter)
