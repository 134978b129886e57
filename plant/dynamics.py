"""Exact-step integration of a fleet's wheel and motor dynamics, robot by robot in one go.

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

A robot's step is computed from its own numbers only, in an order that does not depend on which
robots are stepped with it (see ``FleetDynamics``): a plant of some of a fleet's robots (a host's)
gives them bit for bit the states of the whole fleet's plant.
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
    """Exact-step model of ``n`` robots with fixed true parameters, stepped robot by robot in one go.

    Every per-robot quantity is an array with the robot on its first axis: the states ``(n, 6)``,
    the step's matrices ``(n, rows, columns)``. A step is a handful of numpy calls whatever ``n``,
    and each of them computes a robot's numbers from that robot's entries only, in an order that
    does not depend on ``n`` or on the robot's place: elementwise operations, and products summed
    over one robot's matrix row by ``np.einsum`` (numpy's own loop over that row; without
    ``optimize`` it never calls BLAS, which groups a row's sums by column position, so that a
    robot's rows of a fleet-wide product round differently in a smaller matrix). So a plant of some
    of a fleet's robots gives their states bit for bit as the whole fleet's plant does
    (``tests/test_plant.py``), at a cost that grows with its own robots only (a few tens of
    microseconds of numpy calls per step, plus about one per robot, measured on 5 and 16).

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
        # Per robot, everything linear in (z, u, u_d, F_d) is [Phi | Gamma_u | -Gamma_u | -Gamma_F], the
        # held inputs entering through Gamma: voltages via L^-1, wheel torques via M^-1.
        linear = np.zeros((n, size, size + 6))
        gamma_torque = np.zeros((n, size, 2))
        for k, p in enumerate(params):
            phi, gamma = zoh_matrices(_linear_part(p), self.period_s)
            gamma_voltage = gamma[:, CUR] @ np.diag(1.0 / np.asarray(p.inductance_h))
            gamma_torque[k] = gamma[:, VEL] @ np.linalg.inv(p.mass_matrix)
            linear[k] = np.hstack([phi, gamma_voltage, -gamma_voltage, -gamma_torque[k]])
        self._half_r = np.array([0.5 * p.wheel_radius_m for p in params])
        self._yaw_per_wheel = np.array([0.5 * p.wheel_radius_m / p.half_axle_m for p in params])
        # The Coriolis torque -A(q') v = w (-v_l, v_r), w = c (r/2R) (v_r - v_l), enters through Gamma_F:
        # Gamma_F (-A v) = K (v_r - v_l) v, K = c (r/2R) [Gamma_F[:, right], -Gamma_F[:, left]] (6 x 2).
        yaw_coef = np.array([p.coriolis_coefficient for p in params]) * self._yaw_per_wheel
        self._coriolis = yaw_coef[:, None, None] * np.stack((gamma_torque[:, :, 1], -gamma_torque[:, :, 0]), axis=2)
        # The hot path (step) in few numpy calls, since each costs about a microsecond whatever its
        # size. The step's first product gives, from (z, u, u_d, F_d, (v_r - v_l) v) per robot, the
        # free response (rows 0-5: the state after the step without the Coriolis torque) and the
        # predictor's mid-step wheel speeds (rows 6-7: (v + v_free + K_v (v_r - v_l) v) / 2, all linear).
        self._first = np.zeros((n, size + 2, size + 8))
        self._first[:, :size, :size + 6] = linear
        self._first[:, size:, :size + 6] = 0.5 * linear[:, VEL]
        self._first[:, size:, VEL] += 0.5 * np.eye(2)
        self._first[:, size:, size + 6:] = 0.5 * self._coriolis[:, VEL]
        self._ones = np.ones(n)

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
        # Each robot's row of inputs, contiguous whatever the layout of the arguments: einsum then
        # sums every row in the same loop (its inner loop is picked by the strides).
        v0 = z[:, VEL]
        x = np.concatenate((z, voltage, voltage_dist, torque_dist, v0 * (v0[:, 0] - v0[:, 1])[:, None]), axis=1)
        first = np.einsum("kij,kj->ki", self._first, x)  # (n, 8)
        v_mid = first[:, WHEEL_STATE_SIZE:]
        z_next = first[:, :WHEEL_STATE_SIZE] + np.einsum("kij,kj,k->ki", self._coriolis, v_mid,
                                                         v_mid[:, 0] - v_mid[:, 1])
        turn_right = z_next[:, 0] - x[:, 0]  # wheel angle increments [rad]
        turn_left = z_next[:, 1] - x[:, 1]
        ds = self._half_r * (turn_right + turn_left)
        dtheta = self._yaw_per_wheel * (turn_right - turn_left)
        half = 0.5 * dtheta
        # Exact arc: chord = ds sin(half)/half (-> ds as half -> 0).
        chord = ds * np.divide(np.sin(half), half, out=self._ones.copy(), where=half != 0.0)
        heading = pose[:, 2] + half
        pose_next = np.empty_like(pose)
        pose_next[:, 0] = pose[:, 0] + chord * np.cos(heading)
        pose_next[:, 1] = pose[:, 1] + chord * np.sin(heading)
        pose_next[:, 2] = np.remainder(pose[:, 2] + dtheta + np.pi, 2.0 * np.pi) - np.pi
        return pose_next, z_next
