"""Scenarios: TOML parsed once, at the edge, into frozen typed objects.

Every key is declared with its type, unit and range; an unknown key, a
missing required key or a value out of range raises ``ScenarioError``
naming the key, its unit and its range, before anything runs. The parsed
``Scenario`` can be written back as a fully resolved TOML file
(``to_toml``) that reruns the same run.
"""

from __future__ import annotations

import difflib
import functools
import math
import numbers
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from firmware_py.barrier import DistanceBounds
from firmware_py.controllers import ControllerKind
from firmware_py.geometry import DriveGeometry, offset_point
from firmware_py.law import DscGains, FormationTarget, MotorNominal
from firmware_py.paths import CirclePath, LeaderPath, LemniscatePath, LinePath, WaypointPath
from plant.disturbance import DisturbanceBounds
from plant.model import RobotParams
from runtime.gain_design import LoopScales, resolve_gains


class ScenarioError(ValueError):
    """A scenario that cannot run; the message names the key, unit and range."""


@dataclass(frozen=True)
class _Key:
    unit: str
    low: float | None = None
    high: float | None = None
    kind: type = float
    choices: tuple[str, ...] = ()
    length: int = 0  # > 0: a list of that many floats (kind list: a non-empty list of such lists)


def _bounds_text(key: _Key) -> str:
    """``"[low, high] unit"``, or ``""`` when the key has no range."""
    if key.low is None and key.high is None:
        return ""
    low = "-inf" if key.low is None else key.low
    high = "inf" if key.high is None else key.high
    return f"[{low}, {high}] {key.unit}".strip()


def _finite(value: float) -> bool:
    """math.isfinite, also for an int beyond the float range (TOML integers have no bound)."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:20]}...({len(text)} characters)"


def _check(path: str, value: Any, key: _Key) -> Any:
    where = f"scenario key '{path}'"
    bounds = _bounds_text(key)
    rng = f" in range {bounds}" if bounds else (f" ({key.unit})" if key.unit else "")
    if key.choices:
        if value not in key.choices:
            raise ScenarioError(f"{where} must be one of {', '.join(key.choices)}; got {value!r}")
        return value
    if key.kind is list:
        if not (isinstance(value, list) and value):
            raise ScenarioError(f"{where} must be a non-empty list of [x, y] points ({key.unit}); got {value!r}")
        item = _Key(key.unit, key.low, key.high, length=key.length)
        return tuple(_check(f"{path}[{k}]", v, item) for k, v in enumerate(value))
    if key.length:
        if not (isinstance(value, list) and len(value) == key.length
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise ScenarioError(f"{where} must be a list of {key.length} numbers{rng}; got {value!r}")
        values = [float(v) if _finite(v) else math.inf for v in value]
        for v in values:
            if not math.isfinite(v) or (key.low is not None and v < key.low) or (
                    key.high is not None and v > key.high):
                raise ScenarioError(f"{where} entries must be finite numbers{rng}; got {value!r}")
        return tuple(values)
    if key.kind is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{where} must be true or false; got {value!r}")
        return value
    if key.kind is str:
        if not isinstance(value, str) or not value:
            raise ScenarioError(f"{where} must be a non-empty string{': ' + key.unit if key.unit else ''}; "
                                f"got {value!r}")
        return value
    what = "an integer" if key.kind is int else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
            key.kind is int and not isinstance(value, int)):
        raise ScenarioError(f"{where} must be {what}{rng}; got {value!r}")
    if not _finite(value) or (key.low is not None and value < key.low) or (
            key.high is not None and value > key.high):
        raise ScenarioError(f"{where} = {_short(value)} is out of range {bounds}" if bounds
                            else f"{where} must be a finite number{rng}; got {value!r}")
    return key.kind(value)


def _table(raw: dict[str, Any], section: str, spec: dict[str, _Key],
           defaults: dict[str, Any], sections: tuple[str, ...] = ()) -> dict[str, Any]:
    """Validate one TOML table against ``spec``; missing keys take ``defaults``.

    ``section`` is ``""`` for the top level, whose known ``sections`` (as
    written in TOML, ``"[geometry]"``) are listed with the keys when a key
    is unknown.
    """
    if not isinstance(raw, dict):
        raise ScenarioError(f"scenario key '{section}' must be a table")
    unknown = sorted(set(raw) - set(spec))
    if unknown:
        name = f"{section}.{unknown[0]}" if section else unknown[0]
        known = f"known keys: {', '.join(sorted(spec))}"
        if sections:
            known += f"; known sections: {', '.join(sections)}"
        close = difflib.get_close_matches(unknown[0], [*spec, *(s.strip("[]") for s in sections)], n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ScenarioError(f"unknown scenario key '{name}' ({known}){hint}")
    out: dict[str, Any] = {}
    for name, key in spec.items():
        path = f"{section}.{name}" if section else name
        if name in raw:
            out[name] = _check(path, raw[name], key)
        elif name in defaults:
            out[name] = defaults[name]
        else:
            raise ScenarioError(f"missing scenario key '{path}'" + (f" ({key.unit})" if key.unit else ""))
    return out


SEED_RANGE = (0, 2**32 - 1)
"""The seeds a scenario accepts (inclusive): key ``seed``, ``check_seed``."""

_TOP = {
    "name": _Key("", kind=str),
    "seed": _Key("", SEED_RANGE[0], SEED_RANGE[1], kind=int),
    "duration_s": _Key("s", 0.1, 3600.0),
    "control_rate_hz": _Key("Hz", 10.0, 5000.0),
    "exchange_rate_hz": _Key("Hz", 1.0, 5000.0),
    "controller": _Key("", choices=tuple(k.value for k in ControllerKind)),
    "bearing_frame": _Key("", choices=("world", "leader")),
}
_GEOMETRY = {
    "L_min_m": _Key("m", 0.01, 100.0),
    "L_max_m": _Key("m", 0.02, 100.0),
    "L_p_m": _Key("m", 0.01, 100.0),
    "connectivity_margin_m": _Key("m", 0.0, 10.0),
}
_ROBOT = {
    "wheel_radius_m": _Key("m", 0.005, 1.0),
    "half_axle_m": _Key("m", 0.01, 2.0),
    "offset_m": _Key("m", 0.005, 2.0),
    "mass_kg": _Key("kg", 0.1, 1000.0),
    "yaw_inertia_kg_m2": _Key("kg m^2", 1e-5, 1000.0),
    "com_offset_m": _Key("m", -1.0, 1.0),
    "wheel_inertia_kg_m2": _Key("kg m^2", 1e-7, 10.0),
    "viscous_friction_nms": _Key("N m s/rad", 1e-7, 10.0),
    "gear_ratio": _Key("", 1.0, 1000.0),
    "torque_constant_nm_a": _Key("N m/A", 1e-4, 10.0),
    "back_emf_v_s_rad": _Key("V s/rad", 1e-4, 10.0),
    "resistance_ohm": _Key("ohm", 1e-3, 100.0),
    "inductance_h": _Key("H", 1e-6, 1.0),
    "bus_voltage_v": _Key("V", 1.0, 60.0),
    "encoder_counts_per_motor_rev": _Key("counts", 4.0, 1e7),
    "current_resolution_a": _Key("A", 1e-3, 1.0),
    "current_noise_a": _Key("A", 0.0, 1.0),
}
_UNCERTAINTY = {"parameter_spread": _Key("fraction of nominal", 0.0, 0.9)}
_DISTURBANCE = {
    "torque_smooth_nm": _Key("N m", 0.0, 10.0),
    "torque_step_nm": _Key("N m", 0.0, 10.0),
    "voltage_smooth_v": _Key("V", 0.0, 10.0),
    "voltage_step_v": _Key("V", 0.0, 10.0),
    "steps": _Key("", 0, 100, kind=int),
    "max_frequency_hz": _Key("Hz", 0.06, 50.0),
}
GAIN_KEYS = {
    "k1": _Key("1/s", 1e-3, 100.0), "k2": _Key("1/s", 1e-3, 100.0),
    "k3": _Key("N m s/rad", 1e-4, 1e4), "k4": _Key("V/A", 1e-3, 1e4),
    "iota_alpha_s": _Key("s", 1e-4, 10.0), "iota_current_s": _Key("s", 1e-4, 10.0),
    "xi_w": _Key("", 0.0, 1e6), "xi_k": _Key("", 0.0, 1e6),
    "sigma_w": _Key("", 0.0, 100.0), "sigma_k": _Key("", 0.0, 100.0),
    "ls_damping": _Key("", 0.0, 1.0),
    "wheel_speed_limit_rad_s": _Key("rad/s", 0.1, 1000.0),
    "current_limit_a": _Key("A", 0.01, 1000.0),
    "k_pass": _Key("1/s", 0.0, 100.0),
    "fuzzy_speed_width_rad_s": _Key("rad/s", 0.01, 1000.0),
    "feedforward": _Key("", kind=bool),
}
_FIRMWARE = {
    "speed_filter_s": _Key("s", 0.0, 1.0),
    "neighbour_timeout_s": _Key("s", 0.001, 10.0),
}
_BASELINE = {
    "current_bandwidth_rad_s": _Key("rad/s", 1.0, 1e5),
    "speed_bandwidth_rad_s": _Key("rad/s", 0.1, 1e4),
    "lpsi_a1": _Key("1/s", 1e-3, 100.0),
    "lpsi_a2": _Key("1/s", 1e-3, 100.0),
}
_PATH_COMMON = {"speed_m_s": _Key("m/s", 0.0, 10.0), "ramp_s": _Key("s", 0.01, 600.0)}
# A path's points within 1000 km of the origin: far beyond the others, a waypoint's spline knots
# are no longer distinct in float64 (and a typo is likelier than a 1000 km course).
_POINT = _Key("m", -1e6, 1e6, length=2)
_PATHS: dict[str, tuple[dict[str, _Key], dict[str, Any]]] = {  # kind -> (its keys, their defaults)
    "circle": ({"centre_m": _POINT, "radius_m": _Key("m", 0.01, 1e4), **_PATH_COMMON,
                "start_angle_rad": _Key("rad", -10.0, 10.0), "counter_clockwise": _Key("", kind=bool)},
               {"start_angle_rad": 0.0, "counter_clockwise": True}),
    "line": ({"start_m": _POINT, "heading_rad": _Key("rad", -10.0, 10.0), **_PATH_COMMON}, {}),
    "waypoints": ({"start_m": _POINT, "waypoints_m": _Key("m", -1e6, 1e6, length=2, kind=list), **_PATH_COMMON,
                   "stop_s": _Key("s", 0.0, 600.0)}, {"stop_s": None}),
    "lemniscate": ({"centre_m": _POINT, "half_width_m": _Key("m", 0.05, 1e4), **_PATH_COMMON,
                    "rotation_rad": _Key("rad", -10.0, 10.0)}, {"rotation_rad": 0.0}),
}
_LEADER = {"initial_pose": _Key("[m, m, rad]", length=3)}
_MAVLINK = {
    "enabled": _Key("", kind=bool),
    "ground_port": _Key("UDP port on 127.0.0.1", 1024, 65535, kind=int),
    "heartbeat_hz": _Key("Hz", 0.1, 100.0),
    "position_hz": _Key("Hz", 0.1, 100.0),
    "status_hz": _Key("Hz", 0.1, 100.0),
    "origin_lat_deg": _Key("deg", -89.0, 89.0),
    "origin_lon_deg": _Key("deg", -180.0, 180.0),
    "origin_alt_m": _Key("m", -1000.0, 10000.0),
    "signing_key_hex": _Key("64 hex digits (32 bytes)", kind=str),
}
DRIVER_PROFILES = ("reference", "vesc")
"""The motor-driver protocols a scenario can put on its robots' buses (``[drivers] profile``)."""
_DRIVERS = {
    "profile": _Key("", choices=DRIVER_PROFILES),
    "vesc_pole_pairs": _Key("pole pairs", 1, 100, kind=int),
    "vesc_status_rate_hz": _Key("Hz", 1.0, 1000.0),
    "vesc_status_4_rate_hz": _Key("Hz", 1.0, 1000.0),
    "vesc_timeout_s": _Key("s", 0.001, 60.0),
    "vesc_max_duty": _Key("", 0.1, 1.0),
    "vesc_abs_current_max_a": _Key("A", 0.1, 1000.0),
}
_DRIVERS_DEFAULTS: dict[str, Any] = {
    "profile": "reference", "vesc_pole_pairs": 7, "vesc_status_rate_hz": 500.0, "vesc_status_4_rate_hz": 50.0,
    "vesc_timeout_s": 0.5, "vesc_max_duty": 0.95, "vesc_abs_current_max_a": 130.0,
}


@dataclass(frozen=True)
class DriverSettings:
    """The robots' motor drivers: which protocol (``profile``) and, for ``vesc``, the VESC's settings.

    ``reference``: the project's own driver frames (``protocols/robot.dbc``). ``vesc``: two VESCs per
    robot (``protocols/vesc.dbc``); ``vesc_pole_pairs`` of the motor (ERPM and tachometer scale),
    ``vesc_status_rate_hz`` the CAN status rate 1 (STATUS and STATUS_5), ``vesc_status_4_rate_hz`` rate 2
    (STATUS_4), ``vesc_timeout_s`` the command timeout (App Settings -> General), ``vesc_max_duty`` the
    duty limit (l_max_duty), ``vesc_abs_current_max_a`` the absolute current fault limit (l_abs_current_max).
    """

    profile: str = "reference"
    vesc_pole_pairs: int = 7
    vesc_status_rate_hz: float = 500.0
    vesc_status_4_rate_hz: float = 50.0
    vesc_timeout_s: float = 0.5
    vesc_max_duty: float = 0.95
    vesc_abs_current_max_a: float = 130.0

    def voltage_limit_v(self, bus_voltage_v: float) -> float:
        """The most voltage [V] these drivers apply from ``bus_voltage_v``: all of it (reference),
        or the duty limit's share (a VESC). The law saturates there and its gains are designed for it."""
        return bus_voltage_v * (self.vesc_max_duty if self.profile == "vesc" else 1.0)


_MAVLINK_DEFAULTS: dict[str, Any] = {
    "enabled": True, "ground_port": 14550, "heartbeat_hz": 1.0, "position_hz": 10.0, "status_hz": 1.0,
    "origin_lat_deg": 47.397742, "origin_lon_deg": 8.545594, "origin_alt_m": 488.0, "signing_key_hex": None,
}


@dataclass(frozen=True)
class MavlinkSettings:
    """Each robot a MAVLink vehicle (system id = robot index + 1) in the rig modes.

    ``ground_port``: where ground stations listen (``udpin``) on 127.0.0.1;
    telemetry rates are in simulated time; the geodetic origin is the world
    frame's (0, 0); ``signing_key`` (32 bytes) turns MAVLink 2 signing on.
    """

    enabled: bool
    ground_port: int
    heartbeat_hz: float
    position_hz: float
    status_hz: float
    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float
    signing_key: bytes | None
_FOLLOWER = {
    "parent": _Key("robot index", 0, 255, kind=int),
    "slot_m": _Key("m, formation frame", length=2),
    "initial_pose": _Key("[m, m, rad]", length=3),
}

_DEFAULT_GAINS = DscGains()
_SECTIONS = ("[geometry]", "[robot]", "[uncertainty]", "[disturbance]", "[gains]", "[firmware]",
             "[baseline]", "[leader_path]", "[leader]", "[mavlink]", "[drivers]", "[[followers]]", "[[faults]]")

FAULT_KINDS = ("can_loss", "can_corrupt", "can_delay", "neighbour_loss", "neighbour_delay", "partition",
               "crash", "driver_overcurrent")
"""What a ``[[faults]]`` entry may inject (README, "Faults in a scenario")."""
RIG_ONLY_FAULTS = frozenset({"crash"})
"""Fault kinds that need the rig's processes: an in-process run refuses them."""
RESTART_POLICIES = ("never", "on-failure")
_FAULT_COMMON = {
    "kind": _Key("", choices=FAULT_KINDS),
    "target": _Key("robot index (its bus for can_*); omitted: every robot", 0, 254, kind=int),
    "start_s": _Key("s", 0.0, 3600.0),
    "duration_s": _Key("s", 0.001, 3600.0),
}
_RATE = _Key("fraction of frames or states", 0.0, 1.0)
_FAULT_KEYS: dict[str, tuple[dict[str, _Key], dict[str, Any]]] = {  # kind -> (its own keys, their defaults)
    "can_loss": ({"rate": _RATE}, {}),
    "can_corrupt": ({"rate": _RATE}, {}),
    "can_delay": ({"delay_s": _Key("s", 0.0, 1.0), "jitter_s": _Key("s", 0.0, 1.0)}, {"jitter_s": 0.0}),
    "neighbour_loss": ({"rate": _RATE}, {}),
    "neighbour_delay": ({"delay_s": _Key("s", 0.0, 5.0)}, {}),
    "partition": ({}, {}),
    "crash": ({"restart": _Key("", choices=RESTART_POLICIES)}, {"restart": "on-failure"}),
    "driver_overcurrent": ({}, {}),
}
_FAULT_NEEDS_TARGET = frozenset({"partition", "crash", "driver_overcurrent"})


def check_seed(seed: object, what: str = "scenario key 'seed'") -> int:
    """``seed`` as an int, if it is an integer in ``SEED_RANGE``.

    ``what`` names the value in the message (the CLI passes ``"--seed"`` or
    ``"--start-seed"``).

    Raises
    ------
    ScenarioError
        Naming ``what`` and the range, for a non-integer or out-of-range seed.
    """
    low, high = SEED_RANGE
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not low <= int(seed) <= high:
        raise ScenarioError(f"{what} must be an integer in range [{low}, {high}]; got {seed!r}")
    return int(seed)


@dataclass(frozen=True)
class FollowerSpec:
    """Follower ``index`` (1..N): its formation parent, slot and initial pose.

    ``slot_m`` is the follower's offset point relative to the leader's, in
    the formation frame (x forward, y left).
    """

    index: int
    parent: int
    slot_m: tuple[float, float]
    initial_pose: tuple[float, float, float]


@dataclass(frozen=True)
class FaultSpec:
    """One ``[[faults]]`` entry: what is injected, where, from ``start_s`` for ``duration_s``.

    ``target`` is a robot index (for ``can_*`` its bus; for the neighbour
    faults the robot whose receive path loses or delays states), ``None``
    for every robot. ``rate`` is the fraction of frames or states hit
    (``can_loss``, ``can_corrupt``, ``neighbour_loss``); ``delay_s`` and
    ``jitter_s`` the delay [s] (``can_delay``: plus a uniform jitter in
    ``[0, jitter_s]``; ``neighbour_delay``); ``restart`` the supervision
    policy of a ``crash`` (``"on-failure"``: the launcher restarts the
    firmware after ``duration_s``).
    """

    index: int
    kind: str
    target: int | None
    start_s: float
    duration_s: float
    rate: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    restart: str = "never"

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def hits(self, robot: int) -> bool:
        """Whether this fault targets ``robot`` (or its bus)."""
        return self.target is None or self.target == robot

    def ticks(self, control_rate_hz: float) -> tuple[int, int]:
        """``[first, end)`` control ticks of the fault (``round(t * rate)``)."""
        return round(self.start_s * control_rate_hz), round(self.end_s * control_rate_hz)

    def describe(self) -> str:
        """One line: ``"can_loss 5 % on every bus, 10-20 s"``."""
        where = {"can": "bus", "neighbour": "robot"}.get(self.kind.split("_")[0], "robot")
        place = f"on every {where}" if self.target is None else f"on {where} {self.target}"
        what = {"can_loss": f" {self.rate:.3g}", "can_corrupt": f" {self.rate:.3g}",
                "neighbour_loss": f" {self.rate:.3g}",
                "can_delay": f" {self.delay_s * 1e3:g} ms + up to {self.jitter_s * 1e3:g} ms",
                "neighbour_delay": f" {self.delay_s * 1e3:g} ms",
                "crash": f", restart {self.restart}"}.get(self.kind, "")
        return f"{self.kind}{what} {place}, {self.start_s:g}-{self.end_s:g} s"


def _fault_table(raw: Any, index: int) -> FaultSpec:
    """One ``[[faults]]`` entry validated against the keys of its ``kind``."""
    section = f"faults[{index}]"
    if not isinstance(raw, dict):
        raise ScenarioError(f"scenario key '{section}' must be a table")
    kind = _check(f"{section}.kind", raw.get("kind"), _FAULT_COMMON["kind"])
    keys, defaults = _FAULT_KEYS[kind]
    values = _table(raw, section, {**_FAULT_COMMON, **keys}, {"target": None, **defaults})
    if kind in _FAULT_NEEDS_TARGET and values["target"] is None:
        raise ScenarioError(f"scenario key '{section}.target' (robot index) is required for kind = \"{kind}\"")
    return FaultSpec(index=index, **values)


def _fault_raw(f: FaultSpec) -> dict[str, Any]:
    """A ``[[faults]]`` entry as written back (only its kind's keys)."""
    raw: dict[str, Any] = {"kind": f.kind}
    if f.target is not None:
        raw["target"] = f.target
    raw.update(start_s=f.start_s, duration_s=f.duration_s)
    raw.update({name: getattr(f, name) for name in _FAULT_KEYS[f.kind][0]})
    return raw


@dataclass(frozen=True)
class Scenario:
    """A fully resolved, validated scenario. See ``runtime/scenarios/default.toml``."""

    name: str
    seed: int
    duration_s: float
    control_rate_hz: float
    exchange_rate_hz: float
    controller: ControllerKind
    bearing_frame: str
    bounds: DistanceBounds
    nominal: RobotParams
    offset_m: float
    encoder_counts_per_motor_rev: float
    current_resolution_a: float
    current_noise_a: float
    parameter_spread: float
    disturbance: DisturbanceBounds
    gains: DscGains
    speed_filter_s: float
    neighbour_timeout_s: float
    baseline: dict[str, float]
    path: LeaderPath
    leader_pose: tuple[float, float, float]
    followers: tuple[FollowerSpec, ...]
    mavlink: MavlinkSettings = MavlinkSettings(**{k: v for k, v in _MAVLINK_DEFAULTS.items()
                                                  if k != "signing_key_hex"}, signing_key=None)
    gains_given: frozenset[str] = field(default=frozenset(), compare=False)  # the [gains] keys the file set
    drivers: DriverSettings = DriverSettings()
    faults: tuple[FaultSpec, ...] = ()

    def faults_of(self, *kinds: str) -> tuple[FaultSpec, ...]:
        """The ``[[faults]]`` entries of these kinds, in file order."""
        return tuple(f for f in self.faults if f.kind in kinds)

    def gain_origins(self) -> dict[str, str]:
        """Where each gain came from: the scenario's ``[gains]``, or derived from the nominal robot."""
        given = {name: getattr(self.gains, name) for name in self.gains_given}
        return resolve_gains(_loop_scales(self.nominal, self.control_rate_hz, self.drivers), given)[1]

    # ----- derived quantities -----
    @property
    def robot_count(self) -> int:
        return 1 + len(self.followers)

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.control_rate_hz)

    @property
    def ticks(self) -> int:
        return round(self.duration_s * self.control_rate_hz)

    @property
    def exchange_every(self) -> int:
        """Neighbour exchange period in control ticks."""
        return round(self.control_rate_hz / self.exchange_rate_hz)

    @property
    def geometry(self) -> DriveGeometry:
        return DriveGeometry(self.nominal.wheel_radius_m, self.nominal.half_axle_m, self.offset_m)

    @property
    def motor_nominal(self) -> MotorNominal:
        p = self.nominal
        return MotorNominal(p.gear_ratio, p.torque_constant_nm_a[0], p.back_emf_v_s_rad[0],
                            p.resistance_ohm[0], p.inductance_h[0], p.bus_voltage_v)

    @property
    def counts_per_wheel_rev(self) -> float:
        return self.encoder_counts_per_motor_rev * self.nominal.gear_ratio

    @property
    def formation_heading_rad(self) -> float:
        """Heading of the formation frame at the start: the leader path's tangent."""
        return self.path.sample(0.0).heading_rad

    def initial_poses(self) -> list[tuple[float, float, float]]:
        return [self.leader_pose] + [f.initial_pose for f in self.followers]

    def slot(self, index: int) -> tuple[float, float]:
        return (0.0, 0.0) if index == 0 else self.followers[index - 1].slot_m

    def target(self, index: int) -> FormationTarget:
        """Formation edge of follower ``index`` to its parent (formation frame)."""
        spec = self.followers[index - 1]
        (px, py), (sx, sy) = self.slot(spec.parent), spec.slot_m
        return FormationTarget(spec.parent, math.hypot(px - sx, py - sy), math.atan2(py - sy, px - sx))

    def initial_points(self) -> list[tuple[float, float]]:
        return [offset_point(x, y, th, self.offset_m) for x, y, th in self.initial_poses()]

    def to_toml(self) -> str:
        """The fully resolved scenario as TOML (every key explicit)."""
        return tomli_w.dumps(_as_raw(self))

    def with_overrides(self, **changes: Any) -> Scenario:
        """A copy with fields replaced (e.g. ``seed``, ``controller``), validated again.

        ``seed`` must be in ``SEED_RANGE``; ``duration_s`` and the rates in
        their scenario-key ranges; ``controller`` a ``ControllerKind`` or
        its name; ``driver_profile`` (``--drivers``) one of ``DRIVER_PROFILES``.

        Raises
        ------
        ScenarioError
            Naming the key (and, for the seed, ``--seed``) and its range.
        """
        if "seed" in changes:
            changes["seed"] = check_seed(changes["seed"], "seed (--seed, scenario key 'seed')")
        for name in ("duration_s", "control_rate_hz", "exchange_rate_hz", "bearing_frame"):
            if name in changes:
                changes[name] = _check(name, changes[name], _TOP[name])
        if "controller" in changes and not isinstance(changes["controller"], ControllerKind):
            changes["controller"] = ControllerKind(_check("controller", changes["controller"],
                                                          _TOP["controller"]))
        if "driver_profile" in changes:
            profile = _check("drivers.profile", changes.pop("driver_profile"), _DRIVERS["profile"])
            changes["drivers"] = replace(changes.get("drivers", self.drivers), profile=profile)
        if "drivers" in changes and "gains" not in changes:
            # The gains the file did not set are designed for the voltage the drivers apply.
            given = {name: getattr(self.gains, name) for name in self.gains_given}
            try:
                changes["gains"] = resolve_gains(_loop_scales(self.nominal, self.control_rate_hz,
                                                              changes["drivers"]), given)[0]
                _check_designed_gains(changes["gains"], given)
            except ValueError as exc:
                raise ScenarioError(str(exc)) from exc
        scenario = replace(self, **changes)
        _check_consistency(scenario)
        return scenario


def _as_raw(s: Scenario) -> dict[str, Any]:
    p = s.nominal
    g = {name: getattr(s.gains, name) for name in GAIN_KEYS}
    return {
        "name": s.name, "seed": s.seed, "duration_s": s.duration_s,
        "control_rate_hz": s.control_rate_hz, "exchange_rate_hz": s.exchange_rate_hz,
        "controller": s.controller.value, "bearing_frame": s.bearing_frame,
        "geometry": {"L_min_m": s.bounds.l_min_m, "L_max_m": s.bounds.l_max_m,
                     "L_p_m": s.bounds.l_p_m, "connectivity_margin_m": s.bounds.connectivity_margin_m},
        "robot": {
            "wheel_radius_m": p.wheel_radius_m, "half_axle_m": p.half_axle_m, "offset_m": s.offset_m,
            "mass_kg": p.mass_kg, "yaw_inertia_kg_m2": p.yaw_inertia_kg_m2,
            "com_offset_m": p.com_offset_m, "wheel_inertia_kg_m2": p.wheel_inertia_kg_m2,
            "viscous_friction_nms": p.viscous_friction_nms, "gear_ratio": p.gear_ratio,
            "torque_constant_nm_a": p.torque_constant_nm_a[0], "back_emf_v_s_rad": p.back_emf_v_s_rad[0],
            "resistance_ohm": p.resistance_ohm[0], "inductance_h": p.inductance_h[0],
            "bus_voltage_v": p.bus_voltage_v,
            "encoder_counts_per_motor_rev": s.encoder_counts_per_motor_rev,
            "current_resolution_a": s.current_resolution_a, "current_noise_a": s.current_noise_a,
        },
        "uncertainty": {"parameter_spread": s.parameter_spread},
        "disturbance": {f.name: getattr(s.disturbance, f.name) for f in fields(DisturbanceBounds)},
        "gains": g,
        "firmware": {"speed_filter_s": s.speed_filter_s, "neighbour_timeout_s": s.neighbour_timeout_s},
        "baseline": dict(s.baseline),
        "leader_path": _path_raw(s.path),
        "leader": {"initial_pose": list(s.leader_pose)},
        "mavlink": {**{f.name: getattr(s.mavlink, f.name) for f in fields(MavlinkSettings) if f.name != "signing_key"},
                    **({"signing_key_hex": s.mavlink.signing_key.hex()} if s.mavlink.signing_key else {})},
        "drivers": {f.name: getattr(s.drivers, f.name) for f in fields(DriverSettings)},
        "followers": [{"parent": f.parent, "slot_m": list(f.slot_m), "initial_pose": list(f.initial_pose)}
                      for f in s.followers],
        **({"faults": [_fault_raw(f) for f in s.faults]} if s.faults else {}),
    }


@functools.cache
def _current_sense_limit_a() -> float:
    """What the reference protocol's feedback frame carries (the DBC, read once per process)."""
    from protocols.can_codec import RobotCanCodec

    return RobotCanCodec.load_file().current_sense_limit_a


def _loop_scales(nominal: RobotParams, control_rate_hz: float, drivers: DriverSettings) -> LoopScales:
    """The scales the gains are designed from: the nominal robot with the voltage its drivers apply."""
    usable = replace(nominal, bus_voltage_v=drivers.voltage_limit_v(nominal.bus_voltage_v))
    return LoopScales.of(usable, control_rate_hz, _current_sense_limit_a())


def _path_table(raw: Any) -> dict[str, Any]:
    """``[leader_path]`` validated against the keys of its ``kind`` (default ``circle``)."""
    if not isinstance(raw, dict):
        raise ScenarioError("scenario key 'leader_path' must be a table")
    kind_key = _Key("", choices=tuple(_PATHS))
    kind = _check("leader_path.kind", raw.get("kind", "circle"), kind_key)
    keys, defaults = _PATHS[kind]
    return _table(raw, "leader_path", {"kind": kind_key, **keys}, {"kind": "circle", **defaults})


def _build_path(p: dict[str, Any]) -> LeaderPath:
    """The path object of a validated ``[leader_path]`` (raises ValueError as the path classes do)."""
    kind, speed, ramp = p["kind"], p["speed_m_s"], p["ramp_s"]
    if kind == "circle":
        return CirclePath(p["centre_m"][0], p["centre_m"][1], p["radius_m"], speed, ramp, p["start_angle_rad"],
                          p["counter_clockwise"])
    if kind == "line":
        return LinePath(p["start_m"][0], p["start_m"][1], p["heading_rad"], speed, ramp)
    if kind == "lemniscate":
        return LemniscatePath(p["centre_m"][0], p["centre_m"][1], p["half_width_m"], speed, ramp, p["rotation_rad"])
    if speed <= 0.0:
        raise ValueError("scenario key 'leader_path.speed_m_s' must be > 0 m/s for waypoints")
    return WaypointPath(p["start_m"], p["waypoints_m"], speed, 0.0, ramp, stop_s=p["stop_s"])


def _path_raw(path: LeaderPath) -> dict[str, Any]:
    """``[leader_path]`` as written back (``_build_path`` of it is an equal path)."""
    common = {"speed_m_s": path.speed_m_s, "ramp_s": path.ramp_s}
    if isinstance(path, CirclePath):
        return {"kind": "circle", "centre_m": [path.centre_x_m, path.centre_y_m], "radius_m": path.radius_m,
                **common, "start_angle_rad": path.start_angle_rad, "counter_clockwise": path.counter_clockwise}
    if isinstance(path, LinePath):
        return {"kind": "line", "start_m": [path.start_x_m, path.start_y_m], "heading_rad": path.heading_rad,
                **common}
    if isinstance(path, LemniscatePath):
        return {"kind": "lemniscate", "centre_m": [path.centre_x_m, path.centre_y_m],
                "half_width_m": path.half_width_m, **common, "rotation_rad": path.rotation_rad}
    return {"kind": "waypoints", "start_m": list(path.start), "waypoints_m": [list(w) for w in path.waypoints],
            **common, **({} if path.stop_s is None else {"stop_s": path.stop_s})}


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate a scenario from TOML text.

    Raises
    ------
    ScenarioError
        On a TOML syntax error, unknown or missing key, wrong type, value
        out of range, or an inconsistent formation (parent cycle, edge that
        does not start connected, desired distance outside the bounds).
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from exc
    except (RecursionError, ValueError) as exc:  # tomllib: arrays nested too deep, an int of > 4300 digits
        raise ScenarioError(f"{source}: not a TOML file this loader can read ({type(exc).__name__}: "
                            f"{str(exc)[:200]})") from exc
    sections = {s.strip("[]") for s in _SECTIONS}
    top = _table({k: v for k, v in raw.items() if k not in sections}, "", _TOP,
                 {"exchange_rate_hz": 50.0, "controller": "fuzzy_dsc", "bearing_frame": "world"}, _SECTIONS)
    geo = _table(raw.get("geometry", {}), "geometry", _GEOMETRY, {"connectivity_margin_m": 0.1})
    rob = _table(raw.get("robot", {}), "robot", _ROBOT, {})
    unc = _table(raw.get("uncertainty", {}), "uncertainty", _UNCERTAINTY, {"parameter_spread": 0.3})
    dist = _table(raw.get("disturbance", {}), "disturbance", _DISTURBANCE,
                  {f.name: getattr(DisturbanceBounds(), f.name) for f in fields(DisturbanceBounds)})
    gains = _table(raw.get("gains", {}), "gains", GAIN_KEYS,
                   {name: getattr(_DEFAULT_GAINS, name) for name in GAIN_KEYS})
    fw = _table(raw.get("firmware", {}), "firmware", _FIRMWARE,
                {"speed_filter_s": 0.002, "neighbour_timeout_s": 0.5})
    base = _table(raw.get("baseline", {}), "baseline", _BASELINE,
                  {"current_bandwidth_rad_s": 400.0, "speed_bandwidth_rad_s": 30.0,
                   "lpsi_a1": 1.0, "lpsi_a2": 1.0})
    path_raw = _path_table(raw.get("leader_path", {}))
    leader = _table(raw.get("leader", {}), "leader", _LEADER, {"initial_pose": None})
    mav = _table(raw.get("mavlink", {}), "mavlink", _MAVLINK, _MAVLINK_DEFAULTS)
    drivers = DriverSettings(**_table(raw.get("drivers", {}), "drivers", _DRIVERS, _DRIVERS_DEFAULTS))
    key_hex = mav.pop("signing_key_hex")
    try:
        signing_key = bytes.fromhex(key_hex) if key_hex is not None else None
    except ValueError:
        signing_key = b""
    if signing_key is not None and len(signing_key) != 32:
        raise ScenarioError("scenario key 'mavlink.signing_key_hex' must be 64 hex digits (32 bytes)")
    followers_raw = raw.get("followers")
    if not isinstance(followers_raw, list) or not followers_raw:
        raise ScenarioError("scenario needs at least one [[followers]] table")
    followers = tuple(
        FollowerSpec(index=i, **_table(f, f"followers[{i - 1}]", _FOLLOWER, {}))
        for i, f in enumerate(followers_raw, start=1)
    )
    faults_raw = raw.get("faults", [])
    if not isinstance(faults_raw, list):
        raise ScenarioError("scenario key 'faults' must be a list of [[faults]] tables")
    faults = tuple(_fault_table(f, i) for i, f in enumerate(faults_raw))
    if not geo["L_min_m"] < geo["L_p_m"] < geo["L_max_m"]:
        raise ScenarioError("scenario keys must satisfy geometry.L_min_m < geometry.L_p_m < "
                            f"geometry.L_max_m [m]; got L_min_m = {geo['L_min_m']}, L_p_m = "
                            f"{geo['L_p_m']}, L_max_m = {geo['L_max_m']}")
    if not 2.0 * geo["connectivity_margin_m"] < geo["L_max_m"] - geo["L_min_m"]:
        raise ScenarioError("scenario key 'geometry.connectivity_margin_m' must be below "
                            "(geometry.L_max_m - geometry.L_min_m) / 2 = "
                            f"{(geo['L_max_m'] - geo['L_min_m']) / 2:g} m; got {geo['connectivity_margin_m']}")
    try:
        bounds = DistanceBounds(geo["L_min_m"], geo["L_max_m"], geo["L_p_m"], geo["connectivity_margin_m"])
        path = _build_path(path_raw)
        nominal = RobotParams(
            wheel_radius_m=rob["wheel_radius_m"], half_axle_m=rob["half_axle_m"], mass_kg=rob["mass_kg"],
            yaw_inertia_kg_m2=rob["yaw_inertia_kg_m2"], com_offset_m=rob["com_offset_m"],
            wheel_inertia_kg_m2=rob["wheel_inertia_kg_m2"],
            viscous_friction_nms=rob["viscous_friction_nms"], gear_ratio=rob["gear_ratio"],
            torque_constant_nm_a=(rob["torque_constant_nm_a"],) * 2,
            back_emf_v_s_rad=(rob["back_emf_v_s_rad"],) * 2,
            resistance_ohm=(rob["resistance_ohm"],) * 2, inductance_h=(rob["inductance_h"],) * 2,
            bus_voltage_v=rob["bus_voltage_v"],
        )
        given = {name: gains[name] for name in raw.get("gains", {})}  # the rest: designed for this robot
        dgains = resolve_gains(_loop_scales(nominal, top["control_rate_hz"], drivers), given)[0]
        _check_designed_gains(dgains, given)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    leader_pose = leader["initial_pose"]
    if leader_pose is None:  # on the path's start, heading along it
        start = path.sample(0.0)
        th = start.heading_rad
        leader_pose = (start.hx_m - rob["offset_m"] * math.cos(th),
                       start.hy_m - rob["offset_m"] * math.sin(th), th)
    scenario = Scenario(
        name=top["name"], seed=top["seed"], duration_s=top["duration_s"],
        control_rate_hz=top["control_rate_hz"], exchange_rate_hz=top["exchange_rate_hz"],
        controller=ControllerKind(top["controller"]), bearing_frame=top["bearing_frame"],
        bounds=bounds, nominal=nominal, offset_m=rob["offset_m"],
        encoder_counts_per_motor_rev=rob["encoder_counts_per_motor_rev"],
        current_resolution_a=rob["current_resolution_a"], current_noise_a=rob["current_noise_a"],
        parameter_spread=unc["parameter_spread"], disturbance=DisturbanceBounds(**dist),
        gains=dgains, speed_filter_s=fw["speed_filter_s"],
        neighbour_timeout_s=fw["neighbour_timeout_s"], baseline=base, path=path,
        leader_pose=tuple(leader_pose), followers=followers,
        mavlink=MavlinkSettings(**mav, signing_key=signing_key), gains_given=frozenset(given), faults=faults,
        drivers=drivers,
    )
    _check_consistency(scenario)
    return scenario


def _check_designed_gains(gains: DscGains, given: dict[str, Any]) -> None:
    """A gain designed from the robot's constants must lie in its key's range, as a given one
    does: otherwise the run's own scenario.toml (every key explicit) would not load again."""
    for name, key in GAIN_KEYS.items():
        value = getattr(gains, name)
        low = -math.inf if key.low is None else key.low
        high = math.inf if key.high is None else key.high
        if name in given or key.kind is bool or low <= value <= high:
            continue
        raise ScenarioError(f"scenario key 'gains.{name}', designed from the [robot] constants, would be "
                            f"{value:.4g} {key.unit}, out of range {_bounds_text(key)}: check those constants, "
                            f"or set 'gains.{name}'")


def _check_consistency(s: Scenario) -> None:
    ratio = s.control_rate_hz / s.exchange_rate_hz
    if s.exchange_rate_hz > s.control_rate_hz or abs(ratio - round(ratio)) > 1e-9:
        raise ScenarioError("scenario key 'exchange_rate_hz' must divide 'control_rate_hz' "
                            f"(an exchange every whole number of ticks); got {s.exchange_rate_hz} Hz "
                            f"for {s.control_rate_hz} Hz")
    if abs(1e9 / s.control_rate_hz - s.period_ns) > 1e-6:
        raise ScenarioError("scenario key 'control_rate_hz' must give a whole number of ns per tick")
    d = s.drivers
    vesc_rates = (("vesc_status_rate_hz", d.vesc_status_rate_hz), ("vesc_status_4_rate_hz", d.vesc_status_4_rate_hz))
    for key, rate in vesc_rates if d.profile == "vesc" else ():
        ratio = s.control_rate_hz / rate
        if rate > s.control_rate_hz or abs(ratio - round(ratio)) > 1e-9:
            raise ScenarioError(f"scenario key 'drivers.{key}' must divide 'control_rate_hz' (status frames go out "
                                f"on plant ticks); got {rate} Hz for {s.control_rate_hz} Hz")
    if s.robot_count > 255:
        raise ScenarioError("at most 254 followers")
    for fault in s.faults:
        if fault.target is not None and fault.target >= s.robot_count:
            raise ScenarioError(f"scenario key 'faults[{fault.index}].target' = {fault.target} names no robot "
                                f"(range [0, {s.robot_count - 1}])")
    for f in s.followers:
        # Parents must form a tree rooted at the leader.
        seen, node = {f.index}, f.parent
        while node != 0:
            if node > len(s.followers):
                raise ScenarioError(f"scenario key 'followers[{f.index - 1}].parent' = {f.parent} "
                                    f"names no robot (range [0, {len(s.followers)}])")
            if node in seen:
                raise ScenarioError(f"scenario key 'followers[{f.index - 1}].parent': parents form a "
                                    "cycle; they must form a tree rooted at the leader (0)")
            seen.add(node)
            node = s.followers[node - 1].parent
        target = s.target(f.index)
        if not s.bounds.l_min_m < target.l_d_m < s.bounds.l_max_m:
            raise ScenarioError(f"follower {f.index}: desired distance {target.l_d_m:.3f} m to its "
                                f"parent is outside (L_min, L_max) = ({s.bounds.l_min_m}, "
                                f"{s.bounds.l_max_m}) m (Assumption 2.3)")
    # Objectives are judged on the offset points h (hil.metrics): no pair may start in collision.
    points = s.initial_points()
    for j in range(1, s.robot_count):
        for i in range(j):
            l0 = math.dist(points[i], points[j])
            if l0 <= s.bounds.l_min_m:
                raise ScenarioError(f"{_robot_name(j)} and {_robot_name(i)} start {l0:.2f} m apart "
                                    f"(offset points h), at or below geometry.L_min_m = "
                                    f"{s.bounds.l_min_m} m; move an initial_pose")
    for f in s.followers:
        l0 = math.dist(points[f.index], points[f.parent])
        if not l0 < s.bounds.l_max_m:
            raise ScenarioError(f"follower {f.index}: starts {l0:.3f} m from its parent, outside "
                                f"(L_min, L_max) = ({s.bounds.l_min_m}, {s.bounds.l_max_m}) m; a "
                                "formation edge must start connected")
    _check_slots(s, points)


def _check_slots(s: Scenario, points: list[tuple[float, float]]) -> None:
    """Refuse a formation that contradicts its own constraints: its objectives could not all be met.

    Every pair that starts connected must stay connected (i), so its slots must lie inside the
    bounds with the margin; a pair that starts out of range is held beyond L_min by a collision
    term that acts below L_p, so slots at or below L_p would fight it; no two slots within L_min.
    """
    b = s.bounds
    low, high = b.l_min_m + b.connectivity_margin_m, b.l_max_m - b.connectivity_margin_m
    for j in range(1, s.robot_count):
        for i in range(j):
            slots = math.dist(s.slot(i), s.slot(j))
            l0 = math.dist(points[i], points[j])
            pair = f"{_robot_name(j)} and {_robot_name(i)}"
            if slots <= b.l_min_m:
                raise ScenarioError(f"{pair}: their slots are {slots:.3f} m apart, at or below geometry.L_min_m = "
                                    f"{b.l_min_m} m (the formation itself would collide); move a slot_m")
            if l0 < b.l_max_m and not low < slots < high:
                raise ScenarioError(f"{pair} start connected ({l0:.3f} m apart) but their slots are {slots:.3f} m "
                                    f"apart, outside (L_min + margin, L_max - margin) = ({low:g}, {high:g}) m, "
                                    "so the formation would break (i); move a slot_m or an initial_pose")
            if l0 >= b.l_max_m and slots <= b.l_p_m:
                raise ScenarioError(f"{pair} start out of range ({l0:.3f} m apart) but their slots are {slots:.3f} m "
                                    f"apart, at or below geometry.L_p_m = {b.l_p_m} m, where their collision term "
                                    "pushes them apart; move a slot_m or an initial_pose")


def speed_warnings(s: Scenario, step_s: float = 0.05) -> list[str]:
    """Followers whose slot moves faster than their wheels can go along the leader path.

    A slot's point is the leader's reference plus the slot turned into the formation frame (fixed
    in world mode, the path's heading in leader mode). A robot following that point at its speed
    ``v`` with heading rate ``w`` needs wheel speeds ``(v +- R w) / r``; the first time one exceeds
    ``gains.wheel_speed_limit_rad_s`` is named, per follower. Warnings, not errors: the formation
    may still settle where the path is slower.
    """
    r, half_axle = s.nominal.wheel_radius_m, s.nominal.half_axle_m
    limit = s.gains.wheel_speed_limit_rad_s
    steps = max(3, min(int(s.duration_s / step_s), 5000) + 1)  # bounded work for a long run
    times = [k * s.duration_s / (steps - 1) for k in range(steps)]
    frames = [(s.path.sample(t), s.formation_heading_rad) for t in times]
    warnings: list[str] = []
    for f in s.followers:
        track = []
        for sample, world_heading in frames:
            psi = sample.heading_rad if s.bearing_frame == "leader" else world_heading
            sx, sy = f.slot_m
            track.append((sample.hx_m + math.cos(psi) * sx - math.sin(psi) * sy,
                          sample.hy_m + math.sin(psi) * sx + math.cos(psi) * sy))
        for k in range(1, steps - 1):
            dt = times[k + 1] - times[k - 1]
            (x0, y0), (x1, y1), (x2, y2) = track[k - 1], track[k], track[k + 1]
            v = math.hypot(x2 - x0, y2 - y0) / dt
            turn = math.remainder(math.atan2(y2 - y1, x2 - x1) - math.atan2(y1 - y0, x1 - x0), math.tau)
            # Where the slot all but stands (a stop), its direction is noise, and turning in place slowly is cheap.
            w = turn / (0.5 * dt) if v > 0.05 * s.path.speed_m_s else 0.0
            wheel = (v + half_axle * abs(w)) / r
            if wheel > limit:
                warnings.append(f"follower {f.index} needs {wheel:.2f} rad/s at a wheel (slot speed {v:.2f} m/s) at "
                                f"t = {times[k]:.1f} s near ({x1:.2f}, {y1:.2f}) m, above gains.wheel_speed_limit_rad_s"
                                f" = {limit:g} rad/s: it will fall behind there")
                break
    return warnings


def _robot_name(index: int) -> str:
    """How messages name robot ``index``: ``"the leader (robot 0)"``, ``"followers[2] (robot 3)"``."""
    return "the leader (robot 0)" if index == 0 else f"followers[{index - 1}] (robot {index})"


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load a scenario file, or the embedded default when ``path`` is None.

    Raises
    ------
    ScenarioError
        If the file cannot be read or is not UTF-8 text, or as ``parse_scenario``.
    """
    if path is None:
        text = resources.files("runtime").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
        return parse_scenario(text, "default scenario")
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario file {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"cannot read scenario file {path}: not UTF-8 text "
                            f"(byte {exc.start} is 0x{exc.object[exc.start]:02x})") from exc
    return parse_scenario(text, str(path))
