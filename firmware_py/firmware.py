"""One robot's firmware, without its I/O: estimator, neighbour table and controller.

``FirmwareCore.step`` is the run loop's body (house style 10): take the
latest feedback and neighbour states, call the pure maths, replace
non-finite outputs by zero, return the voltages and the state to publish.
The in-process runner and the firmware process call exactly this.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

from firmware_py.barrier import DistanceBounds
from firmware_py.baselines import DesaiFollower, PiGains, PointTrackingLeader
from firmware_py.controllers import (
    ControlInputs,
    Controller,
    ControllerKind,
    DscFollower,
    DscLeader,
    OwnState,
    classify_pairs,
    own_state,
)
from firmware_py.estimator import TachometerOdometry, WheelOdometry
from firmware_py.geometry import DriveGeometry
from firmware_py.law import DscGains, EdgeKind, FormationTarget, MotorNominal, PointState
from firmware_py.paths import LeaderPath, PathSample, WaypointPath
from protocols.neighbour import NeighbourState, NeighbourStatus

MISSION_SPEED_M_S = 0.2  # the leader's cruise speed along a mission


_VOLTAGE_PAIR = struct.Struct("<dd")


@dataclass(frozen=True, slots=True)
class FirmwareConfig:
    """Everything one robot's firmware is configured with (never the plant's truth).

    ``target`` is ``None`` for the leader, which has ``path`` instead.
    ``bearing_frame`` is ``"world"`` (the paper: constant world-frame
    bearings, formation heading ``formation_heading_rad``) or ``"leader"``
    (bearings relative to the leader path's heading, passed down the tree).
    ``neighbour_timeout_s``: a neighbour state older than this is lost.
    ``wheel_sensing``: ``"encoder"`` (counts; speeds from their differences) or
    ``"tachometer"`` (a VESC's tachometer steps and measured speeds, see
    ``firmware_py.estimator.TachometerOdometry``).
    """

    robot_id: int
    peer_ids: tuple[int, ...]
    controller: ControllerKind
    geometry: DriveGeometry
    motor: MotorNominal
    gains: DscGains
    pi_gains: PiGains
    bounds: DistanceBounds
    counts_per_wheel_rev: float
    speed_filter_s: float
    initial_pose: tuple[float, float, float]
    period_ns: int
    target: FormationTarget | None
    path: LeaderPath | None
    bearing_frame: str = "world"
    formation_heading_rad: float = 0.0
    neighbour_timeout_s: float = 0.5
    initial_counts: tuple[int, int] | None = None  # encoder counts at initial_pose (a restart from a checkpoint)
    wheel_sensing: str = "encoder"

    @property
    def period_s(self) -> float:
        return self.period_ns * 1e-9

    def tick_time_s(self, tick: int) -> float:
        """Sample time of ``tick`` [s]. Every runner (lockstep, real time, in-process) takes
        it from here: ``tick * period_s`` differs from it in the last bit on a quarter of
        the ticks, which was enough to part the modes' ground truths after thousands of ticks."""
        return tick * self.period_ns * 1e-9

    @property
    def is_leader(self) -> bool:
        return self.target is None


class WheelFeedbackSample(NamedTuple):
    """Decoded driver feedback of one tick: wrapping int32 counts and currents [A]; wheel speeds
    [rad/s] where the drivers measure them (a VESC's ERPM), else 0 (not used)."""

    counts_right: int
    counts_left: int
    current_right_a: float
    current_left_a: float
    speed_right_rad_s: float = 0.0
    speed_left_rad_s: float = 0.0


class FirmwareOutput(NamedTuple):
    """What one tick produces: wheel voltages [V] and whether each hit the bus limit."""

    right_v: float
    left_v: float
    right_saturated: bool
    left_saturated: bool


class FirmwareCore:
    """A robot's firmware logic, fed one tick at a time.

    The controller is built on the first ``step``, when the neighbour
    states of the start are known (the pair weights (6) depend on the
    distances at ``t = 0``). From then on ``partner_ids`` names the robots
    whose states it always needs (its parent and the pairs that started
    connected); any other robot matters only when it comes near.
    """

    def __init__(self, config: FirmwareConfig) -> None:
        self.config = config
        odometry = TachometerOdometry if config.wheel_sensing == "tachometer" else WheelOdometry
        self._odometry: WheelOdometry = odometry(config.geometry, config.counts_per_wheel_rev,
                                                 config.initial_pose, config.speed_filter_s, config.initial_counts)
        self._controller: Controller | None = None
        self._own = own_state(self._odometry.estimate, config.geometry)
        self._tick = 0
        self._frame = self._initial_frame()
        self._parent_lost = False
        self.lost_neighbours: tuple[int, ...] = ()  # partners without a fresh state
        self.partner_ids: frozenset[int] = frozenset()
        self.non_finite_outputs = 0
        self._outputs = hashlib.blake2b(digest_size=16)  # see output_digest
        self.armed = True
        self.hold = False
        # The leader's reference: its configured path, replaced by a mission or a guided target.
        self._reference: Callable[[float], PathSample] | None = config.path.sample if config.path else None
        self.mission: WaypointPath | None = None
        self._last_t_s = 0.0
        self._parent_state: NeighbourState | None = None

    # ----- commands (from a ground station) -----
    def set_armed(self, armed: bool) -> None:
        """Disarmed: zero voltage and the law stands still; re-armed: its filters restart."""
        if armed and not self.armed and self._controller is not None:
            self._controller.restart()
        self.armed = armed

    def set_hold(self, hold: bool) -> None:
        """Hold: stop where you are (the leader freezes its reference, followers stop)."""
        if hold and not self.hold and self._reference is not None:
            frozen = self._reference(self._last_t_s)
            still = PathSample(frozen.hx_m, frozen.hy_m, 0.0, 0.0, frozen.heading_rad, 0.0)
            self._reference = lambda _t: still
        self.hold = hold

    def follow_waypoints(self, waypoints: Sequence[tuple[float, float]], t_s: float,
                         speed_m_s: float = MISSION_SPEED_M_S) -> WaypointPath:
        """Leader: follow a smooth path from the current reference through ``waypoints``.

        Raises
        ------
        ValueError
            On a follower, or on waypoints the path refuses (none, not finite).
        """
        if self._reference is None:
            raise ValueError("only the leader follows waypoints")
        here = self._reference(t_s)
        path = WaypointPath((here.hx_m, here.hy_m), waypoints, speed_m_s, t_s)
        self.mission = path
        self._reference = path.sample
        self.hold = False
        return path

    def set_gain(self, name: str, value: float) -> None:
        """Change one ``DscGains`` field from the next step on.

        Raises
        ------
        ValueError
            On an unknown name or a value the gains refuse.
        """
        if name not in DscGains.__dataclass_fields__ or name in ("adaptive", "feedforward"):
            raise ValueError(f"no gain named {name!r}")
        change: dict[str, Any] = {name: float(value)}
        gains = replace(self.config.gains, **change)
        self.config = replace(self.config, gains=gains)
        if self._controller is not None:
            self._controller.set_gains(_gains_for(self.config))

    @property
    def controller(self) -> Controller | None:
        return self._controller

    def build_controller(self, start_states: Mapping[int, NeighbourState]) -> None:
        """Build the law now from the fleet's start states, its own among them (a firmware restarted
        mid-run: its pairs are classified from the distances at ``t = 0``, as on its first start)."""
        own = start_states[self.config.robot_id]
        others = {j: s for j, s in start_states.items() if j != self.config.robot_id}
        self._controller = self._build_controller(others, PointState(own.hx_m, own.hy_m, 0.0, 0.0))

    @property
    def own(self) -> OwnState:
        """The robot's estimate at the last step, with ``G(theta)`` and its offset point."""
        return self._own

    def formation_errors(self) -> dict[str, float]:
        """This follower's own view of its formation edge at the last step: distance error
        ``e_l`` [m] and bearing error ``e_phi`` [rad] (estimates, for a ground station)."""
        target, parent = self.config.target, self._parent_state
        if target is None or parent is None:
            return {}
        age = self._last_t_s - parent.stamp_ns * 1e-9
        dx = parent.hx_m + parent.hvx_m_s * age - self._own.point.hx_m
        dy = parent.hy_m + parent.hvy_m_s * age - self._own.point.hy_m
        return {"e_l": math.hypot(dx, dy) - target.l_d_m,
                "e_phi": math.remainder(math.atan2(dy, dx) - target.bearing_rad - self._frame[0], math.tau)}

    def _initial_frame(self) -> tuple[float, float]:
        cfg = self.config
        if cfg.bearing_frame == "leader" and cfg.path is not None:
            sample = cfg.path.sample(0.0)
            return sample.heading_rad, 0.0
        return cfg.formation_heading_rad, 0.0

    def _build_controller(self, neighbours: Mapping[int, NeighbourState],
                          own_point: PointState | None = None) -> Controller:
        cfg = self.config
        if cfg.target is None:
            if cfg.controller is ControllerKind.DESAI_LPSI:
                return PointTrackingLeader(cfg.geometry, cfg.motor, cfg.gains, cfg.pi_gains)
            return DscLeader(cfg.geometry, cfg.motor, _gains_for(cfg))
        points = {j: PointState(s.hx_m, s.hy_m, s.hvx_m_s, s.hvy_m_s) for j, s in neighbours.items()}
        pairs = classify_pairs(self._own.point if own_point is None else own_point, points,
                               cfg.target.parent_id, cfg.bounds)
        for j in cfg.peer_ids:  # unseen at the start: treat as out of range (collision term)
            if j not in pairs and j != cfg.target.parent_id:
                pairs[j] = EdgeKind.COLLISION
        self.partner_ids = frozenset(
            [cfg.target.parent_id, *(j for j, kind in pairs.items() if kind is EdgeKind.CONNECTIVITY)])
        if cfg.controller is ControllerKind.DESAI_LPSI:
            return DesaiFollower(cfg.geometry, cfg.motor, cfg.gains, cfg.pi_gains, cfg.target)
        return DscFollower(cfg.geometry, cfg.motor, _gains_for(cfg), cfg.bounds, cfg.target, pairs)

    def start(self, feedback: WheelFeedbackSample) -> None:
        """The drivers' sample 0 (taken where the robot was placed): the odometry integrates from its
        counts. Without it the first step's sample is taken for the placement, and a real-time
        cycle 0 that ran late, on sample 20 say, would lose the motion of those 20 ticks: measured
        here, a leader whose cycle 0 ran 44 ms late kept a heading 1.4 mrad off and drifted 8 mm
        from its formation in 30 s. Does nothing after the first step or on a restart."""
        self._odometry.start(feedback)

    def step(self, tick: int, t_s: float, feedback: WheelFeedbackSample,
             neighbours: Mapping[int, NeighbourState], dt_s: float | None = None,
             feedback_dt_s: float | None = None) -> FirmwareOutput:
        """One control period at tick ``tick`` (sample time ``t_s``).

        ``neighbours`` holds the latest state received from each robot; the
        ones older than ``neighbour_timeout_s`` are treated as lost. ``dt_s``
        is the time since the last step (the period, unless a real-time loop
        skipped cycles); ``feedback_dt_s`` the time between the plant samples
        of this feedback and the last one (0: the same sample again, the
        estimate is held). Both default to the period (lockstep).
        """
        cfg = self.config
        dt = cfg.period_s if dt_s is None else dt_s
        estimate = self._odometry.update_sample(feedback, dt if feedback_dt_s is None else feedback_dt_s)
        self._own = own = own_state(estimate, cfg.geometry)
        self._tick = tick
        self._last_t_s = t_s
        oldest_ns = int((t_s - cfg.neighbour_timeout_s) * 1e9)
        fresh = {j: s for j, s in neighbours.items() if s.stamp_ns >= oldest_ns and j != cfg.robot_id}
        if self._controller is None:
            self._controller = self._build_controller(fresh)
        if not self.partner_ids <= fresh.keys():
            # Not frozenset - dict_keys: at run time that is a set, which the compiled build refuses.
            self.lost_neighbours = tuple(sorted(j for j in self.partner_ids if j not in fresh))
        elif self.lost_neighbours:
            self.lost_neighbours = ()
        self._frame = self._formation_frame(fresh, t_s)
        self._parent_lost = cfg.target is not None and cfg.target.parent_id not in fresh
        self._parent_state = fresh.get(cfg.target.parent_id) if cfg.target is not None else None
        if not self.armed:
            return FirmwareOutput(0.0, 0.0, False, False)
        out = self._controller.step(ControlInputs(
            t_s, dt, own, feedback.current_right_a, feedback.current_left_a, fresh,
            self._frame[0], self._frame[1], self._reference(t_s) if self._reference is not None else None,
            self.hold,
        ))
        right_v, left_v = out.right_v, out.left_v
        if not (math.isfinite(right_v) and math.isfinite(left_v)):
            self.non_finite_outputs += 1
            right_v = left_v = 0.0
        self._outputs.update(_VOLTAGE_PAIR.pack(right_v, left_v))
        return FirmwareOutput(right_v, left_v, out.right_saturated, out.left_saturated)

    @property
    def output_digest(self) -> str:
        """A fingerprint of every voltage the law has computed, bit for bit (before the CAN
        frame quantises it): two runs whose firmware computed the same agree on it."""
        return self._outputs.hexdigest()

    def initial_state(self) -> NeighbourState:
        """The state published before tick 0 (the start-up barrier): at rest.

        Stamped one period before tick 0, so that it is never mistaken for
        the state published after computing tick 0 (lockstep tells the
        exchanges apart by their stamps).
        """
        return self._state(tick=0, stamp_ns=-self.config.period_ns, at_rest=True)

    def published_state(self) -> NeighbourState:
        """The state of the last ``step``, to publish on an exchange tick."""
        return self._state(self._tick, self._tick * self.config.period_ns, at_rest=False)

    def _state(self, tick: int, stamp_ns: int, at_rest: bool) -> NeighbourState:
        est, point = self._own.estimate, self._own.point
        _, omega = self.config.geometry.body_rates(est.v_right_rad_s, est.v_left_rad_s)
        status = NeighbourStatus.OK
        if self._parent_lost:
            status |= NeighbourStatus.HOLD
        if self.lost_neighbours:
            status |= NeighbourStatus.NEIGHBOUR_STALE
        return NeighbourState(
            robot_id=self.config.robot_id, tick=tick, stamp_ns=stamp_ns,
            x_m=est.x_m, y_m=est.y_m, theta_rad=est.theta_rad, hx_m=point.hx_m, hy_m=point.hy_m,
            hvx_m_s=0.0 if at_rest else point.hvx_m_s, hvy_m_s=0.0 if at_rest else point.hvy_m_s,
            omega_rad_s=0.0 if at_rest else omega, frame_heading_rad=self._frame[0],
            frame_rate_rad_s=0.0 if at_rest else self._frame[1], status=status,
        )

    def _formation_frame(self, fresh: Mapping[int, NeighbourState], t_s: float) -> tuple[float, float]:
        """The formation frame: constant in world mode; in leader mode the leader path's
        tangent at the leader, the parent's frame carried forward at a follower."""
        cfg = self.config
        if cfg.bearing_frame == "world":
            return cfg.formation_heading_rad, 0.0
        if self._reference is not None:
            sample = self._reference(t_s)
            return sample.heading_rad, sample.heading_rate_rad_s
        parent = fresh.get(cfg.target.parent_id) if cfg.target is not None else None
        if parent is None:
            return self._frame  # hold the last known frame
        age = t_s - parent.stamp_ns * 1e-9
        return (math.remainder(parent.frame_heading_rad + parent.frame_rate_rad_s * age, math.tau),
                parent.frame_rate_rad_s)


def _gains_for(cfg: FirmwareConfig) -> DscGains:
    """The non-adaptive baseline is the same law with the adaptive laws off."""
    if cfg.controller is ControllerKind.DSC_NONADAPTIVE:
        return replace(cfg.gains, adaptive=False)
    return cfg.gains
