"""Pose and wheel-speed estimation from encoder counts (dead reckoning).

The firmware never sees the plant's true pose: it integrates its own wheel
encoder counts from the pose it was placed at, exactly as a robot without
external localisation would.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from firmware_py.geometry import DriveGeometry
from protocols.can_codec import delta_int32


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

    def update(self, counts_right: int, counts_left: int, dt_s: float) -> OdometryEstimate:
        """Advance the estimate with the counts sampled ``dt_s`` after the last ones."""
        if self._last_counts is None:
            self._last_counts = (counts_right, counts_left)
            return self.estimate
        dphi_r = delta_int32(counts_right, self._last_counts[0]) * self._rad_per_count
        dphi_l = delta_int32(counts_left, self._last_counts[1]) * self._rad_per_count
        self._last_counts = (counts_right, counts_left)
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
        if dt_s > 0.0:
            beta = 1.0 if self._speed_filter_s == 0 else -math.expm1(-dt_s / self._speed_filter_s)
            self._v_right += beta * (dphi_r / dt_s - self._v_right)
            self._v_left += beta * (dphi_l / dt_s - self._v_left)
        return self.estimate

    @property
    def estimate(self) -> OdometryEstimate:
        return OdometryEstimate(self._x, self._y, self._theta, self._v_right, self._v_left)
