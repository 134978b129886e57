"""One robot as a MAVLink vehicle: protocol state and vehicle policy, no I/O.

The firmware process feeds :meth:`MavlinkVehicle.receive` the UDP datagrams it
gets and sends back the datagrams it returns; it asks
:meth:`MavlinkVehicle.telemetry` every control tick for the messages due and
:meth:`MavlinkVehicle.take_actions` for what a ground station asked the robot
to do (arm, change mode, set a parameter, follow a mission or a guided target).
No sockets, no threads, no clock: time is the ``t_s`` argument (simulated
seconds), so telemetry rates, upload time-outs and signing timestamps are all
in simulated time and a run is deterministic. The MAVLink dialect is chosen
explicitly (``pymavlink.dialects.v20.common``), never through
``MAVLINK_DIALECT``; ``mavutil`` is not used.

Identity and modes
------------------
HEARTBEAT: ``MAV_TYPE_GROUND_ROVER``, ``MAV_AUTOPILOT_GENERIC``. ``base_mode``
always has ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, plus ``SAFETY_ARMED`` when
armed, ``AUTO_ENABLED`` in FORMATION and ``GUIDED_ENABLED`` in GUIDED;
``system_status`` is ``MAV_STATE_ACTIVE`` when armed, else ``STANDBY``.
``custom_mode`` is the :class:`Mode` number:

====  ===========  ==========================================================
 4    HOLD         stop (zero wheel speeds)
10    FORMATION    the formation law; for the leader AUTO: its path, or the
                   uploaded mission when there is one
15    GUIDED       leader only: drive to the last guided target
====  ===========  ==========================================================

The numbers are ArduRover's (HOLD, AUTO, GUIDED), so MAVProxy shows and
sets them by name (``mode HOLD``, ``mode AUTO``, ``mode GUIDED``).
The vehicle starts **armed in FORMATION** (the rig starts running); a ground
station disarms it or sets HOLD to stop it. Setting a mode is done with
``MAV_CMD_DO_SET_MODE`` (param1 must carry ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``,
param2 is the number above) or the legacy SET_MODE message (answered, like
ArduPilot does, with a COMMAND_ACK whose ``command`` is 11, SET_MODE's id).

Frames
------
World frame (the rig's): x east, y north, z up, ``theta`` counter-clockwise
from east. MAVLink local frame: NED, so north = y, east = x, down = -z, and
``yaw_ned = pi/2 - theta`` wrapped to (-pi, pi]; velocities likewise
(``vx_ned = vy``, ``vy_ned = vx``) and ``yawspeed = -yaw_rate``. Geodetic
positions use a local flat-earth (equirectangular) conversion about the
configured origin, ``R = 6378137 m``::

    lat = lat0 + degrees(north / R)
    lon = lon0 + degrees(east / (R cos(lat0)))

accurate to centimetres within a few kilometres of the origin; waypoints
farther than :data:`MAX_WAYPOINT_RANGE_M` from it are refused. GLOBAL_POSITION_INT
carries ``alt`` = the origin's altitude (the ground is flat), ``relative_alt`` 0
and ``hdg`` in centidegrees 0..35999.

Telemetry (rates in simulated time, on absolute deadlines from the first call)
-------------------------------------------------------------------------------
HEARTBEAT at ``heartbeat_hz``; ATTITUDE, LOCAL_POSITION_NED and
GLOBAL_POSITION_INT at ``position_hz``; SYS_STATUS, BATTERY_STATUS, one
NAMED_VALUE_FLOAT per formation error and (leader) MISSION_CURRENT at
``status_hz``. ``MAV_CMD_SET_MESSAGE_INTERVAL`` changes one message's interval
(-1 disables it, 0 restores the default); ``MAV_CMD_REQUEST_MESSAGE`` sends one
of them, or AUTOPILOT_VERSION, once. A state with a non-finite pose sends no
position messages for that cycle, and so does one farther than
:data:`MAX_TELEMETRY_RANGE_M` from the origin (counted in ``stats.unsendable_state``).

Commands (COMMAND_LONG; COMMAND_INT too)
----------------------------------------
Only those addressed to this system (``target_system`` = own id or 0) and
component (own id or 0); others are ignored silently (``stats.not_for_us``).
ARM_DISARM (400), DO_SET_MODE (176), REQUEST_MESSAGE (512),
REQUEST_AUTOPILOT_CAPABILITIES (520), SET_MESSAGE_INTERVAL (511) and, for the
leader, DO_REPOSITION (192: a guided target; bit 0 of param2 switches to
GUIDED) are answered with COMMAND_ACK ACCEPTED or DENIED (invalid parameters,
GUIDED on a follower); any other command with ``MAV_RESULT_UNSUPPORTED``.

Parameters
----------
PARAM_REQUEST_LIST answers every parameter as PARAM_VALUE (REAL32, with
``param_count`` and ``param_index``); PARAM_REQUEST_READ by index, or by name
when the index is -1. PARAM_SET within the range is stored and echoed (and
queued as :class:`ParamChanged`); out of range or non-finite it is refused by
echoing the unchanged value (the protocol's refusal). An unknown name is
answered with a STATUSTEXT (warning) for PARAM_SET and not at all for
PARAM_REQUEST_READ (the ground station times out, as with PX4/ArduPilot).
Values cross the wire as float32: a received value is read back as the
shortest decimal with the same float32 (``0.1``, not ``0.10000000149``), and a
value whose float32 equals a bound's is that bound.

Missions (leader only)
----------------------
Upload: MISSION_COUNT(n) → MISSION_REQUEST_INT(0..n-1) one at a time →
MISSION_ACK ACCEPTED and :class:`MissionUploaded`. Items (MISSION_ITEM_INT, or
legacy MISSION_ITEM) must be ``MAV_CMD_NAV_WAYPOINT`` in
``MAV_FRAME_LOCAL_NED`` (MISSION_ITEM_INT: x north, y east in metres * 1e4, as
common.xml defines it; MISSION_ITEM: metres) or a global frame (GLOBAL,
GLOBAL_RELATIVE_ALT and their _INT forms; MISSION_ITEM_INT: degE7,
MISSION_ITEM: degrees). z, params 1-4, ``current`` and ``autocontinue`` are
ignored (a ground robot). A bad item ends the upload with the matching
MISSION_ACK (INVALID_SEQUENCE, UNSUPPORTED, UNSUPPORTED_FRAME,
INVALID_PARAM5_X / INVALID_PARAM6_Y, NO_SPACE above :data:`MAX_MISSION_ITEMS`)
and drops it; a repeat of the item just accepted is answered by requesting the
next one again. A request unanswered for :data:`MISSION_RETRY_S` is sent again
by :meth:`~MavlinkVehicle.telemetry`; no item for :data:`MISSION_TIMEOUT_S`
drops the upload. MISSION_COUNT 0 and MISSION_CLEAR_ALL clear the mission
(``MissionUploaded(())``: back to the leader's path). Download
(MISSION_REQUEST_LIST, then MISSION_REQUEST_INT / MISSION_REQUEST) returns the
items as uploaded. A follower answers MISSION_COUNT with
``MAV_MISSION_UNSUPPORTED`` and a download with a count of 0.

SET_POSITION_TARGET_LOCAL_NED (``MAV_FRAME_LOCAL_NED``) and
SET_POSITION_TARGET_GLOBAL_INT give the leader in GUIDED a target
(``GuidedTarget(x_m=east, y_m=north)``); x and y must not be masked (velocity,
acceleration and yaw fields are ignored). Otherwise they are refused without
a reply and counted (``stats.guided_refused``).

Signing
-------
With ``signing_key`` (32 bytes) every outgoing message is signed (MAVLink 2,
link id 0) and every incoming message except HEARTBEAT and RADIO_STATUS must
carry a valid signature (pymavlink's ``MAVLink.signing``: its replay check per
stream included, except that a message with a wrong signature no longer
advances its stream's timestamp, which in pymavlink would let anyone without
the key lock a ground station out); the others are refused, not acted upon,
and counted (``refused_unsigned``, ``bad_signature``). The signing timestamp is
``signing_timestamp_offset_10us + round(t_s * 1e5)`` (MAVLink's 10 us units
since 2015-01-01 00:00 UTC), never going backwards, one more per message sent,
and raised to a valid incoming timestamp when that is ahead. A ground station
accepts a new stream only if it is at most a minute behind its own clock, so
the process should set the offset to the wall-clock time at start, e.g.
``int((time.time() - 1420070400) * 1e5)``; the default 0 keeps runs
deterministic (tests).

Robustness
----------
No datagram makes :meth:`~MavlinkVehicle.receive` raise: garbage, bad CRC, bad
length and a message cut short by the end of its datagram are counted in
``stats.parse_errors`` (a datagram is self-contained: nothing carries over to
the next one); unknown message ids in ``stats.unknown_messages``.

Exceptions (raised only for programming errors, never for received data):
:class:`MavlinkVehicleError`, and below it :class:`ConfigError` (a bad
:class:`MavlinkConfig`) and :class:`ParameterError` (unknown parameter, value
out of range, bad :class:`ParamSpec`); both are also ``ValueError``.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mav

EARTH_RADIUS_M = 6378137.0
MAX_MISSION_ITEMS = 64
MISSION_TIMEOUT_S = 5.0  # no item for this long (simulated time): the upload is dropped
MISSION_RETRY_S = 1.0  # an unanswered MISSION_REQUEST_INT is sent again after this long
MAX_WAYPOINT_RANGE_M = 10_000.0  # farther from the origin the flat-earth conversion is not trusted
MAX_TELEMETRY_RANGE_M = 1_000_000.0  # a pose farther from the origin is not sent (it has no sensible lat/lon)
SIGNING_TICKS_PER_S = 100_000  # MAVLink signing timestamps count 10 us
MAVLINK_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC
UNSIGNED_ALLOWED = frozenset({mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_RADIO_STATUS})

_UINT16_MAX = 0xFFFF
_INT16_MAX = 0x7FFF
_FLOAT32_MAX = 3.4028234663852886e38
_LOCAL_SCALE = 1e4  # MISSION_ITEM_INT local frames: metres * 1e4
_GLOBAL_SCALE = 1e7  # degE7
_GLOBAL_FRAMES = frozenset({mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                            mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
_SET_MODE_COMMAND_ID = mav.MAVLINK_MSG_ID_SET_MODE  # COMMAND_ACK.command answering a SET_MODE message


class MavlinkVehicleError(Exception):
    """Base of this module's exceptions (programming errors only, never received data)."""


class ConfigError(MavlinkVehicleError, ValueError):
    """A :class:`MavlinkConfig` field out of range; the message names the field, its unit and its range."""


class ParameterError(MavlinkVehicleError, ValueError):
    """Unknown parameter, value out of its range, or a bad :class:`ParamSpec`."""


@dataclass(frozen=True)
class MavlinkConfig:
    """One robot's MAVLink identity, telemetry rates [Hz], geodetic origin and signing.

    Raises
    ------
    ConfigError
        a field out of range (the message names it, its unit and its range).
    """

    system_id: int  # 1..255, one per robot
    component_id: int = mav.MAV_COMP_ID_AUTOPILOT1
    heartbeat_hz: float = 1.0
    position_hz: float = 10.0  # ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT
    status_hz: float = 1.0  # SYS_STATUS, BATTERY_STATUS, NAMED_VALUE_FLOAT, MISSION_CURRENT
    origin_lat_deg: float = 47.397742  # geodetic origin of the world frame (PX4 SITL's default)
    origin_lon_deg: float = 8.545594
    origin_alt_m: float = 488.0  # above mean sea level
    signing_key: bytes | None = None  # 32 bytes: MAVLink 2 signing on
    is_leader: bool = False
    signing_timestamp_offset_10us: int = 0  # added to t_s in signing timestamps (see the module docstring)

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 1 <= value <= 255:
                raise ConfigError(f"{name} must be an integer in 1..255, got {value!r}")
        for name in ("heartbeat_hz", "position_hz", "status_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= 1000.0):
                raise ConfigError(f"{name} must be in (0, 1000] Hz, got {value!r}")
        if not (math.isfinite(self.origin_lat_deg) and abs(self.origin_lat_deg) < 89.0):
            raise ConfigError(f"origin_lat_deg must be in (-89, 89) deg, got {self.origin_lat_deg!r}")
        if not (math.isfinite(self.origin_lon_deg) and abs(self.origin_lon_deg) <= 180.0):
            raise ConfigError(f"origin_lon_deg must be in [-180, 180] deg, got {self.origin_lon_deg!r}")
        if not (math.isfinite(self.origin_alt_m) and abs(self.origin_alt_m) < 1e6):
            raise ConfigError(f"origin_alt_m must be in (-1e6, 1e6) m, got {self.origin_alt_m!r}")
        if self.signing_key is not None and (not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32):
            raise ConfigError("signing_key must be None or 32 bytes")
        offset = self.signing_timestamp_offset_10us
        if not isinstance(offset, int) or not 0 <= offset < 2**47:
            raise ConfigError(f"signing_timestamp_offset_10us must be an integer in [0, 2**47) x 10 us, got {offset!r}")


class Mode(enum.Enum):
    """Vehicle mode; the value is HEARTBEAT's ``custom_mode``.

    The numbers are ArduRover's (HOLD 4, AUTO 10, GUIDED 15), so ground
    stations that name a ground rover's modes as ArduRover does (MAVProxy:
    ``mode HOLD``, ``mode AUTO``, ``mode GUIDED``) show and set them by name.
    """

    HOLD = 4  # stop
    FORMATION = 10  # AUTO: the formation law (for the leader: its path or mission)
    GUIDED = 15  # leader only: drive to the guided target


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (ASCII, at most 16 characters), default value and range (inclusive).

    Raises
    ------
    ParameterError
        a bad name, a non-finite or float32-overflowing number, or the default outside the range.
    """

    name: str
    value: float
    minimum: float
    maximum: float
    description: str = ""

    def __post_init__(self) -> None:
        if not (self.name and self.name.isascii() and self.name.isprintable() and len(self.name) <= 16):
            raise ParameterError(f"parameter name must be 1..16 printable ASCII characters, got {self.name!r}")
        for name in ("value", "minimum", "maximum"):
            number = getattr(self, name)
            if not (math.isfinite(number) and abs(number) <= _FLOAT32_MAX):
                raise ParameterError(f"{self.name}: {name} must be a finite float32, got {number!r}")
        if not self.minimum <= self.value <= self.maximum:
            raise ParameterError(f"{self.name}: default {self.value} outside [{self.minimum}, {self.maximum}]")


class ParameterTable:
    """Current values of a fixed list of parameters, in index order.

    Raises
    ------
    ParameterError
        duplicate names (constructor); unknown name or index; a value out of range.
    """

    def __init__(self, specs: list[ParamSpec]) -> None:
        self._specs = tuple(specs)
        self._index = {spec.name: i for i, spec in enumerate(self._specs)}
        if len(self._index) != len(self._specs):
            raise ParameterError("duplicate parameter names")
        self._values = [float(spec.value) for spec in self._specs]

    @property
    def count(self) -> int:
        """Number of parameters."""
        return len(self._specs)

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def names(self) -> list[str]:
        """Names in index order."""
        return [spec.name for spec in self._specs]

    def index(self, name: str) -> int:
        """Index of ``name`` (0-based, the order of the specs)."""
        try:
            return self._index[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    def by_index(self, i: int) -> str:
        """Name of the parameter at index ``i``."""
        if not 0 <= i < len(self._specs):
            raise ParameterError(f"parameter index {i} outside 0..{len(self._specs) - 1}")
        return self._specs[i].name

    def spec(self, name: str) -> ParamSpec:
        """The declaration of ``name`` (default, range, description)."""
        return self._specs[self.index(name)]

    def get(self, name: str) -> float:
        """Current value of ``name``."""
        return self._values[self.index(name)]

    def set(self, name: str, value: float) -> float:
        """Store ``value`` if finite and within the range; returns the stored value.

        Raises
        ------
        ParameterError
            unknown name, or the value non-finite or outside ``[minimum, maximum]`` (both named).
        """
        i = self.index(name)
        spec = self._specs[i]
        value = float(value)
        if not (math.isfinite(value) and spec.minimum <= value <= spec.maximum):
            raise ParameterError(f"{name} = {value} outside its range [{spec.minimum}, {spec.maximum}]")
        self._values[i] = value
        return value


class VehicleState(NamedTuple):
    """What the firmware knows of itself at ``t_s`` [s] (world frame: x east, y north, theta CCW from east).

    Positions [m], heading [rad], velocities [m/s], yaw rate [rad/s, CCW], motor bus voltage [V],
    formation errors by name (at most 10 ASCII characters, longer names are cut) [m or rad],
    whether the motor drivers report a fault.
    """

    t_s: float
    x_m: float
    y_m: float
    theta_rad: float
    vx_m_s: float
    vy_m_s: float
    yaw_rate_rad_s: float
    bus_voltage_v: float
    formation_errors: dict[str, float]
    motor_fault: bool = False  # the motor drivers report a fault (over-current): SYS_STATUS says unhealthy


class Arm(NamedTuple):
    """Arm (True) or disarm (False) the motors."""

    armed: bool


class SetMode(NamedTuple):
    """Switch to ``mode``."""

    mode: Mode


class ParamChanged(NamedTuple):
    """Parameter ``name`` now has ``value`` (already stored in the table)."""

    name: str
    value: float


class MissionUploaded(NamedTuple):
    """The leader's new mission: world-frame waypoints (x east, y north) [m]; empty: mission cleared."""

    waypoints: tuple[tuple[float, float], ...]


class GuidedTarget(NamedTuple):
    """Drive the leader (in GUIDED) to this world-frame point [m]."""

    x_m: float
    y_m: float


Action = Arm | SetMode | ParamChanged | MissionUploaded | GuidedTarget


@dataclass
class VehicleStats:
    """Counts of what the vehicle received, refused and sent."""

    received: int = 0  # messages decoded and accepted (signature policy passed)
    sent: int = 0
    refused_unsigned: int = 0  # unsigned message while signing is on (not HEARTBEAT/RADIO_STATUS)
    bad_signature: int = 0  # signed with another key, or a replayed/old timestamp
    parse_errors: int = 0  # garbage, bad CRC or length, truncated message
    unknown_messages: int = 0  # message id not in common.xml
    unknown_commands: int = 0  # answered MAV_RESULT_UNSUPPORTED
    not_for_us: int = 0  # addressed to another system or component
    ignored: int = 0  # valid messages this vehicle has no use for
    param_refused: int = 0
    param_unknown: int = 0
    mission_errors: int = 0  # uploads ended by a bad item or count
    mission_timeouts: int = 0
    guided_refused: int = 0
    unsendable_state: int = 0  # telemetry cycles without position messages: pose non-finite or too far
    handler_errors: int = 0  # a value no handler anticipated (should stay 0)


# ----------------------------------------------------------------------------------------------- frames


def wrap_pi(angle_rad: float) -> float:
    """``angle_rad`` wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle_rad, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def yaw_ned_from_theta(theta_rad: float) -> float:
    """NED yaw (clockwise from north) [rad, (-pi, pi]] of a world heading (CCW from east)."""
    return wrap_pi(math.pi / 2 - theta_rad)


def world_to_geodetic(x_m: float, y_m: float, origin_lat_deg: float, origin_lon_deg: float) -> tuple[float, float]:
    """Latitude and longitude [deg] of world point (x east, y north) [m], flat earth about the origin.

    >>> lat, lon = world_to_geodetic(0.0, 111.319490793, 0.0, 0.0)
    >>> round(lat, 9), lon
    (0.001, 0.0)
    """
    lat = origin_lat_deg + math.degrees(y_m / EARTH_RADIUS_M)
    lon = origin_lon_deg + math.degrees(x_m / (EARTH_RADIUS_M * math.cos(math.radians(origin_lat_deg))))
    return lat, (lon + 180.0) % 360.0 - 180.0


def geodetic_to_world(lat_deg: float, lon_deg: float, origin_lat_deg: float, origin_lon_deg: float
                      ) -> tuple[float, float]:
    """World point (x east, y north) [m] of a latitude and longitude [deg]; inverse of :func:`world_to_geodetic`."""
    dlon = (lon_deg - origin_lon_deg + 180.0) % 360.0 - 180.0
    north = math.radians(lat_deg - origin_lat_deg) * EARTH_RADIUS_M
    east = math.radians(dlon) * EARTH_RADIUS_M * math.cos(math.radians(origin_lat_deg))
    return east, north


# ----------------------------------------------------------------------------------------------- helpers


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def _shortest_f32(value: float) -> float:
    """The shortest decimal that has the same float32 as ``value`` (0.1, not 0.10000000149)."""
    target = _f32(value)
    for digits in range(1, 10):
        candidate = float(f"{target:.{digits}g}")
        if abs(candidate) <= _FLOAT32_MAX and _f32(candidate) == target:  # near FLT_MAX it may round past
            return candidate
    return target


def _clamp_int(value: float, low: int, high: int) -> int:
    """``value`` rounded into [low, high]; infinities saturate, NaN gives 0."""
    return 0 if math.isnan(value) else int(round(min(max(value, low), high)))


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _wire_f32(value: float) -> float:
    """A finite ``value`` clamped into float32's range (struct refuses to pack a larger one)."""
    return min(max(value, -_FLOAT32_MAX), _FLOAT32_MAX)


def _check_time(t_s: float) -> None:
    if not math.isfinite(t_s):
        raise ValueError(f"t_s must be finite, got {t_s}")


class _Outbox:
    """The file-like pymavlink's ``MAVLink.send`` writes each packed message to."""

    def __init__(self) -> None:
        self.packets: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.packets.append(bytes(data))


@dataclass
class _Schedule:
    """One telemetry message's absolute deadlines: ``anchor + k * period`` from the first call."""

    default_period_s: float
    period_s: float | None = None  # None: disabled
    anchor_s: float | None = None
    k: int = 0

    def __post_init__(self) -> None:
        self.period_s = self.default_period_s

    def set_period(self, period_s: float | None) -> None:
        self.period_s, self.anchor_s, self.k = period_s, None, 0

    def due(self, t_s: float) -> bool:
        """True once per deadline reached; missed deadlines are skipped, not made up."""
        if self.period_s is None:
            return False
        if self.anchor_s is None:
            self.anchor_s, self.k = t_s, 0
        if t_s + 1e-9 < self.anchor_s + self.k * self.period_s:
            return False
        self.k = max(self.k + 1, math.floor((t_s - self.anchor_s) / self.period_s + 1e-9) + 1)
        return True


class _Item(NamedTuple):
    """A mission item as stored: MISSION_ITEM_INT's encoding (local: m * 1e4, global: degE7)."""

    frame: int
    x: int
    y: int
    z: float
    params: tuple[float, float, float, float]


@dataclass
class _Upload:
    partner: tuple[int, int]  # (system, component) of the ground station uploading
    count: int
    last_item_s: float
    last_request_s: float
    items: list[_Item] = field(default_factory=list)
    waypoints: list[tuple[float, float]] = field(default_factory=list)


class _ItemRefused(Exception):
    def __init__(self, result: int) -> None:
        super().__init__(result)
        self.result = result


# ----------------------------------------------------------------------------------------------- the vehicle


class MavlinkVehicle:
    """Protocol state and vehicle policy of one robot (see the module docstring).

    Attributes
    ----------
    armed, mode
        what the vehicle reports; changed by accepted commands (each also queued as an action).
    stats
        :class:`VehicleStats`.
    """

    def __init__(self, config: MavlinkConfig, params: ParameterTable) -> None:
        self.config = config
        self.params = params
        self.armed = True
        self.mode = Mode.FORMATION
        self.stats = VehicleStats()
        self._actions: list[Action] = []
        self._outbox = _Outbox()
        self._mav = mav.MAVLink(self._outbox, config.system_id, config.component_id)
        self._mav.robust_parsing = True
        signing = self._mav.signing
        signing.timestamp = config.signing_timestamp_offset_10us
        if config.signing_key is not None:
            signing.secret_key = config.signing_key
            signing.link_id = 0
            signing.sign_outgoing = True
            signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_ALLOWED
        hb, pos, status = 1.0 / config.heartbeat_hz, 1.0 / config.position_hz, 1.0 / config.status_hz
        self._streams: dict[int, _Schedule] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: _Schedule(hb),
            mav.MAVLINK_MSG_ID_ATTITUDE: _Schedule(pos),
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _Schedule(pos),
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _Schedule(pos),
            mav.MAVLINK_MSG_ID_SYS_STATUS: _Schedule(status),
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: _Schedule(status),
            mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: _Schedule(status),
        }
        if config.is_leader:
            self._streams[mav.MAVLINK_MSG_ID_MISSION_CURRENT] = _Schedule(status)
        self._builders: dict[int, Callable[[VehicleState], list[mav.MAVLink_message]]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: lambda _s: [self._heartbeat()],
            mav.MAVLINK_MSG_ID_ATTITUDE: lambda s: [self._attitude(s)],
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda s: [self._local_position(s)],
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: lambda s: [self._global_position(s)],
            mav.MAVLINK_MSG_ID_SYS_STATUS: lambda s: [self._sys_status(s)],
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: lambda s: [self._battery_status(s)],
            mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: self._named_values,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: lambda _s: [self._mission_current()],
        }
        self._position_streams = frozenset({mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT})
        self._last_state: VehicleState | None = None
        self._mission: list[_Item] = []
        self._mission_partner: tuple[int, int] | None = None  # who uploaded the stored mission
        self._mission_seq = 0
        self._mission_complete = False
        self._upload: _Upload | None = None
        self._handlers: dict[str, Callable[[mav.MAVLink_message, float], list[bytes]]] = {
            "HEARTBEAT": self._on_link_message, "RADIO_STATUS": self._on_link_message,
            "COMMAND_LONG": self._on_command_long, "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list, "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_COUNT": self._on_mission_count, "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_ITEM": self._on_mission_item, "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request, "MISSION_REQUEST": self._on_mission_request,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all, "MISSION_ACK": self._on_mission_ack,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_position_target_global,
        }

    # ------------------------------------------------------------------------------------------- interface

    def receive(self, datagram: bytes, t_s: float) -> list[bytes]:
        """Parse one UDP datagram (any number of messages) at ``t_s`` [s]; returns the replies, one per datagram.

        Never raises on the datagram's content: what cannot be parsed is counted in ``stats``.

        Raises
        ------
        ValueError
            a non-finite ``t_s`` (a programming error).
        """
        _check_time(t_s)
        self._advance(t_s)
        replies: list[bytes] = []
        for msg in self._parse(datagram):
            if isinstance(msg, mav.MAVLink_bad_data):
                self._count_bad(msg)
                continue
            if isinstance(msg, mav.MAVLink_unknown):
                self.stats.unknown_messages += 1
                continue
            self.stats.received += 1
            handler = self._handlers.get(msg.get_type(), self._on_ignored)
            try:
                replies.extend(handler(msg, t_s))
            except (ValueError, OverflowError, TypeError, struct.error):
                self.stats.handler_errors += 1
        return replies

    def telemetry(self, t_s: float, state: VehicleState) -> list[bytes]:
        """The messages due at ``t_s`` [s] for ``state``, each its own datagram (and a mission re-request).

        Any ``state`` is sent safely: a non-finite pose skips the position messages, values beyond
        float32 are clamped, a non-finite voltage is reported unknown, non-finite errors are left out.

        Raises
        ------
        ValueError
            a non-finite ``t_s`` (a programming error).
        """
        _check_time(t_s)
        self._advance(t_s)
        self._last_state = state
        pose_ok = self._pose_ok(state)
        out: list[bytes] = []
        skipped = False
        for msg_id, schedule in self._streams.items():
            if not schedule.due(t_s):
                continue
            if msg_id in self._position_streams and not pose_ok:
                skipped = True
                continue
            out.extend(self._emit(m) for m in self._builders[msg_id](state))
        self.stats.unsendable_state += int(skipped)
        upload = self._upload
        if upload is not None and t_s - upload.last_request_s >= MISSION_RETRY_S:
            upload.last_request_s = t_s
            out.append(self._request_item(upload))
        return out

    def take_actions(self) -> list[Action]:
        """The actions accepted since the last call, oldest first."""
        actions, self._actions = self._actions, []
        return actions

    def mission_progress(self, current_seq: int, reached_seq: int | None, t_s: float) -> list[bytes]:
        """The firmware's mission progress: MISSION_CURRENT, and MISSION_ITEM_REACHED if ``reached_seq`` is set.

        Raises
        ------
        ValueError
            a sequence number outside 0..65535, or a non-finite ``t_s``.
        """
        _check_time(t_s)
        for seq in (current_seq, reached_seq):
            if seq is not None and not 0 <= seq <= _UINT16_MAX:
                raise ValueError(f"mission sequence numbers must be in 0..65535, got {seq}")
        self._advance(t_s)
        self._mission_seq = current_seq
        out = [self._emit(self._mission_current())]
        if reached_seq is not None:
            self._mission_complete = bool(self._mission) and reached_seq >= len(self._mission) - 1
            out.append(self._emit(self._mav.mission_item_reached_encode(reached_seq)))
        return out

    # ------------------------------------------------------------------------------------------- plumbing

    def _advance(self, t_s: float) -> None:
        """Move the signing clock to ``t_s`` (never backwards) and time out a stalled mission upload."""
        ticks = self.config.signing_timestamp_offset_10us + round(max(t_s, 0.0) * SIGNING_TICKS_PER_S)
        self._mav.signing.timestamp = max(self._mav.signing.timestamp, ticks)
        if self._upload is not None and t_s - self._upload.last_item_s > MISSION_TIMEOUT_S:
            self._upload = None
            self.stats.mission_timeouts += 1

    def _parse(self, datagram: bytes) -> list[mav.MAVLink_message]:
        signing = self._mav.signing
        msgs: list[mav.MAVLink_message] = []
        chunk = datagram
        try:
            while True:
                streams = dict(signing.stream_timestamps)
                msg = self._mav.parse_char(chunk)
                chunk = b""
                if msg is None:
                    break
                if isinstance(msg, mav.MAVLink_bad_data) and msg.reason == "Invalid signature":
                    # pymavlink records a stream's timestamp before it checks the signature: undo it, or
                    # anyone without the key could block a ground station by sending a timestamp far ahead.
                    signing.stream_timestamps = streams
                msgs.append(msg)
        except Exception:  # a third-party parser: nothing it raises on bad input may escape
            self.stats.parse_errors += 1
        if self._mav.buf_len() > 0:  # a message cut short by the end of the datagram
            self.stats.parse_errors += 1
        # A datagram is self-contained: start the next one with an empty parser.
        self._mav.buf, self._mav.buf_index = bytearray(), 0
        self._mav.expected_length = mav.HEADER_LEN_V1 + 2
        self._mav.have_prefix_error = False
        return msgs

    def _count_bad(self, msg: mav.MAVLink_bad_data) -> None:
        if msg.reason == "Invalid signature":
            data = msg.data
            signed = len(data) > 2 and data[0] == mav.PROTOCOL_MARKER_V2 and data[2] & mav.MAVLINK_IFLAG_SIGNED
            if signed:
                self.stats.bad_signature += 1
            else:
                self.stats.refused_unsigned += 1
        else:
            self.stats.parse_errors += 1

    def _emit(self, msg: mav.MAVLink_message) -> bytes:
        self._mav.send(msg)
        self.stats.sent += 1
        return self._outbox.packets.pop()

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.config.system_id) and (
            target_component is None or target_component in (0, self.config.component_id))
        if not ok:
            self.stats.not_for_us += 1
        return ok

    def _on_link_message(self, _msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        """A ground station's HEARTBEAT or a radio's RADIO_STATUS: nothing to answer."""
        return []

    def _on_ignored(self, _msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        self.stats.ignored += 1
        return []

    # ------------------------------------------------------------------------------------------- telemetry

    @staticmethod
    def _pose_ok(s: VehicleState) -> bool:
        return (_finite(s.x_m, s.y_m, s.theta_rad, s.vx_m_s, s.vy_m_s, s.yaw_rate_rad_s)
                and max(abs(s.x_m), abs(s.y_m)) <= MAX_TELEMETRY_RANGE_M)

    @staticmethod
    def _boot_ms(t_s: float) -> int:
        return int(max(t_s, 0.0) * 1000.0) & 0xFFFFFFFF if math.isfinite(t_s) else 0

    def _heartbeat(self) -> mav.MAVLink_message:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode is Mode.FORMATION:
            base |= mav.MAV_MODE_FLAG_AUTO_ENABLED
        elif self.mode is Mode.GUIDED:
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_GENERIC, base,
                                          self.mode.value, status)

    def _attitude(self, s: VehicleState) -> mav.MAVLink_message:
        return self._mav.attitude_encode(self._boot_ms(s.t_s), 0.0, 0.0, yaw_ned_from_theta(s.theta_rad),
                                         0.0, 0.0, _wire_f32(-s.yaw_rate_rad_s))

    def _local_position(self, s: VehicleState) -> mav.MAVLink_message:
        north, east, v_north, v_east = (_wire_f32(v) for v in (s.y_m, s.x_m, s.vy_m_s, s.vx_m_s))
        return self._mav.local_position_ned_encode(self._boot_ms(s.t_s), north, east, 0.0, v_north, v_east, 0.0)

    def _global_position(self, s: VehicleState) -> mav.MAVLink_message:
        c = self.config
        lat, lon = world_to_geodetic(s.x_m, s.y_m, c.origin_lat_deg, c.origin_lon_deg)
        hdg = round(math.degrees(yaw_ned_from_theta(s.theta_rad)) % 360.0 * 100.0) % 36000
        return self._mav.global_position_int_encode(
            self._boot_ms(s.t_s), _clamp_int(lat * _GLOBAL_SCALE, -900_000_000, 900_000_000),
            _clamp_int(lon * _GLOBAL_SCALE, -1_800_000_000, 1_800_000_000), round(c.origin_alt_m * 1000.0), 0,
            _clamp_int(s.vy_m_s * 100.0, -_INT16_MAX, _INT16_MAX),
            _clamp_int(s.vx_m_s * 100.0, -_INT16_MAX, _INT16_MAX), 0, hdg)

    @staticmethod
    def _millivolts(volts: float) -> int:
        return _clamp_int(volts * 1000.0, 0, _UINT16_MAX - 1) if math.isfinite(volts) else _UINT16_MAX

    def _sys_status(self, s: VehicleState) -> mav.MAVLink_message:
        sensors = mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_SENSOR_BATTERY
        healthy = sensors & ~mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS if s.motor_fault else sensors
        st = self.stats
        errors = min(st.parse_errors + st.bad_signature + st.refused_unsigned, _UINT16_MAX)
        return self._mav.sys_status_encode(sensors, sensors, healthy, 0, self._millivolts(s.bus_voltage_v), -1, -1,
                                           0, errors, 0, 0, 0, 0)

    def status_text(self, text: str, critical: bool = False) -> bytes:
        """A STATUSTEXT of ``text`` (ASCII, cut at 50 characters), severity critical or info."""
        severity = mav.MAV_SEVERITY_CRITICAL if critical else mav.MAV_SEVERITY_INFO
        return self._emit(self._mav.statustext_encode(severity, text[:50].encode("ascii", "replace")))

    def _battery_status(self, s: VehicleState) -> mav.MAVLink_message:
        """Bus voltage in cell 0 (cells unknown), above 65.534 V the rest in cell 1, as common.xml asks."""
        cells = [_UINT16_MAX] * 10
        if math.isfinite(s.bus_voltage_v):
            millivolts = _clamp_int(s.bus_voltage_v * 1000.0, 0, 2 * (_UINT16_MAX - 1))
            cells[0] = min(millivolts, _UINT16_MAX - 1)
            if millivolts > _UINT16_MAX - 1:
                cells[1] = millivolts - (_UINT16_MAX - 1)
        return self._mav.battery_status_encode(0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_UNKNOWN,
                                               _INT16_MAX, cells, -1, -1, -1, -1)

    def _named_values(self, s: VehicleState) -> list[mav.MAVLink_message]:
        boot = self._boot_ms(s.t_s)
        return [self._mav.named_value_float_encode(boot, name.encode("ascii", "replace")[:10], _wire_f32(value))
                for name, value in s.formation_errors.items() if math.isfinite(value)]

    def _mission_current(self) -> mav.MAVLink_message:
        if not self._mission:
            state = mav.MISSION_STATE_NO_MISSION
        elif self._mission_complete:
            state = mav.MISSION_STATE_COMPLETE
        elif self.armed and self.mode is Mode.FORMATION:
            state = mav.MISSION_STATE_ACTIVE
        else:
            state = mav.MISSION_STATE_PAUSED
        return self._mav.mission_current_encode(self._mission_seq, len(self._mission), state)

    def _autopilot_version(self) -> mav.MAVLink_message:
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
        if self.config.is_leader:
            caps |= (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                     | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
        version = 0x00010000  # 0.1.0, FIRMWARE_VERSION_TYPE_DEV
        return self._mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                  self.config.system_id)

    # ------------------------------------------------------------------------------------------- commands

    def _ack(self, msg: mav.MAVLink_message, command: int, result: int) -> bytes:
        return self._emit(self._mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                       msg.get_srcComponent()))

    def _on_command_long(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return self._command(msg, msg.command, params, None)

    def _on_command_int(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        return self._command(msg, msg.command, params, msg.frame)

    def _command(self, msg: mav.MAVLink_message, command: int, p: tuple[float, ...], frame: int | None
                 ) -> list[bytes]:
        """Run one command; ``frame`` is COMMAND_INT's (None for COMMAND_LONG)."""
        extra: list[mav.MAVLink_message] = []
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm(p[0])
        elif command == mav.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(p[0], p[1])
        elif command in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION if command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES \
                else p[0]
            extra = self._requested(wanted)
            result = mav.MAV_RESULT_ACCEPTED if extra else mav.MAV_RESULT_DENIED
        elif command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(p[0], p[1])
        elif command == mav.MAV_CMD_DO_REPOSITION:
            result = self._reposition(p, frame)
        else:
            self.stats.unknown_commands += 1
            result = mav.MAV_RESULT_UNSUPPORTED
        return [self._ack(msg, command, result), *(self._emit(m) for m in extra)]

    def _arm(self, p1: float) -> int:
        if p1 not in (0.0, 1.0):
            return mav.MAV_RESULT_DENIED
        self.armed = p1 == 1.0
        self._actions.append(Arm(self.armed))
        return mav.MAV_RESULT_ACCEPTED

    def _set_mode(self, base_mode: float, custom_mode: float) -> int:
        if not (_finite(base_mode, custom_mode) and 0 <= base_mode <= 255 and int(base_mode) == base_mode):
            return mav.MAV_RESULT_DENIED
        if not int(base_mode) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED  # standard MAV_MODE values are not supported
        try:
            mode = Mode(int(custom_mode)) if custom_mode == int(custom_mode) else None
        except ValueError:
            mode = None
        if mode is None or (mode is Mode.GUIDED and not self.config.is_leader):
            return mav.MAV_RESULT_DENIED
        self._change_mode(mode)
        return mav.MAV_RESULT_ACCEPTED

    def _change_mode(self, mode: Mode) -> None:
        self.mode = mode
        self._actions.append(SetMode(mode))

    def _requested(self, msg_id: float) -> list[mav.MAVLink_message]:
        """The message(s) MAV_CMD_REQUEST_MESSAGE asks for, or [] if this vehicle cannot send it."""
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return [self._heartbeat()]
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return [self._autopilot_version()]
        if msg_id in self._streams and self._last_state is not None:
            if msg_id in self._position_streams and not self._pose_ok(self._last_state):
                return []
            return self._builders[int(msg_id)](self._last_state)
        return []

    def _set_interval(self, msg_id: float, interval_us: float) -> int:
        schedule = self._streams.get(int(msg_id)) if _finite(msg_id) and msg_id == int(msg_id) else None
        if schedule is None or not _finite(interval_us):
            return mav.MAV_RESULT_DENIED
        if interval_us == -1:
            schedule.set_period(None)
        elif interval_us == 0:
            schedule.set_period(schedule.default_period_s)
        elif 1000 <= interval_us <= 3600e6:  # 1 ms .. 1 h
            schedule.set_period(interval_us * 1e-6)
        else:
            return mav.MAV_RESULT_DENIED
        return mav.MAV_RESULT_ACCEPTED

    def _reposition(self, p: tuple[float, ...], frame: int | None) -> int:
        if not self.config.is_leader or not _finite(p[1]):
            return mav.MAV_RESULT_DENIED
        if frame is None:  # COMMAND_LONG: degrees
            lat, lon = p[4], p[5]
        elif frame in _GLOBAL_FRAMES:
            lat, lon = p[4] / _GLOBAL_SCALE, p[5] / _GLOBAL_SCALE
        else:
            return mav.MAV_RESULT_DENIED
        target = self._global_target(lat, lon)
        if target is None:
            return mav.MAV_RESULT_DENIED
        if int(p[1]) & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE and self.mode is not Mode.GUIDED:
            self._change_mode(Mode.GUIDED)
        if self.mode is not Mode.GUIDED:
            return mav.MAV_RESULT_DENIED
        self._actions.append(GuidedTarget(*target))
        return mav.MAV_RESULT_ACCEPTED

    def _global_target(self, lat: float, lon: float) -> tuple[float, float] | None:
        """World point of a geodetic target, or None if non-finite or beyond MAX_WAYPOINT_RANGE_M."""
        if not (_finite(lat, lon) and abs(lat) <= 90.0 and abs(lon) <= 180.0):
            return None
        x, y = geodetic_to_world(lat, lon, self.config.origin_lat_deg, self.config.origin_lon_deg)
        return (x, y) if max(abs(x), abs(y)) <= MAX_WAYPOINT_RANGE_M else None

    def _on_set_mode(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system):
            return []
        return [self._ack(msg, _SET_MODE_COMMAND_ID, self._set_mode(msg.base_mode, msg.custom_mode))]

    # ------------------------------------------------------------------------------------------- guided

    def _guided_ok(self) -> bool:
        ok = self.config.is_leader and self.mode is Mode.GUIDED
        if not ok:
            self.stats.guided_refused += 1
        return ok

    def _xy_unmasked(self, type_mask: int) -> bool:
        ok = not type_mask & (mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE)
        if not ok:
            self.stats.guided_refused += 1
        return ok

    def _on_position_target_local(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component) or not self._guided_ok():
            return []
        if not self._xy_unmasked(msg.type_mask):
            return []
        north, east = msg.x, msg.y
        if (msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED or not _finite(north, east)
                or max(abs(north), abs(east)) > MAX_WAYPOINT_RANGE_M):
            self.stats.guided_refused += 1
            return []
        self._actions.append(GuidedTarget(x_m=east, y_m=north))
        return []

    def _on_position_target_global(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component) or not self._guided_ok():
            return []
        if not self._xy_unmasked(msg.type_mask):
            return []
        target = self._global_target(msg.lat_int / _GLOBAL_SCALE, msg.lon_int / _GLOBAL_SCALE)
        if msg.coordinate_frame not in _GLOBAL_FRAMES or target is None:
            self.stats.guided_refused += 1
            return []
        self._actions.append(GuidedTarget(*target))
        return []

    # ------------------------------------------------------------------------------------------- parameters

    def _param_value(self, name: str) -> bytes:
        return self._emit(self._mav.param_value_encode(name.encode("ascii"), _f32(self.params.get(name)),
                                                       mav.MAV_PARAM_TYPE_REAL32, self.params.count,
                                                       self.params.index(name)))

    def _on_param_request_list(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        return [self._param_value(name) for name in self.params.names()]

    def _on_param_request_read(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        if msg.param_index >= 0:
            if msg.param_index >= self.params.count:
                self.stats.param_unknown += 1
                return []
            return [self._param_value(self.params.by_index(msg.param_index))]
        if msg.param_id not in self.params:
            self.stats.param_unknown += 1
            return []
        return [self._param_value(msg.param_id)]

    def _on_param_set(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        name = msg.param_id
        if name not in self.params:
            self.stats.param_unknown += 1
            text = f"PARAM_SET: unknown parameter {name}"[:50].encode("ascii", "replace")
            return [self._emit(self._mav.statustext_encode(mav.MAV_SEVERITY_WARNING, text))]
        spec = self.params.spec(name)
        value = msg.param_value
        if math.isfinite(value):
            value = _shortest_f32(value)
            for bound in (spec.minimum, spec.maximum):
                if _f32(value) == _f32(bound):
                    value = bound
        try:
            stored = self.params.set(name, value)
        except ParameterError:
            self.stats.param_refused += 1
        else:
            self._actions.append(ParamChanged(name, stored))
        return [self._param_value(name)]

    # ------------------------------------------------------------------------------------------- missions

    def _mission_ack(self, partner: tuple[int, int], result: int, mission_type: int = 0) -> bytes:
        return self._emit(self._mav.mission_ack_encode(partner[0], partner[1], result, mission_type))

    def _request_item(self, upload: _Upload) -> bytes:
        return self._emit(self._mav.mission_request_int_encode(upload.partner[0], upload.partner[1],
                                                               len(upload.items), mav.MAV_MISSION_TYPE_MISSION))

    @staticmethod
    def _source(msg: mav.MAVLink_message) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    def _store_mission(self, items: list[_Item], waypoints: list[tuple[float, float]],
                       partner: tuple[int, int]) -> None:
        self._mission, self._mission_partner = items, partner
        self._mission_seq, self._mission_complete = 0, False
        self._actions.append(MissionUploaded(tuple(waypoints)))

    def _on_mission_count(self, msg: mav.MAVLink_message, t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        partner = self._source(msg)
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION or not self.config.is_leader:
            return [self._mission_ack(partner, mav.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        if self._upload is not None and self._upload.partner != partner:
            return [self._mission_ack(partner, mav.MAV_MISSION_DENIED)]  # another station is uploading
        self._upload = None
        if msg.count > MAX_MISSION_ITEMS:
            self.stats.mission_errors += 1
            return [self._mission_ack(partner, mav.MAV_MISSION_NO_SPACE)]
        if msg.count == 0:
            self._store_mission([], [], partner)
            return [self._mission_ack(partner, mav.MAV_MISSION_ACCEPTED)]
        self._upload = _Upload(partner, msg.count, last_item_s=t_s, last_request_s=t_s)
        return [self._request_item(self._upload)]

    def _on_mission_item(self, msg: mav.MAVLink_message, t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        partner, upload = self._source(msg), self._upload
        if upload is None or upload.partner != partner:
            # A repeat of the last item of the upload just accepted: our ACK was lost, send it again.
            if upload is None and partner == self._mission_partner and msg.seq == len(self._mission) - 1:
                return [self._mission_ack(partner, mav.MAV_MISSION_ACCEPTED)]
            self.stats.ignored += 1
            return []
        expected = len(upload.items)
        if msg.seq == expected - 1:  # a repeat of the item just accepted: ask again for the next one
            upload.last_item_s = upload.last_request_s = t_s
            return [self._request_item(upload)]
        try:
            if msg.seq != expected:
                raise _ItemRefused(mav.MAV_MISSION_INVALID_SEQUENCE)
            item, waypoint = self._check_item(msg)
        except _ItemRefused as refused:
            self._upload = None
            self.stats.mission_errors += 1
            return [self._mission_ack(partner, refused.result)]
        upload.items.append(item)
        upload.waypoints.append(waypoint)
        upload.last_item_s = upload.last_request_s = t_s
        if len(upload.items) < upload.count:
            return [self._request_item(upload)]
        self._upload = None
        self._store_mission(upload.items, upload.waypoints, partner)
        return [self._mission_ack(partner, mav.MAV_MISSION_ACCEPTED)]

    def _check_item(self, msg: mav.MAVLink_message) -> tuple[_Item, tuple[float, float]]:
        """The stored item and its world waypoint (x east, y north) [m]; raises _ItemRefused(MAV_MISSION_*)."""
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION or msg.command != mav.MAV_CMD_NAV_WAYPOINT:
            raise _ItemRefused(mav.MAV_MISSION_UNSUPPORTED)
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        local = msg.frame == mav.MAV_FRAME_LOCAL_NED
        if not (local or msg.frame in _GLOBAL_FRAMES):
            raise _ItemRefused(mav.MAV_MISSION_UNSUPPORTED_FRAME)
        scale = _LOCAL_SCALE if local else _GLOBAL_SCALE
        x, y = (msg.x / scale, msg.y / scale) if is_int else (msg.x, msg.y)
        if not math.isfinite(x) or (is_int and msg.x == 0x7FFFFFFF):  # INT32_MAX: "current position"
            raise _ItemRefused(mav.MAV_MISSION_INVALID_PARAM5_X)
        if not math.isfinite(y) or (is_int and msg.y == 0x7FFFFFFF):
            raise _ItemRefused(mav.MAV_MISSION_INVALID_PARAM6_Y)
        if local:  # x north, y east [m]
            east, north = y, x
        else:  # x latitude, y longitude [deg]
            if abs(x) > 90.0:
                raise _ItemRefused(mav.MAV_MISSION_INVALID_PARAM5_X)
            if abs(y) > 180.0:
                raise _ItemRefused(mav.MAV_MISSION_INVALID_PARAM6_Y)
            east, north = geodetic_to_world(x, y, self.config.origin_lat_deg, self.config.origin_lon_deg)
        if abs(north) > MAX_WAYPOINT_RANGE_M:
            raise _ItemRefused(mav.MAV_MISSION_INVALID_PARAM5_X)
        if abs(east) > MAX_WAYPOINT_RANGE_M:
            raise _ItemRefused(mav.MAV_MISSION_INVALID_PARAM6_Y)
        z = msg.z if math.isfinite(msg.z) else 0.0
        item = _Item(msg.frame, msg.x if is_int else round(x * scale), msg.y if is_int else round(y * scale), z,
                     (msg.param1, msg.param2, msg.param3, msg.param4))
        return item, (east, north)

    def _on_mission_request_list(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        partner = self._source(msg)
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            return [self._emit(self._mav.mission_count_encode(partner[0], partner[1], 0, msg.mission_type))]
        return [self._emit(self._mav.mission_count_encode(partner[0], partner[1], len(self._mission),
                                                          mav.MAV_MISSION_TYPE_MISSION))]

    def _on_mission_request(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        partner = self._source(msg)
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self._mission):
            return [self._mission_ack(partner, mav.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)]
        item = self._mission[msg.seq]
        args = (partner[0], partner[1], msg.seq, item.frame, mav.MAV_CMD_NAV_WAYPOINT, int(msg.seq == 0), 1,
                *item.params)
        if msg.get_type() == "MISSION_REQUEST_INT":
            return [self._emit(self._mav.mission_item_int_encode(*args, item.x, item.y, item.z))]
        scale = _LOCAL_SCALE if item.frame == mav.MAV_FRAME_LOCAL_NED else _GLOBAL_SCALE
        return [self._emit(self._mav.mission_item_encode(*args, item.x / scale, item.y / scale, item.z))]

    def _on_mission_clear_all(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        partner = self._source(msg)
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            return [self._mission_ack(partner, mav.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        self._upload = None
        if self.config.is_leader:
            self._store_mission([], [], partner)
        return [self._mission_ack(partner, mav.MAV_MISSION_ACCEPTED)]

    def _on_mission_ack(self, msg: mav.MAVLink_message, _t_s: float) -> list[bytes]:
        """The end of a download (nothing to do), or the ground station cancelling its upload."""
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        if self._upload is not None and self._upload.partner == self._source(msg):
            self._upload = None
            self.stats.mission_errors += 1
        return []
