"""The plant: every robot's physics, motor driver saturation and sensors, one tick at a time.

No I/O: the in-process runner and the plant process both drive this class,
so both produce the same ground truth for the same seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from plant.disturbance import FleetDisturbances
from plant.dynamics import CUR, PHI, VEL, WHEEL_STATE_SIZE, FleetDynamics
from plant.model import RobotParams
from plant.sensors import CurrentSensorModel, EncoderModel

# Ticks of disturbance evaluated at once. A block's cost is mostly numpy's per call (measured here:
# 60 us for 10 ticks, 148 us for 50, 2.2 ms for 1000): at 1000 the real-time plant's tick every 2 s took
# 2-4 ms and every robot's next cycle ran without a new sample (a third of one run's missed cycles); at
# 50 the tick is 0.15 ms longer once in 50 and the average 0.7 us per tick more.
_DISTURBANCE_BLOCK = 50


class SensorSample(NamedTuple):
    """What the drivers measure at one tick: counts (n, 2) int64, currents (n, 2) [A] and wheel
    speeds (n, 2) [rad/s] (what a driver that measures speed, a VESC's ERPM, starts from)."""

    encoder_counts: np.ndarray
    currents_a: np.ndarray
    wheel_speeds_rad_s: np.ndarray


# One robot's fields in a truth row (after the time column), in truth_columns' order.
_TRUTH_POSE, _TRUTH_SPEEDS_CURRENTS, _TRUTH_VOLTAGES = slice(0, 3), slice(3, 7), slice(7, 9)
_TRUTH_PER_ROBOT = 9


def truth_columns(robot_count: int) -> list[str]:
    """Column names of ``truth.csv`` (rig.md, the run-directory contract)."""
    cols = ["t"]
    for k in range(robot_count):
        cols += [f"x{k}", f"y{k}", f"theta{k}", f"w{k}_r", f"w{k}_l",
                 f"i{k}_r", f"i{k}_l", f"u{k}_r", f"u{k}_l"]
    return cols


class PlantSimulator:
    """Fleet physics with zero-order-hold voltages, saturated at each robot's bus voltage.

    Of a whole fleet, or of some of its robots (``runtime.fleet.build_plant``): each robot's numbers
    are computed from its own only, so they do not depend on which robots are simulated together.

    Parameters
    ----------
    params : sequence of RobotParams
        True parameters per robot (0 = leader of a whole fleet).
    initial_poses : ndarray, shape (n, 3)
        ``[x_m, y_m, theta_rad]``; robots start at rest with zero current.
    disturbances : FleetDisturbances
    encoders : EncoderModel
    current_sensor : CurrentSensorModel
    period_s : float
        Tick length [s].
    """

    def __init__(self, params: Sequence[RobotParams], initial_poses: np.ndarray,
                 disturbances: FleetDisturbances, encoders: EncoderModel,
                 current_sensor: CurrentSensorModel, period_s: float) -> None:
        self.params = tuple(params)
        self.count = len(self.params)
        self.period_s = float(period_s)
        self._dynamics = FleetDynamics(self.params, self.period_s)
        self.pose = np.array(initial_poses, dtype=float).reshape(self.count, 3)
        self.wheels = np.zeros((self.count, WHEEL_STATE_SIZE))
        self._disturbances = disturbances
        self._encoders = encoders
        self._current_sensor = current_sensor
        self.tick = 0
        self._block_start = -1
        self._block_torque = self._block_voltage = np.zeros((0, self.count, 2))

    @property
    def time_s(self) -> float:
        return self.tick * self.period_s

    def sense(self) -> SensorSample:
        """Driver measurements at the current tick (draws current-sensor noise)."""
        return SensorSample(self._encoders.counts(self.wheels[:, PHI]),
                            self._current_sensor.measure(self.wheels[:, CUR]), self.wheels[:, VEL].copy())

    def truth_row(self, applied_v: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """One ``truth.csv`` row: time, then per robot pose, wheel speeds, currents, voltages.

        ``out`` (shape ``(1 + 9 n,)``), if given, receives the row (a row of the
        run's truth array, say) and is returned.
        """
        row = np.empty(1 + _TRUTH_PER_ROBOT * self.count) if out is None else out
        row[0] = self.time_s
        per_robot = row[1:]
        per_robot.shape = (self.count, _TRUTH_PER_ROBOT)  # a view of the row, or an error (reshape could copy)
        per_robot[:, _TRUTH_POSE] = self.pose
        per_robot[:, _TRUTH_SPEEDS_CURRENTS] = self.wheels[:, VEL.start:CUR.stop]  # adjacent in the state
        per_robot[:, _TRUTH_VOLTAGES] = applied_v
        return row

    def _disturbances_now(self) -> tuple[np.ndarray, np.ndarray]:
        """``F_d`` and ``u_d`` at this tick's midpoint, evaluated a block of ticks at a time."""
        offset = self.tick - self._block_start
        if self._block_start < 0 or offset >= len(self._block_torque):
            self._block_start, offset = self.tick, 0
            t_mid = (self.tick + np.arange(_DISTURBANCE_BLOCK) + 0.5) * self.period_s
            self._block_torque = self._disturbances.torque(t_mid)
            self._block_voltage = self._disturbances.voltage(t_mid)
        return self._block_torque[offset], self._block_voltage[offset]

    def step(self, applied_v: np.ndarray) -> None:
        """Integrate one tick with the (already saturated) voltages held."""
        torque, voltage = self._disturbances_now()
        self.pose, self.wheels = self._dynamics.step(self.pose, self.wheels, applied_v, torque, voltage)
        self.tick += 1
