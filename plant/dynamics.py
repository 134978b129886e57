"""Exact-step integration of a fleet's wheel and motor dynamics, vectorised over robots.

Per robot the wheel state ``z = [phi_r, phi_l, v_r, v_l, i_r, i_l]``
(wheel angles [rad], wheel velocities [rad/s], currents [A]) obeys
``z' = F z + g(t, z, u)``, where ``F`` holds the linear part (viscous
friction, torque, back-EMF, resistance: stiff, time constants of a few ms)
and ``g`` the held voltage, the disturbances and the small Coriolis term.
Over one control period with ``u`` held (zero-order hold, as the driver's
PWM does) the linear part is stepped exactly with ``Phi = exp(F T)`` and
``Gamma = int_0^T exp(F s) ds`` (computed once per robot); ``g`` is taken
at the step's midpoint by one predictor-corrector pass. The pose follows
from the wheel angle increments as an exact arc.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from plant.model import RobotParams

WHEEL_STATE_SIZE = 6
PHI, VEL, CUR = slice(0, 2), slice(2, 4), slice(4, 6)


def _linear_part(params: RobotParams) -> np.ndarray:
    """``F`` (6x6) of one robot."""
    m_inv = np.linalg.inv(params.mass_matrix)
    n = params.gear_ratio
    kt = n * np.diag(params.torque_constant_nm_a)
    ke = n * np.diag(params.back_emf_v_s_rad)
    l_inv = np.diag(1.0 / np.asarray(params.inductance_h))
    f = np.zeros((WHEEL_STATE_SIZE, WHEEL_STATE_SIZE))
    f[PHI, VEL] = np.eye(2)
    f[VEL, VEL] = -m_inv * params.viscous_friction_nms
    f[VEL, CUR] = m_inv @ kt
    f[CUR, VEL] = -l_inv @ ke
    f[CUR, CUR] = -l_inv @ np.diag(params.resistance_ohm)
    return f


def zoh_matrices(f: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``Phi = exp(F T)`` and ``Gamma = int_0^T exp(F s) ds`` from one augmented exponential."""
    # Imported here, once per plant: scipy.linalg is 40% of the import time of every process that
    # imports this module (each firmware does, through runtime.fleet) and only the plant calls this.
    from scipy.linalg import expm

    size = f.shape[0]
    aug = np.zeros((2 * size, 2 * size))
    aug[:size, :size] = f
    aug[:size, size:] = np.eye(size)
    e = expm(aug * period_s)
    return e[:size, :size], e[:size, size:]


class FleetDynamics:
    """Vectorised exact-step model of ``n`` robots with fixed true parameters.

    The fleet's wheel states are stacked into one vector of ``6 n`` entries
    and every per-robot matrix into one block-diagonal matrix, so a step is
    a handful of dense products whatever the fleet size up to a few tens of
    robots (the plant of a large fleet would shard robots over processes).

    Parameters
    ----------
    params : sequence of RobotParams
        True parameters, one per robot (0 = leader).
    period_s : float
        Integration step [s], the control period (voltages are held over it).
    """

    def __init__(self, params: Sequence[RobotParams], period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0 s, got {period_s}")
        self.period_s = float(period_s)
        self.count = n = len(params)
        size = WHEEL_STATE_SIZE
        self._phi = np.zeros((size * n, size * n))
        # Held inputs enter through Gamma: voltages via L^-1, wheel torques via M^-1.
        self._gamma_voltage = np.zeros((size * n, 2 * n))
        self._gamma_torque = np.zeros((size * n, 2 * n))
        for k, p in enumerate(params):
            phi, gamma = zoh_matrices(_linear_part(p), self.period_s)
            block = slice(size * k, size * (k + 1))
            self._phi[block, block] = phi
            self._gamma_voltage[block, 2 * k:2 * k + 2] = gamma[:, CUR] @ np.diag(1.0 / np.asarray(p.inductance_h))
            self._gamma_torque[block, 2 * k:2 * k + 2] = gamma[:, VEL] @ np.linalg.inv(p.mass_matrix)
        self._coriolis = np.array([p.coriolis_coefficient for p in params])
        self._half_r = np.array([0.5 * p.wheel_radius_m for p in params])
        self._yaw_per_wheel = np.array([0.5 * p.wheel_radius_m / p.half_axle_m for p in params])
        # The hot path (step) in few numpy calls, since each costs about a microsecond
        # whatever its size: everything linear in (z, u, u_d, F_d) is one product ...
        self._free = np.hstack([self._phi, self._gamma_voltage, -self._gamma_voltage, -self._gamma_torque])
        # ... wheel velocities and angles are picked from the flat state by index ...
        self._vel = np.array([size * k + i for k in range(n) for i in range(VEL.start, VEL.stop)])
        self._angle = np.array([size * k + i for k in range(n) for i in range(PHI.start, PHI.stop)])
        self._swap = np.arange(2 * n) ^ 1  # (v_r, v_l) -> (v_l, v_r) per robot
        self._gamma_torque_vel = self._gamma_torque[self._vel]
        # ... and the Coriolis torque (-w_c v_l, w_c v_r), w_c = c (r/2R) (v_r - v_l), is
        # (S v) * v[swap] with S carrying the coefficient and the signs.
        # Arc length and heading change from the wheel angle increments are one product too.
        yaw_coef = self._coriolis * self._yaw_per_wheel
        self._coriolis_rows = np.zeros((2 * n, 2 * n))
        self._arc = np.zeros((2 * n, 2 * n))
        for k in range(n):
            self._coriolis_rows[2 * k, 2 * k:2 * k + 2] = (-yaw_coef[k], yaw_coef[k])
            self._coriolis_rows[2 * k + 1, 2 * k:2 * k + 2] = (yaw_coef[k], -yaw_coef[k])
            self._arc[k, 2 * k:2 * k + 2] = self._half_r[k]
            self._arc[n + k, 2 * k:2 * k + 2] = (self._yaw_per_wheel[k], -self._yaw_per_wheel[k])

    def _coriolis_torque(self, v: np.ndarray) -> np.ndarray:
        """Coriolis part of ``-A(q') v`` [N m] for flat wheel velocities ``(v_r, v_l)`` per robot."""
        return (self._coriolis_rows @ v) * v[self._swap]

    def step(
        self,
        pose: np.ndarray,
        z: np.ndarray,
        voltage: np.ndarray,
        torque_dist: np.ndarray,
        voltage_dist: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance one period.

        Parameters
        ----------
        pose : ndarray, shape (n, 3)
            ``[x_m, y_m, theta_rad]`` of each axle centre, world frame.
        z : ndarray, shape (n, 6)
            Wheel state, see the module docstring.
        voltage : ndarray, shape (n, 2)
            Applied (already saturated) wheel voltages [V], held over the step.
        torque_dist, voltage_dist : ndarray, shape (n, 2)
            ``F_d`` [N m] and ``u_d`` [V] at the step's midpoint.

        Returns
        -------
        (pose, z) after one period, new arrays.
        """
        flat = z.ravel()
        n = self.count
        free = self._free @ np.concatenate((flat, voltage.ravel(), voltage_dist.ravel(), torque_dist.ravel()))
        v0 = flat[self._vel]
        v_predicted = free[self._vel] + self._gamma_torque_vel @ self._coriolis_torque(v0)
        z_next = free + self._gamma_torque @ self._coriolis_torque(0.5 * (v0 + v_predicted))
        ds_dtheta = self._arc @ (z_next[self._angle] - flat[self._angle])
        ds, dtheta = ds_dtheta[:n], ds_dtheta[n:]
        half = 0.5 * dtheta
        # Exact arc: chord = ds sin(half)/half (-> ds as half -> 0).
        sinc = np.divide(np.sin(half), half, out=np.ones(n), where=half != 0.0)
        heading = pose[:, 2] + half
        pose_next = np.empty_like(pose)
        pose_next[:, 0] = pose[:, 0] + ds * sinc * np.cos(heading)
        pose_next[:, 1] = pose[:, 1] + ds * sinc * np.sin(heading)
        pose_next[:, 2] = np.remainder(pose[:, 2] + dtheta + np.pi, 2.0 * np.pi) - np.pi
        return pose_next, z_next.reshape(z.shape)
