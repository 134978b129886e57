"""Zenoh key expressions and the binary neighbour-state schema (version 1).

Every firmware publishes its own :class:`NeighbourState` on
:func:`state_key`, which carries the grid cell of the robot's point ``h``
(:func:`cell_of`, cells of ``L_max``), so that a firmware can subscribe to
the cells around its own (:func:`cell_states_key`, :func:`cells_around`)
and to its fixed partners wherever they are (:func:`robot_states_key`)
rather than to the fleet (:func:`state_key_all`): Zenoh then delivers
neighbours' states only. Presence is a liveliness token on
:func:`liveliness_key`; the lockstep start-up barrier uses
:func:`ready_key`. The plant's ground truth goes to ``truth.csv``, not
over Zenoh (README, "Where the rig departs from its design card"). No
process spells a key expression itself.

Payload layout (little-endian, :data:`PAYLOAD_SIZE` = 96 bytes, no padding)::

    offset size type     field
         0    1 uint8    schema version (SCHEMA_VERSION = 1)
         1    1 uint8    robot_id
         2    2 uint16   status (NeighbourStatus bits)
         4    4 uint32   tick
         8    8 int64    stamp_ns
        16   80 float64  x_m, y_m, theta_rad, hx_m, hy_m, hvx_m_s, hvy_m_s,
                         omega_rad_s, frame_heading_rad, frame_rate_rad_s

Floats travel as IEEE-754 doubles, so they round-trip bit for bit (-0.0
included): the lockstep rig's determinism depends on it. Both
:func:`pack_state` and :func:`unpack_state` refuse non-finite floats,
out-of-range integers and unknown status bits with :class:`PayloadError`.

Exceptions::

    NeighbourProtocolError(ValueError)
    +-- PayloadError         a payload that cannot be packed or unpacked
    +-- KeyExpressionError   a robot id or key expression that is not ours

This module imports no I/O (no zenoh): the process layer hands it bytes.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

__all__ = [
    "KEY_PREFIX",
    "MAX_ROBOT_ID",
    "PAYLOAD_SIZE",
    "SCHEMA_VERSION",
    "Cell",
    "KeyExpressionError",
    "NeighbourProtocolError",
    "NeighbourState",
    "NeighbourStatus",
    "PayloadError",
    "cell_of",
    "cell_states_key",
    "cells_around",
    "liveliness_key",
    "liveliness_key_all",
    "pack_state",
    "ready_key",
    "ready_key_all",
    "robot_id_from_key",
    "robot_states_key",
    "state_key",
    "state_key_all",
    "unpack_state",
]

KEY_PREFIX = "formation/v1"
"""Root of every key expression of the rig; ``v1`` versions the key space."""

SCHEMA_VERSION = 1
"""Version byte that starts every neighbour-state payload."""

MAX_ROBOT_ID = 255
"""Robot ids are 0 (the leader) .. 255: one byte on the wire."""

_ROBOT = f"{KEY_PREFIX}/robot"


class NeighbourProtocolError(ValueError):
    """Base class of the errors of this module."""


class PayloadError(NeighbourProtocolError):
    """A neighbour-state payload that cannot be packed or unpacked."""


class KeyExpressionError(NeighbourProtocolError):
    """A robot id that is out of range, or a key expression that is not one of ours."""


# --------------------------------------------------------------------------
# Key expressions


def _robot_segment(robot_id: int) -> str:
    if isinstance(robot_id, bool) or not isinstance(robot_id, int) \
            or not 0 <= robot_id <= MAX_ROBOT_ID:
        raise KeyExpressionError(f"robot_id must be an int in [0, {MAX_ROBOT_ID}], "
                                 f"got {robot_id!r}")
    return f"{_ROBOT}/{robot_id}"


Cell = tuple[int, int]
"""A grid cell ``(cx, cy)``: the square ``[cx s, (cx + 1) s) x [cy s, (cy + 1) s)`` for cell size ``s``."""

_CELL = f"{KEY_PREFIX}/cell"


def cell_of(x_m: float, y_m: float, cell_size_m: float) -> Cell:
    """The grid cell holding the point ``(x_m, y_m)`` [m].

    With ``cell_size_m >= L_max``, every point within ``L_max`` of a point of
    cell ``c`` lies in ``cells_around(c, 1)``.

    >>> cell_of(2.5, -0.1, 2.0)
    (1, -1)
    """
    if not cell_size_m > 0:
        raise ValueError(f"cell_size_m must be > 0 m, got {cell_size_m}")
    return math.floor(x_m / cell_size_m), math.floor(y_m / cell_size_m)


def cells_around(cell: Cell, radius: int) -> list[Cell]:
    """The ``(2 radius + 1)^2`` cells within ``radius`` cells of ``cell`` (Chebyshev), row by row.

    >>> cells_around((0, 0), 1)[:4]
    [(-1, -1), (-1, 0), (-1, 1), (0, -1)]
    """
    cx, cy = cell
    return [(cx + dx, cy + dy) for dx in range(-radius, radius + 1) for dy in range(-radius, radius + 1)]


def _cell_segment(cell: Cell) -> str:
    cx, cy = cell
    for value in (cx, cy):
        if isinstance(value, bool) or not isinstance(value, int):
            raise KeyExpressionError(f"cell coordinates must be ints, got {cell!r}")
    return f"{_CELL}/{cx}/{cy}"


def state_key(robot_id: int, cell: Cell) -> str:
    """Key a robot in ``cell`` publishes its state on.

    >>> state_key(3, (0, -1))
    'formation/v1/cell/0/-1/robot/3/state'
    """
    robot = _robot_segment(robot_id).removeprefix(f"{KEY_PREFIX}/")
    return f"{_cell_segment(cell)}/{robot}/state"


def cell_states_key(cell: Cell) -> str:
    """Key expression matching the state of every robot in ``cell``.

    >>> cell_states_key((2, 5))
    'formation/v1/cell/2/5/robot/*/state'
    """
    return f"{_cell_segment(cell)}/robot/*/state"


def robot_states_key(robot_id: int) -> str:
    """Key expression matching one robot's state in whatever cell it is.

    >>> robot_states_key(4)
    'formation/v1/cell/*/*/robot/4/state'
    """
    robot = _robot_segment(robot_id).removeprefix(f"{KEY_PREFIX}/")
    return f"{_CELL}/*/*/{robot}/state"


def state_key_all() -> str:
    """Key expression matching every robot's state (fleet-wide: start-up, tools, tests).

    >>> state_key_all()
    'formation/v1/cell/*/*/robot/*/state'
    """
    return f"{_CELL}/*/*/robot/*/state"


def liveliness_key(robot_id: int) -> str:
    """Key of a robot's liveliness token (presence).

    >>> liveliness_key(0)
    'formation/v1/robot/0/alive'
    """
    return f"{_robot_segment(robot_id)}/alive"


def liveliness_key_all() -> str:
    """Key expression matching every robot's liveliness token."""
    return f"{_ROBOT}/*/alive"


def ready_key(robot_id: int) -> str:
    """Key a firmware uses to say its subscriptions are in place (start-up barrier).

    >>> ready_key(4)
    'formation/v1/robot/4/ready'
    """
    return f"{_robot_segment(robot_id)}/ready"


def ready_key_all() -> str:
    """Key expression matching every robot's ready key."""
    return f"{_ROBOT}/*/ready"


def robot_id_from_key(key: str) -> int:
    """Robot id in a per-robot key (state, alive or ready).

    >>> robot_id_from_key("formation/v1/robot/12/alive")
    12
    >>> robot_id_from_key("formation/v1/cell/-3/7/robot/5/state")
    5

    Raises
    ------
    KeyExpressionError
        If ``key`` is not a per-robot key of this rig.
    """
    key = str(key)
    rest = key
    if key.startswith(f"{_CELL}/"):
        # a state key: cell/<cx>/<cy>/robot/<id>/state, with canonical integer cells
        parts = key.removeprefix(f"{_CELL}/").split("/", 2)
        if len(parts) != 3 or not all(_canonical_int(p, signed=True) for p in parts[:2]):
            raise KeyExpressionError(f"not a per-robot key of {KEY_PREFIX}: {key!r}")
        rest = f"{KEY_PREFIX}/{parts[2]}"
    prefix = f"{_ROBOT}/"
    segment, _, suffix = rest.removeprefix(prefix).partition("/")
    allowed = ("state",) if rest is not key else ("alive", "ready")
    if not rest.startswith(prefix) or suffix not in allowed or not _canonical_int(segment, signed=False) \
            or int(segment) > MAX_ROBOT_ID:
        raise KeyExpressionError(f"not a per-robot key of {KEY_PREFIX}: {key!r}")
    return int(segment)


def _canonical_int(text: str, *, signed: bool) -> bool:
    digits = text[1:] if signed and text.startswith("-") else text
    return digits.isascii() and digits.isdigit() and text == str(int(text))


# --------------------------------------------------------------------------
# Payload


class NeighbourStatus(enum.IntFlag):
    """Condition of the publishing robot; ``OK`` (no bit set) is nominal.

    ESTIMATE_ONLY
        Pose and velocities were propagated without fresh wheel feedback
        (feedback frames missing or late): trust them less.
    HOLD
        The robot is holding still by command (start-up, ground station),
        not tracking the formation.
    NEIGHBOUR_STALE
        At least one neighbour this robot depends on is stale; its own
        command is degraded.
    DRIVER_FAULT
        A motor driver reports a fault (watchdog, over-current, under-voltage).
    FAULT
        The firmware replaced a non-finite or invalid output by a safe value.
    """

    OK = 0
    ESTIMATE_ONLY = 1 << 0
    HOLD = 1 << 1
    NEIGHBOUR_STALE = 1 << 2
    DRIVER_FAULT = 1 << 3
    FAULT = 1 << 4


_STATUS_MASK = int(NeighbourStatus.ESTIMATE_ONLY | NeighbourStatus.HOLD
                   | NeighbourStatus.NEIGHBOUR_STALE | NeighbourStatus.DRIVER_FAULT
                   | NeighbourStatus.FAULT)
_STATUS_BY_VALUE = {value: NeighbourStatus(value) for value in range(_STATUS_MASK + 1)
                    if not value & ~_STATUS_MASK}


@dataclass(frozen=True, slots=True)
class NeighbourState:
    """State one firmware publishes to the others at every exchange tick.

    Attributes
    ----------
    robot_id : int
        Publisher, 0 (leader) .. 255.
    tick : int
        Tick of the sample, uint32.
    stamp_ns : int
        Simulated time the sample was taken [ns], int64.
    x_m, y_m : float
        Estimated position of the axle centre [m; world frame].
    theta_rad : float
        Estimated heading [rad; world frame].
    hx_m, hy_m : float
        Offset (hand) point the formation law controls [m; world frame].
    hvx_m_s, hvy_m_s : float
        Velocity of the offset point [m/s; world frame]; neighbours
        extrapolate the point with it between exchanges.
    omega_rad_s : float
        Yaw rate [rad/s].
    frame_heading_rad : float
        Heading of the formation frame this robot uses [rad; world frame].
    frame_rate_rad_s : float
        Rate of that heading [rad/s].
    status : NeighbourStatus
        Condition flags; ``NeighbourStatus.OK`` when nominal.
    """

    robot_id: int
    tick: int
    stamp_ns: int
    x_m: float
    y_m: float
    theta_rad: float
    hx_m: float
    hy_m: float
    hvx_m_s: float
    hvy_m_s: float
    omega_rad_s: float
    frame_heading_rad: float
    frame_rate_rad_s: float
    status: NeighbourStatus = NeighbourStatus.OK


_FLOAT_FIELDS = ("x_m", "y_m", "theta_rad", "hx_m", "hy_m", "hvx_m_s", "hvy_m_s",
                 "omega_rad_s", "frame_heading_rad", "frame_rate_rad_s")
_LAYOUT = struct.Struct(f"<BBHIq{len(_FLOAT_FIELDS)}d")
PAYLOAD_SIZE = _LAYOUT.size
"""Size of a version-1 payload in bytes (96)."""


def pack_state(state: NeighbourState) -> bytes:
    """Serialise a state into a version-1 payload of :data:`PAYLOAD_SIZE` bytes.

    Raises
    ------
    PayloadError
        If a float is not finite, ``robot_id`` is not in [0, 255], ``tick``
        not a uint32, ``stamp_ns`` not an int64, or ``status`` has unknown bits.

    Examples
    --------
    >>> state = NeighbourState(robot_id=2, tick=10, stamp_ns=20_000_000, x_m=1.0, y_m=-0.5,
    ...                        theta_rad=0.1, hx_m=1.1, hy_m=-0.49, hvx_m_s=0.3, hvy_m_s=0.0,
    ...                        omega_rad_s=0.0, frame_heading_rad=0.0, frame_rate_rad_s=0.0)
    >>> payload = pack_state(state)
    >>> len(payload), payload[0]
    (96, 1)
    >>> unpack_state(payload) == state
    True
    """
    floats = (state.x_m, state.y_m, state.theta_rad, state.hx_m, state.hy_m, state.hvx_m_s,
              state.hvy_m_s, state.omega_rad_s, state.frame_heading_rad, state.frame_rate_rad_s)
    _check_fields(state.robot_id, state.tick, state.stamp_ns, floats, state.status)
    try:
        return _LAYOUT.pack(SCHEMA_VERSION, state.robot_id, int(state.status), state.tick,
                            state.stamp_ns, *floats)
    except struct.error as exc:  # a float field holding a non-number
        raise PayloadError(f"cannot pack neighbour state {state!r}: {exc}") from exc


def unpack_state(data: bytes | bytearray | memoryview,
                 expected_robot_id: int | None = None) -> NeighbourState:
    """Parse a version-1 payload.

    Parameters
    ----------
    data : bytes-like
        The Zenoh sample payload.
    expected_robot_id : int, optional
        Robot id of the key the sample arrived on; a payload naming another
        robot is refused.

    Raises
    ------
    PayloadError
        If the length or version is wrong, a float is not finite, the
        status has unknown bits, or the robot id differs from
        ``expected_robot_id``.
    """
    if len(data) != PAYLOAD_SIZE:
        raise PayloadError(f"neighbour state payload must be {PAYLOAD_SIZE} bytes, "
                           f"got {len(data)}")
    version, robot_id, status, tick, stamp_ns, *floats = _LAYOUT.unpack(data)
    if version != SCHEMA_VERSION:
        raise PayloadError(f"neighbour state schema version {version}, this build reads "
                           f"version {SCHEMA_VERSION}")
    _check_fields(robot_id, tick, stamp_ns, floats, status)
    if expected_robot_id is not None and robot_id != expected_robot_id:
        raise PayloadError(f"payload from robot {robot_id} arrived on the key of robot "
                           f"{expected_robot_id}")
    x, y, theta, hx, hy, hvx, hvy, omega, frame_heading, frame_rate = floats
    return NeighbourState(robot_id, tick, stamp_ns, x, y, theta, hx, hy, hvx, hvy, omega, frame_heading,
                          frame_rate, _STATUS_BY_VALUE[status])


def _check_fields(robot_id: object, tick: object, stamp_ns: object,
                  floats: tuple[object, ...] | list[object], status: object) -> None:
    for name, value, low, high in (("robot_id", robot_id, 0, MAX_ROBOT_ID),
                                   ("tick", tick, 0, 2**32 - 1),
                                   ("stamp_ns", stamp_ns, -(2**63), 2**63 - 1)):
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise PayloadError(f"{name} must be an int in [{low}, {high}], got {value!r}")
    if not isinstance(status, int) or status < 0 or status & ~_STATUS_MASK:
        raise PayloadError(f"status must be NeighbourStatus bits (mask 0x{_STATUS_MASK:X}), "
                           f"got {status!r}")
    for name, value in zip(_FLOAT_FIELDS, floats, strict=True):
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise PayloadError(f"{name} must be a finite number, got {value!r}")
