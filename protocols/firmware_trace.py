"""The firmware trace: each firmware's own view of every tick, as a compact binary record stream.

A firmware (the rig's process, or the in-process runner for each robot)
appends to ``trace/robot<K>.trace`` in its run directory, one write per
tick, so a firmware that is killed keeps every tick it completed. The
records say what the firmware estimated, computed and used, never the
plant's truth (that is ``truth.csv``): the MCAP export sets the two side by side.

File layout (little-endian, no padding)::

    header, 16 bytes:  8s magic (MAGIC)  uint16 version (VERSION)  uint16 robot  uint32 period_ns
    then records, each starting with its type byte:

    'N'  neighbour states the firmware was handed for this tick (and every later
         tick up to the next 'N'), written only when they change:
         1s type  uint8 count  uint16 reserved  uint32 tick,  then count x 96-byte
         neighbour-state payloads (protocols.neighbour, as received, bit for bit)
    'T'  the tick, 128 bytes:
         1s type  uint8 flags (TickFlags)  uint16 reserved  uint32 tick
         int64 t_ns (the tick's sample time, simulated)  int64 wall_ns (CLOCK_REALTIME when recorded)
         13 x float64: x_m, y_m, theta_rad, v_right_rad_s, v_left_rad_s (the dead-reckoned estimate),
                       hx_m, hy_m, hvx_m_s, hvy_m_s (its offset point, world frame),
                       e_l_m, e_phi_rad (its formation errors; NaN without a parent state or on the leader),
                       right_v, left_v (the voltages it computed, before the CAN frame's 1 mV quantisation)
    'P'  the state it published after this tick (exchange ticks), 104 bytes:
         1s type  3x reserved  uint32 tick,  then the 96-byte payload it published

Within a tick the order is 'N' (if any), 'T', 'P' (if any). A file cut
short (a firmware killed mid-write) ends in a partial record, which the
reader drops and counts. Pure: bytes in, bytes out; the process layer
writes them (``runtime.tracelog``).

>>> head = encode_header(robot=2, period_ns=2_000_000)
>>> rec = encode_tick(5, 10_000_000, 0, TickFlags.ARMED, (0.0,) * 11 + (1.5, -1.5))
>>> trace = decode_trace(head + rec)
>>> trace.robot, trace.ticks.tolist(), trace.voltages.tolist()
(2, [5], [[1.5, -1.5]])

Exceptions: :class:`TraceError` (a ``ValueError``) for bytes that are not
a trace (bad magic, unknown version or record type, a neighbour payload
that ``unpack_state`` refuses).
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from protocols.neighbour import PAYLOAD_SIZE, SCHEMA_VERSION, NeighbourState, unpack_state

__all__ = ["MAGIC", "TICK_FIELDS", "VERSION", "FirmwareTrace", "TickFlags", "TraceError", "decode_trace",
           "encode_header", "encode_neighbours", "encode_published", "encode_tick"]

MAGIC = b"FSILTRC\x00"
VERSION = 1
_HEADER = struct.Struct("<8sHHI")
_TICK = struct.Struct("<cBHIqq13d")
_NEIGHBOURS = struct.Struct("<cBHI")
_PUBLISHED = struct.Struct("<c3xI")
_T, _N, _P = b"T", b"N", b"P"
# The neighbour payload's layout (protocols.neighbour, version 1), packed here without pack_state's checks:
# a state the firmware holds passed them on receipt (unpack_state) or was made by its own core, and the
# checks cost tens of microseconds per state, per exchange.
_STATE = struct.Struct("<BBHIq10d")
if _STATE.size != PAYLOAD_SIZE:  # pragma: no cover - a new schema version changes both together
    raise ImportError("protocols.firmware_trace: the neighbour payload layout changed")


def _pack_state(s: NeighbourState) -> bytes:
    return _STATE.pack(SCHEMA_VERSION, s.robot_id, int(s.status), s.tick, s.stamp_ns, s.x_m, s.y_m, s.theta_rad,
                       s.hx_m, s.hy_m, s.hvx_m_s, s.hvy_m_s, s.omega_rad_s, s.frame_heading_rad, s.frame_rate_rad_s)

TICK_FIELDS: tuple[str, ...] = ("x_m", "y_m", "theta_rad", "v_right_rad_s", "v_left_rad_s", "hx_m", "hy_m",
                                "hvx_m_s", "hvy_m_s", "e_l_m", "e_phi_rad", "right_v", "left_v")
"""The float64 fields of a 'T' record, in order."""


class TraceError(ValueError):
    """Bytes that are not a firmware trace (bad magic, unknown version or record type)."""


class TickFlags(enum.IntFlag):
    """Bits of a 'T' record's flags."""

    ARMED = 1
    HOLD = 2
    RIGHT_SATURATED = 4
    LEFT_SATURATED = 8
    NEIGHBOUR_LOST = 16  # a partner had no fresh state (the core's lost_neighbours)


def encode_header(robot: int, period_ns: int) -> bytes:
    """The 16-byte header of robot ``robot``'s trace; ``period_ns`` is the control period."""
    return _HEADER.pack(MAGIC, VERSION, robot, period_ns)


def encode_tick(tick: int, t_ns: int, wall_ns: int, flags: int, values: Sequence[float]) -> bytes:
    """A 'T' record; ``values`` are the 13 floats of :data:`TICK_FIELDS`, in order."""
    return _TICK.pack(_T, flags, 0, tick & 0xFFFF_FFFF, t_ns, wall_ns, *values)


def encode_neighbours(tick: int, states: Iterable[NeighbourState]) -> bytes:
    """An 'N' record: the states handed to the firmware from ``tick`` on (at most 255)."""
    payloads = [_pack_state(s) for s in states]
    return _NEIGHBOURS.pack(_N, len(payloads), 0, tick & 0xFFFF_FFFF) + b"".join(payloads)


def encode_published(tick: int, state: NeighbourState) -> bytes:
    """A 'P' record: the state published after ``tick``."""
    return _PUBLISHED.pack(_P, tick & 0xFFFF_FFFF) + _pack_state(state)


@dataclass(frozen=True)
class FirmwareTrace:
    """A decoded trace. Arrays have one row per 'T' record, in file order.

    ``values[:, c]`` is :data:`TICK_FIELDS`\\ ``[c]``; ``neighbours`` and
    ``published`` hold ``(tick, ...)`` in file order; ``cut_short_bytes``
    counts the bytes of a partial last record (dropped).
    """

    robot: int
    period_ns: int
    ticks: np.ndarray  # (n,) int64
    t_ns: np.ndarray  # (n,) int64
    wall_ns: np.ndarray  # (n,) int64
    flags: np.ndarray  # (n,) uint8
    values: np.ndarray  # (n, 13) float64
    neighbours: list[tuple[int, list[NeighbourState]]]
    published: list[tuple[int, NeighbourState]]
    cut_short_bytes: int

    def field(self, name: str) -> np.ndarray:
        """One column of :data:`TICK_FIELDS` by name."""
        return self.values[:, TICK_FIELDS.index(name)]

    @property
    def voltages(self) -> np.ndarray:
        """``(n, 2)``: right, left [V]."""
        return self.values[:, 11:13]


def decode_trace(data: bytes) -> FirmwareTrace:
    """Decode a whole trace (see the module docstring); a partial last record is dropped and counted.

    Raises
    ------
    TraceError
        If ``data`` does not start with a trace header of this version, or holds an unknown record type.
    """
    if len(data) < _HEADER.size:
        raise TraceError(f"{len(data)} bytes: shorter than a trace header ({_HEADER.size})")
    magic, version, robot, period_ns = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise TraceError(f"not a firmware trace (magic {magic!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise TraceError(f"trace version {version}, this reader knows {VERSION}")
    view = memoryview(data)
    size = len(data)
    offset = _HEADER.size
    ticks: list[tuple[object, ...]] = []
    neighbours: list[tuple[int, list[NeighbourState]]] = []
    published: list[tuple[int, NeighbourState]] = []
    tick_size, n_size, p_size = _TICK.size, _NEIGHBOURS.size, _PUBLISHED.size
    while offset < size:
        kind = data[offset:offset + 1]
        if kind == _T:
            if offset + tick_size > size:
                break
            ticks.append(_TICK.unpack_from(view, offset))
            offset += tick_size
        elif kind == _N:
            if offset + n_size > size:
                break
            _, count, _, tick = _NEIGHBOURS.unpack_from(view, offset)
            end = offset + n_size + count * PAYLOAD_SIZE
            if end > size:
                break
            states = [_unpack(view, at) for at in range(offset + n_size, end, PAYLOAD_SIZE)]
            neighbours.append((tick, states))
            offset = end
        elif kind == _P:
            end = offset + p_size + PAYLOAD_SIZE
            if end > size:
                break
            (_, tick) = _PUBLISHED.unpack_from(view, offset)
            published.append((tick, _unpack(view, offset + p_size)))
            offset = end
        else:
            raise TraceError(f"unknown record type {kind!r} at byte {offset}")
    n = len(ticks)
    values = np.array([row[6:] for row in ticks], dtype=np.float64).reshape(n, len(TICK_FIELDS))
    return FirmwareTrace(
        robot=robot, period_ns=period_ns,
        ticks=np.array([row[3] for row in ticks], dtype=np.int64),
        t_ns=np.array([row[4] for row in ticks], dtype=np.int64),
        wall_ns=np.array([row[5] for row in ticks], dtype=np.int64),
        flags=np.array([row[1] for row in ticks], dtype=np.uint8),
        values=values, neighbours=neighbours, published=published, cut_short_bytes=size - offset)


def _unpack(view: memoryview, at: int) -> NeighbourState:
    try:
        return unpack_state(bytes(view[at:at + PAYLOAD_SIZE]))
    except ValueError as exc:
        raise TraceError(f"byte {at}: {exc}") from None
