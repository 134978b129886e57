"""Compile DBC message layouts into ``struct`` formats and straight-line code.

This is the engine under :class:`protocols.can_codec.RobotCanCodec`; use
that class, not this module, in firmware and plant code.

:func:`compile_message` takes one cantools message, checks that its layout
is one ``struct`` can express, and returns a :class:`MessageLayout` whose
``pack`` and ``unpack`` are plain functions generated for that message (the
way :mod:`dataclasses` generates ``__init__``): one ``struct`` call, the
range checks and the scale factors written out as literals, and the CRC.
The generated source is kept in :attr:`MessageLayout.source`. Only numbers
computed here enter that source, never a name read from the DBC.

Layout rules: every signal of a message in one byte order, integer-valued
(no DBC float signals), positive scale, no multiplexing, classic frame
(11-bit id, or 29-bit where the caller allows it) of at most 8 bytes. A
little-endian (Intel) signal is either a byte-aligned 8/16/32/64-bit field
(one ``struct`` field) or an unsigned field inside one byte (bits of a
shared ``B`` field); a big-endian (Motorola) signal is a byte-aligned
8/16/32/64-bit field (DBC start bit 7 of its first byte), as the VESC
protocol's are. Unused bytes are ``struct`` padding: sent as 0, ignored on
receipt. A signal named ``crc`` must be an unsigned raw byte filling the
last byte; it carries :func:`crc8_sae_j1850` of every byte before it.

Value rules, identical to cantools' ``encode_message(..., strict=True)`` and
``decode_message``, so that both give the same bytes and values:

- encode: ``raw = round((value - offset) / scale)`` (Python's ``round``:
  nearest LSB, ties to even, on the IEEE-754 double quotient); a signal of
  scale 1 and offset 0 takes the integer as it is (a float is refused);
- decode: ``value = raw * scale + offset``;
- range: a value outside the DBC ``[minimum, maximum]``, widened by 1e-6
  LSB as cantools does (so every decoded value re-encodes), is refused;
  NaN is always out of range. Decode refuses raw values outside the DBC
  range too, where the range is narrower than the bits.

Exceptions (defined here, re-exported by :mod:`protocols.can_codec`)::

    CanCodecError(ValueError)
    +-- DbcLayoutError       the DBC cannot be compiled, or does not match the typed messages
    +-- UnknownFrameError    decode of an arbitration id the DBC does not define
    +-- FrameLengthError     data length differs from the DBC message length
    +-- FrameCrcError        CRC byte does not match the bytes before it
    +-- SignalRangeError     physical value outside its signal's DBC range
    +-- SignalTypeError      value of the wrong type (also a TypeError)
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cantools.database.can import Message, Signal

__all__ = [
    "CRC_SIGNAL",
    "CanCodecError",
    "DbcLayoutError",
    "FrameCrcError",
    "FrameLengthError",
    "MessageLayout",
    "SignalRangeError",
    "SignalSpec",
    "SignalTypeError",
    "UnknownFrameError",
    "compile_message",
    "crc8_sae_j1850",
]

CRC_SIGNAL = "crc"
"""Name of the signal that carries the frame CRC."""

RANGE_TOLERANCE_LSB = 1e-6
"""Slack beyond the DBC range, in LSB (cantools' strict check uses the same)."""


# --------------------------------------------------------------------------
# Exceptions


class CanCodecError(ValueError):
    """Base class of every error raised by the CAN codec."""


class DbcLayoutError(CanCodecError):
    """The DBC cannot be compiled into ``struct`` layouts, or it does not
    define exactly the frames and signals the typed messages need."""


class UnknownFrameError(CanCodecError):
    """Decode of an arbitration id the DBC does not define."""

    def __init__(self, arbitration_id: int) -> None:
        super().__init__(f"unknown arbitration id 0x{arbitration_id:03X}")
        self.arbitration_id = arbitration_id


class FrameLengthError(CanCodecError):
    """The data length differs from the DBC message length."""

    def __init__(self, frame: str, expected: int, actual: int) -> None:
        super().__init__(f"{frame}: expected {expected} data bytes, got {actual}")
        self.frame = frame
        self.expected = expected
        self.actual = actual


class FrameCrcError(CanCodecError):
    """The CRC byte does not match the CRC of the bytes before it."""

    def __init__(self, frame: str, computed: int, received: int) -> None:
        super().__init__(f"{frame}: CRC-8/SAE-J1850 mismatch, computed 0x{computed:02X}, "
                         f"frame carries 0x{received:02X}")
        self.frame = frame
        self.computed = computed
        self.received = received


class SignalRangeError(CanCodecError):
    """A physical value lies outside its signal's DBC range ``[minimum, maximum]``."""

    def __init__(self, frame: str, signal: str, value: object, minimum: float,
                 maximum: float, unit: str) -> None:
        shown = f" {unit}" if unit else ""
        super().__init__(f"{frame}.{signal} = {value!r}{shown} is outside its DBC range "
                         f"[{minimum}, {maximum}]{shown if unit else ' (no unit)'}")
        self.frame = frame
        self.signal = signal
        self.value = value
        self.minimum = minimum
        self.maximum = maximum
        self.unit = unit


class SignalTypeError(CanCodecError, TypeError):
    """A value has the wrong type for its signal (for example a float counter)."""


# --------------------------------------------------------------------------
# CRC


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_SAE_J1850_TABLE = _crc8_table(0x1D)
_ONE_BYTE = tuple(bytes((value,)) for value in range(256))


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of ``data``: poly 0x1D, init 0xFF, xorout 0xFF, not reflected.

    >>> hex(crc8_sae_j1850(b"123456789"))
    '0x4b'
    """
    table = _CRC8_SAE_J1850_TABLE
    crc = 0xFF
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


# --------------------------------------------------------------------------
# Compiled layout


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One data signal as compiled (CRC excluded).

    ``minimum``/``maximum`` are the DBC range in ``unit``; ``low``/``high``
    the bounds actually enforced (widened by :data:`RANGE_TOLERANCE_LSB`).
    """

    name: str
    unit: str
    start: int
    length: int
    is_signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    low: float
    high: float

    @property
    def is_raw(self) -> bool:
        """True if the physical value is the raw integer (scale 1, offset 0)."""
        return self.scale == 1 and self.offset == 0


@dataclass(frozen=True, slots=True)
class MessageLayout:
    """One DBC message compiled to a ``struct.Struct`` and generated functions.

    Attributes
    ----------
    name, frame_id, length : str, int, int
        DBC message name, arbitration id, data length in bytes.
    signals : tuple of SignalSpec
        Data signals in the order ``pack`` takes and ``unpack`` returns them.
    has_crc : bool
        Whether the last byte is the CRC.
    body : struct.Struct
        Layout of the bytes before the CRC (all bytes if there is none).
    pack : callable
        ``pack(*values) -> bytes``: physical values to frame data, CRC
        included. Raises SignalRangeError or SignalTypeError.
    unpack : callable
        ``unpack(data) -> tuple``: frame data to physical values. Raises
        FrameLengthError, FrameCrcError or SignalRangeError.
    source : str
        The generated Python source of ``pack`` and ``unpack``.
    is_extended : bool
        Whether the id is a 29-bit (extended) one.
    """

    name: str
    frame_id: int
    length: int
    signals: tuple[SignalSpec, ...]
    has_crc: bool
    body: struct.Struct
    pack: Callable[..., bytes]
    unpack: Callable[[bytes | bytearray | memoryview], tuple[Any, ...]]
    source: str
    is_extended: bool = False


_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


def compile_message(message: Message, order: Sequence[str], *,
                    crc_required: bool, extended_allowed: bool = False) -> MessageLayout:
    """Compile one cantools message into a :class:`MessageLayout`.

    Parameters
    ----------
    message : cantools.database.can.Message
        The DBC message.
    order : sequence of str
        Its data signals (every signal but ``crc``), in the order ``pack``
        takes them; must name exactly the message's data signals.
    crc_required : bool
        Whether the message must (True) or must not (False) carry ``crc``.
    extended_allowed : bool
        Whether a 29-bit (extended) id is allowed (the VESC bus); else 11-bit only.

    Raises
    ------
    DbcLayoutError
        If the signals differ from ``order``, the CRC is missing, extra or
        misplaced, or the layout breaks a rule of the module docstring.
    """
    where = f"DBC message {message.name} (0x{message.frame_id:03X})"
    if (message.is_extended_frame and not extended_allowed) or message.is_fd or message.is_container:
        ids = "11-bit or 29-bit" if extended_allowed else "11-bit"
        raise DbcLayoutError(f"{where}: only classic frames with {ids} ids are supported")
    if len({signal.byte_order for signal in message.signals}) > 1:
        raise DbcLayoutError(f"{where}: signals of one message must share one byte order "
                             "(all little-endian or all big-endian)")
    if not 1 <= message.length <= 8:
        raise DbcLayoutError(f"{where}: length {message.length} is not a classic CAN length")
    by_name = {signal.name: signal for signal in message.signals}
    crc = by_name.pop(CRC_SIGNAL, None)
    if (crc is not None) != crc_required:
        state = "lacks" if crc_required else "must not have"
        raise DbcLayoutError(f"{where}: {state} a '{CRC_SIGNAL}' signal")
    if sorted(by_name) != sorted(order):
        raise DbcLayoutError(f"{where}: signals {sorted(by_name)} differ from the typed "
                             f"message's {sorted(order)}")
    body_length = message.length
    if crc is not None:
        _check_supported(where, crc)
        if (crc.start, crc.length, crc.is_signed, crc.scale, crc.offset) != (
                8 * (message.length - 1), 8, False, 1, 0):
            raise DbcLayoutError(f"{where}: '{CRC_SIGNAL}' must be an unsigned raw 8-bit "
                                 "signal filling the last byte")
        body_length -= 1
    signals = [by_name[name] for name in order]
    body, slots = _compile_struct(where, signals, body_length)
    specs = tuple(_spec(where, signal) for signal in signals)
    source = _generate(message.length, crc is not None, specs, slots)
    namespace: dict[str, Any] = {
        "StructError": struct.error,
        "struct_pack": body.pack,
        "struct_unpack_from": body.unpack_from,
        "crc8": crc8_sae_j1850,
        "one_byte": _ONE_BYTE,
        "length_error": lambda actual: FrameLengthError(message.name, message.length, actual),
        "crc_error": lambda computed, received: FrameCrcError(message.name, computed, received),
        "range_error": lambda values: _range_error(message.name, specs, values),
        "type_error": lambda values: _type_error(message.name, specs, values),
    }
    exec(compile(source, f"<compiled DBC message {message.name}>", "exec"), namespace)
    return MessageLayout(message.name, message.frame_id, message.length, specs,
                         crc is not None, body, namespace["pack"], namespace["unpack"], source,
                         bool(message.is_extended_frame))


def _check_supported(where: str, signal: Signal) -> None:
    name = f"{where}, signal {signal.name}"
    if signal.byte_order not in ("little_endian", "big_endian"):
        raise DbcLayoutError(f"{name}: byte order {signal.byte_order!r} is not supported")
    if signal.is_float:
        raise DbcLayoutError(f"{name}: DBC float signals are not supported")
    if signal.is_multiplexer or signal.multiplexer_ids:
        raise DbcLayoutError(f"{name}: multiplexed signals are not supported")
    if not signal.scale > 0:
        raise DbcLayoutError(f"{name}: scale must be positive, got {signal.scale}")


def _spec(where: str, signal: Signal) -> SignalSpec:
    """Work out the enforced range of one (already layout-checked) data signal."""
    name = f"{where}, signal {signal.name}"
    bits = signal.length
    raw_min, raw_max = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signal.is_signed \
        else (0, (1 << bits) - 1)
    scale, offset = signal.scale, signal.offset
    minimum = raw_min * scale + offset if signal.minimum is None else signal.minimum
    maximum = raw_max * scale + offset if signal.maximum is None else signal.maximum
    if not minimum <= maximum:
        raise DbcLayoutError(f"{name}: minimum {minimum} exceeds maximum {maximum}")
    if round((minimum - offset) / scale) < raw_min or round((maximum - offset) / scale) > raw_max:
        kind = "signed" if signal.is_signed else "unsigned"
        raise DbcLayoutError(f"{name}: DBC range [{minimum}, {maximum}] does not fit in "
                             f"{bits} {kind} bits")
    tolerance = scale * RANGE_TOLERANCE_LSB
    return SignalSpec(signal.name, signal.unit or "", signal.start, bits, signal.is_signed,
                      scale, offset, minimum, maximum, minimum - tolerance, maximum + tolerance)


def _compile_struct(where: str, signals: Sequence[Signal],
                    body_length: int) -> tuple[struct.Struct, list[tuple[int, int]]]:
    """``struct`` of the bytes before the CRC, in the signals' byte order.

    Returns the struct and, per signal, ``(slot, shift)``: the index of its
    struct field and, for a field inside a shared byte, its bit shift (-1
    for a whole field).
    """
    fields: dict[int, str] = {}  # first byte -> struct code
    occupied: set[int] = set()
    shared: dict[int, int] = {}  # byte holding sub-byte fields -> mask of bits taken
    big_endian = any(signal.byte_order == "big_endian" for signal in signals)
    for signal in signals:
        _check_supported(where, signal)
        name = f"{where}, signal {signal.name}"
        code = _STRUCT_CODES.get((signal.length, signal.is_signed))
        if big_endian:
            # Motorola: the DBC start bit is the MSB's, bit 7 of the first byte for an aligned field.
            if signal.start % 8 != 7 or code is None:
                raise DbcLayoutError(f"{name}: a big-endian signal must be a byte-aligned 8/16/32/64-bit "
                                     f"field (start bit 7 of its first byte); got start {signal.start}, "
                                     f"length {signal.length}")
            first = signal.start // 8
            last = first + signal.length // 8 - 1
        else:
            first, last = signal.start // 8, (signal.start + signal.length - 1) // 8
        if last >= body_length:
            raise DbcLayoutError(f"{name}: reaches byte {last}, beyond the data bytes "
                                 f"0..{body_length - 1}")
        if (big_endian or signal.start % 8 == 0) and code is not None:
            span = set(range(first, last + 1))
            if span & occupied:
                raise DbcLayoutError(f"{name}: overlaps another signal")
            occupied |= span
            fields[first] = code
        elif first == last and not signal.is_signed:
            mask = ((1 << signal.length) - 1) << (signal.start % 8)
            if (first in occupied and first not in shared) or shared.get(first, 0) & mask:
                raise DbcLayoutError(f"{name}: overlaps another signal")
            occupied.add(first)
            shared[first] = shared.get(first, 0) | mask
            fields[first] = "B"
        else:
            kind = "signed" if signal.is_signed else "unsigned"
            raise DbcLayoutError(
                f"{name}: bits {signal.start}..{signal.start + signal.length - 1} ({kind}) are "
                "neither a byte-aligned 8/16/32/64-bit field nor an unsigned field inside one "
                "byte, so struct cannot express them")
    fmt, padding = [">" if big_endian else "<"], 0
    slot_of_byte: dict[int, int] = {}
    for byte in range(body_length):
        if byte in fields:
            fmt.append(f"{padding}x{fields[byte]}" if padding else fields[byte])
            padding = 0
            slot_of_byte[byte] = len(slot_of_byte)
        elif byte not in occupied:
            padding += 1
    if padding:
        fmt.append(f"{padding}x")
    body = struct.Struct("".join(fmt))
    slots = [(slot_of_byte[signal.start // 8],
              signal.start % 8 if signal.start // 8 in shared else -1) for signal in signals]  # BE: never shared
    return body, slots


def _generate(length: int, has_crc: bool, specs: Sequence[SignalSpec],
              slots: Sequence[tuple[int, int]]) -> str:
    """Source of ``pack(v0, v1, ...)`` and ``unpack(data)`` for one message."""
    names = [f"v{index}" for index in range(len(specs))]
    values = f"({', '.join(names)},)"
    n_slots = 1 + max((slot for slot, _ in slots), default=-1)
    raw_parts: list[list[str]] = [[] for _ in range(n_slots)]
    decode_lines, checks = [], []
    for index, (spec, (slot, shift)) in enumerate(zip(specs, slots, strict=True)):
        value = names[index]
        if spec.is_raw:
            raw = value
        elif spec.offset == 0:  # v - 0 == v exactly, so this matches cantools bit for bit
            raw = f"round({value} / {spec.scale!r})"
        else:
            raw = f"round(({value} - {spec.offset!r}) / {spec.scale!r})"
        raw_parts[slot].append(raw if shift <= 0 else f"{raw} << {shift}")
        mask = (1 << spec.length) - 1
        field = (f"s{slot}" if shift < 0 else f"s{slot} & {mask}" if shift == 0
                 else f"(s{slot} >> {shift}) & {mask}")
        if spec.is_raw:
            decode_lines.append(f"    {value} = {field}")
        else:
            offset = f" + {spec.offset!r}" if spec.offset != 0 else ""
            factor = field if shift < 0 else f"({field})"
            decode_lines.append(f"    {value} = {factor} * {spec.scale!r}{offset}")
        raw_min = -(1 << (spec.length - 1)) if spec.is_signed else 0
        raw_max = (1 << (spec.length - 1)) - 1 if spec.is_signed else (1 << spec.length) - 1
        if raw_min * spec.scale + spec.offset < spec.low or \
                raw_max * spec.scale + spec.offset > spec.high:
            checks.append(f"{spec.low!r} <= {value} <= {spec.high!r}")
    range_ok = " and ".join(f"{spec.low!r} <= {name} <= {spec.high!r}"
                            for spec, name in zip(specs, names, strict=True)) or "True"
    fields = ", ".join(" | ".join(parts) for parts in raw_parts)
    slot_names = "".join(f"s{slot}, " for slot in range(n_slots))
    lines = [
        f"def pack({', '.join(names)}):",
        "    try:",
        f"        if not ({range_ok}):",
        f"            raise range_error({values})",
        f"        body = struct_pack({fields})",
        "    except (TypeError, StructError) as exc:",
        f"        raise type_error({values}) from exc",
        "    return body + one_byte[crc8(body)]" if has_crc else "    return body",
        "",
        "",
        "def unpack(data):",
        f"    if len(data) != {length}:",
        "        raise length_error(len(data))",
    ]
    if has_crc:
        lines += [
            "    computed = crc8(data[:-1])",
            "    if computed != data[-1]:",
            "        raise crc_error(computed, data[-1])",
        ]
    lines.append(f"    {slot_names}= struct_unpack_from(data)" if n_slots else "")
    lines += decode_lines
    if checks:
        lines += [f"    if not ({' and '.join(checks)}):", f"        raise range_error({values})"]
    lines.append(f"    return {values}")
    return "\n".join(lines) + "\n"


def _range_error(frame: str, specs: Sequence[SignalSpec],
                 values: Sequence[Any]) -> CanCodecError:
    for spec, value in zip(specs, values, strict=True):
        try:
            in_range = spec.low <= value <= spec.high
        except TypeError:
            return _type_error(frame, specs, values)
        if not in_range:
            return SignalRangeError(frame, spec.name, value, spec.minimum, spec.maximum,
                                    spec.unit)
    return CanCodecError(f"{frame}: values {tuple(values)!r} are out of range")  # unreachable


def _type_error(frame: str, specs: Sequence[SignalSpec], values: Sequence[Any]) -> SignalTypeError:
    for spec, value in zip(specs, values, strict=True):
        if spec.is_raw and not hasattr(value, "__index__"):
            return SignalTypeError(f"{frame}.{spec.name} needs an int, got {value!r}")
        if not spec.is_raw and not isinstance(value, (int, float)):
            return SignalTypeError(f"{frame}.{spec.name} needs a real number, got {value!r}")
    return SignalTypeError(f"{frame}: values {tuple(values)!r} cannot be packed")
