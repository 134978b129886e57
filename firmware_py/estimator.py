"""Pose and wheel-speed estimation from encoder counts (dead reckoning).

The firmware never sees the plant's true pose: it integrates its own wheel
encoder counts from the pose it was placed at, exactly as a robot without
external localisation would.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

from firmware_py.geometry import DriveGeometry
from protocols.can_codec import delta_int32

if TYPE_CHECKING:
    from firmware_py.firmware import WheelFeedbackSample


class OdometryEstimate(NamedTuple):
    """Estimated axle-centre pose [m, m, rad; world frame] and wheel speeds [rad/s]."""

    x_m: float
    y_m: float
    theta_rad: float
    v_right_rad_s: float
    v_left_rad_s: float


class WheelOdometry:
    """Dead reckoning from the two wheel encoders.

    Parameters
    ----------
    geometry : DriveGeometry
        Wheel radius and half axle (known exactly to the controller).
    counts_per_wheel_rev : float
        Encoder counts per wheel revolution (motor counts times gear ratio).
    initial_pose : tuple of float
        ``(x_m, y_m, theta_rad)`` where the robot was placed.
    speed_filter_s : float
        Time constant of the first-order filter on count-difference speeds
        [s]; 0 uses the raw difference.
    initial_counts : tuple of int, optional
        ``(right, left)`` counts at ``initial_pose`` (a restart from a
        checkpoint): the first update integrates from them. None: the first
        update's counts are the reference.
    """

    def __init__(
        self,
        geometry: DriveGeometry,
        counts_per_wheel_rev: float,
        initial_pose: tuple[float, float, float],
        speed_filter_s: float,
        initial_counts: tuple[int, int] | None = None,
    ) -> None:
        if not counts_per_wheel_rev > 0:
            raise ValueError("counts_per_wheel_rev must be positive")
        if speed_filter_s < 0:
            raise ValueError("speed_filter_s must be >= 0 s")
        self._geometry = geometry
        self._rad_per_count = math.tau / counts_per_wheel_rev
        self._speed_filter_s = speed_filter_s
        self._x, self._y, self._theta = (float(v) for v in initial_pose)
        self._v_right = 0.0
        self._v_left = 0.0
        self._last_counts: tuple[int, int] | None = initial_counts

    def start(self, feedback: WheelFeedbackSample) -> None:
        """Take ``feedback`` (the drivers' sample 0) as the counts at the initial pose, unless a
        reference is already set (a restart's checkpoint, an earlier sample)."""
        if self._last_counts is None:
            self._last_counts = (feedback.counts_right, feedback.counts_left)

    def update_sample(self, feedback: WheelFeedbackSample, dt_s: float) -> OdometryEstimate:
        """Advance the estimate with one tick's feedback (its counts), ``dt_s`` after the last."""
        return self.update(feedback.counts_right, feedback.counts_left, dt_s)

    def update(self, counts_right: int, counts_left: int, dt_s: float) -> OdometryEstimate:
        """Advance the estimate with the counts sampled ``dt_s`` after the last ones."""
        if self._last_counts is None:
            self._last_counts = (counts_right, counts_left)
            return self.estimate
        dphi_r = delta_int32(counts_right, self._last_counts[0]) * self._rad_per_count
        dphi_l = delta_int32(counts_left, self._last_counts[1]) * self._rad_per_count
        self._last_counts = (counts_right, counts_left)
        self._advance(dphi_r, dphi_l)
        if dt_s > 0.0:
            beta = 1.0 if self._speed_filter_s == 0 else -math.expm1(-dt_s / self._speed_filter_s)
            self._v_right += beta * (dphi_r / dt_s - self._v_right)
            self._v_left += beta * (dphi_l / dt_s - self._v_left)
        return self.estimate

    def _advance(self, dphi_r: float, dphi_l: float) -> None:
        """Move the pose by the wheel rotations ``dphi_r``, ``dphi_l`` [rad] of one sample."""
        g = self._geometry
        ds = 0.5 * g.wheel_radius_m * (dphi_r + dphi_l)
        dtheta = 0.5 * g.wheel_radius_m * (dphi_r - dphi_l) / g.half_axle_m
        # Exact arc for constant wheel speeds over the sample: chord = ds * sinc(dtheta/2).
        half = 0.5 * dtheta
        chord = ds * (math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0)
        heading = self._theta + half
        self._x += chord * math.cos(heading)
        self._y += chord * math.sin(heading)
        self._theta = math.remainder(self._theta + dtheta, math.tau)

    @property
    def estimate(self) -> OdometryEstimate:
        return OdometryEstimate(self._x, self._y, self._theta, self._v_right, self._v_left)


class TachometerOdometry(WheelOdometry):
    """Dead reckoning from a VESC's tachometer and ERPM (no encoder).

    The tachometer (``counts_per_wheel_rev`` = 6 x pole pairs x gear ratio steps per wheel
    turn, far coarser than an encoder) bounds each wheel's angle to one step; the measured
    speed (ERPM, fine) moves the angle within that step between tachometer changes:
    ``phi += dt (v_prev + v) / 2``, then ``phi`` is held within ``[n, n + 1]`` steps of the
    tachometer count ``n``. So the angle never drifts from the tachometer by more than a
    step, and moves smoothly. Wheel speeds are the measured ones, filtered with
    ``speed_filter_s``.
    """

    def __init__(
        self,
        geometry: DriveGeometry,
        counts_per_wheel_rev: float,
        initial_pose: tuple[float, float, float],
        speed_filter_s: float,
        initial_counts: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(geometry, counts_per_wheel_rev, initial_pose, speed_filter_s, initial_counts)
        self._steps = (0, 0)  # unwrapped tachometer counts since the reference
        self._angle = (0.0, 0.0)  # wheel angles [rad] since the reference
        self._speed = (0.0, 0.0)  # last measured speeds [rad/s]
        self._started = initial_counts is not None  # a restart: its checkpoint's counts are the reference

    def start(self, feedback: WheelFeedbackSample) -> None:
        """Take ``feedback`` (the drivers' sample 0) as the tachometer counts and speeds at the initial
        pose, unless a reference is already set (a restart's checkpoint, an earlier sample)."""
        if not self._started:
            self._started = True
            self._last_counts = (feedback.counts_right, feedback.counts_left)
            self._speed = (feedback.speed_right_rad_s, feedback.speed_left_rad_s)

    def update_sample(self, feedback: WheelFeedbackSample, dt_s: float) -> OdometryEstimate:
        """Advance the estimate with one tick's tachometer counts and measured speeds."""
        if not self._started:
            self.start(feedback)
            return self.estimate
        tach_r, tach_l = feedback.counts_right, feedback.counts_left
        speed_r, speed_l = feedback.speed_right_rad_s, feedback.speed_left_rad_s
        assert self._last_counts is not None
        steps_r = self._steps[0] + delta_int32(tach_r, self._last_counts[0])
        steps_l = self._steps[1] + delta_int32(tach_l, self._last_counts[1])
        self._last_counts = (tach_r, tach_l)
        self._steps = (steps_r, steps_l)
        q = self._rad_per_count
        angle_r = _within_step(self._angle[0] + 0.5 * dt_s * (self._speed[0] + speed_r), steps_r, q)
        angle_l = _within_step(self._angle[1] + 0.5 * dt_s * (self._speed[1] + speed_l), steps_l, q)
        self._advance(angle_r - self._angle[0], angle_l - self._angle[1])
        self._angle = (angle_r, angle_l)
        self._speed = (speed_r, speed_l)
        if dt_s > 0.0:
            beta = 1.0 if self._speed_filter_s == 0 else -math.expm1(-dt_s / self._speed_filter_s)
            self._v_right += beta * (speed_r - self._v_right)
            self._v_left += beta * (speed_l - self._v_left)
        return self.estimate


def _within_step(angle_rad: float, steps: int, rad_per_step: float) -> float:
    """``angle_rad`` held within the tachometer step ``[steps, steps + 1] * rad_per_step``."""
    return max(steps * rad_per_step, min((steps + 1) * rad_per_step, angle_rad))
