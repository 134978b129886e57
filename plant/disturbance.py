"""Bounded, seeded disturbances ``F_d`` [N m] and ``u_d`` [V] per robot and wheel.

Each signal is a smooth part (a sum of sinusoids) plus a step-like part (a
few level changes, each a tanh ramp so that the derivative exists, as
Assumption 2.1 asks). All randomness is drawn once, at construction, from
the injected generator: evaluation is a pure function of time.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_SINES = 3
_STEP_RAMP_S = 0.05  # time constant of a step's tanh ramp


@dataclass(frozen=True, slots=True)
class DisturbanceBounds:
    """Peak amplitudes of each part; zero switches a part off.

    ``torque_smooth_nm`` / ``torque_step_nm`` bound ``F_d`` per wheel [N m],
    ``voltage_smooth_v`` / ``voltage_step_v`` bound ``u_d`` per wheel [V];
    ``steps`` is the number of level changes per signal over ``duration_s``;
    sinusoid frequencies are drawn in ``[0.05, max_frequency_hz]``.
    """

    torque_smooth_nm: float = 0.05
    torque_step_nm: float = 0.05
    voltage_smooth_v: float = 0.2
    voltage_step_v: float = 0.2
    steps: int = 2
    max_frequency_hz: float = 0.5


class _Signal:
    """Smooth plus step-like signal of shape (n, 2), bounded by ``smooth + step``.

    Every array has the robot on its first axis, and the evaluation is elementwise with sums over
    the last axis only: robot k's values do not depend on which other robots are evaluated with it
    (``of``).
    """

    def __init__(self, amp: np.ndarray, omega: np.ndarray, phase: np.ndarray, jumps: np.ndarray,
                 times: np.ndarray) -> None:
        self._amp, self._omega, self._phase, self._jumps, self._times = amp, omega, phase, jumps, times

    @classmethod
    def draw(cls, n: int, smooth: float, step: float, steps: int, duration_s: float,
             max_frequency_hz: float, rng: np.random.Generator) -> _Signal:
        weights = rng.dirichlet(np.ones(_SINES), size=(n, 2))  # split the bound over the sines
        amp = smooth * weights * rng.choice([-1.0, 1.0], size=(n, 2, _SINES))
        omega = 2 * np.pi * rng.uniform(0.05, max_frequency_hz, size=(n, 2, _SINES))
        phase = rng.uniform(0.0, 2 * np.pi, size=(n, 2, _SINES))
        levels = np.concatenate(
            [np.zeros((n, 2, 1)), rng.uniform(-step, step, size=(n, 2, steps))], axis=2
        )
        times = np.sort(rng.uniform(0.0, duration_s, size=(n, 2, steps)), axis=2)
        return cls(amp, omega, phase, np.diff(levels, axis=2), times)

    def of(self, robots: Sequence[int]) -> _Signal:
        """The signal of robots ``robots`` (indices, in this order) only."""
        pick = np.asarray(robots, dtype=np.intp)
        return _Signal(self._amp[pick], self._omega[pick], self._phase[pick], self._jumps[pick], self._times[pick])

    def __call__(self, t_s: float | np.ndarray) -> np.ndarray:
        """The signal at ``t_s`` [s]: shape (n, 2), or (len(t_s), n, 2) for an array of times."""
        t = np.asarray(t_s, dtype=float)[..., None, None, None]
        smooth = np.sum(self._amp * np.sin(self._omega * t + self._phase), axis=-1)
        ramps = 0.5 * (1.0 + np.tanh((t - self._times) / _STEP_RAMP_S))
        return smooth + np.sum(self._jumps * ramps, axis=-1)


class FleetDisturbances:
    """Disturbances of ``n`` robots over a run of ``duration_s``.

    >>> d = FleetDisturbances(2, DisturbanceBounds(), 10.0, np.random.default_rng(1))
    >>> d.torque(0.5).shape, d.voltage(0.5).shape
    ((2, 2), (2, 2))
    """

    def __init__(self, n: int, bounds: DisturbanceBounds, duration_s: float,
                 rng: np.random.Generator) -> None:
        self.bounds = bounds
        self.torque = _Signal.draw(n, bounds.torque_smooth_nm, bounds.torque_step_nm, bounds.steps,
                                   duration_s, bounds.max_frequency_hz, rng)
        self.voltage = _Signal.draw(n, bounds.voltage_smooth_v, bounds.voltage_step_v, bounds.steps,
                                    duration_s, bounds.max_frequency_hz, rng)

    def of(self, robots: Sequence[int]) -> FleetDisturbances:
        """The disturbances of robots ``robots`` of this fleet only (indices, in this order): each robot's
        values bit for bit those the whole fleet's give it, at the cost of its share (a host's plant)."""
        picked = copy.copy(self)
        picked.torque, picked.voltage = self.torque.of(robots), self.voltage.of(robots)
        return picked
