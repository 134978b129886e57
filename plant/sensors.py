"""Sensor models of the motor drivers: quantised encoders and current sensing."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class EncoderModel:
    """Incremental encoders: counts = floor(wheel angle / count angle), as int64.

    ``counts_per_wheel_rev`` is motor counts per revolution times the gear
    ratio. Counts wrap to int32 only on the wire (the codec's business).
    """

    def __init__(self, counts_per_wheel_rev: float) -> None:
        if not counts_per_wheel_rev > 0:
            raise ValueError("counts_per_wheel_rev must be positive")
        self._counts_per_rad = counts_per_wheel_rev / (2.0 * np.pi)

    def counts(self, wheel_angles_rad: np.ndarray) -> np.ndarray:
        return np.floor(wheel_angles_rad * self._counts_per_rad).astype(np.int64)


class CurrentSensorModel:
    """Current sense: Gaussian noise [A rms], then quantisation to ``resolution_a``.

    The generator is injected (no global random state), so a seeded run
    reproduces its measurements exactly. Noise is drawn from it in blocks
    of ``_NOISE_BLOCK`` values and used in order: the same values, in the
    same order, as one draw per measurement (a draw costs more than the
    measurement otherwise).

    ``robots`` and ``fleet_size``: the sensors of robots ``robots`` (indices, in this order) of a fleet
    of ``fleet_size`` (a host's plant). The noise is the fleet's one stream: each measurement draws
    the values of every robot of the fleet, in robot order, as the whole fleet's plant does, and each
    of ours takes its own; ``measure`` then takes arrays of shape ``(len(robots), ...)``. (So one cost
    grows with the fleet: drawing its noise, a few nanoseconds per value in blocks.)
    """

    _NOISE_BLOCK = 4096

    def __init__(self, resolution_a: float, noise_a: float, rng: np.random.Generator,
                 robots: Sequence[int] | None = None, fleet_size: int | None = None) -> None:
        if not resolution_a > 0 or noise_a < 0:
            raise ValueError("resolution_a must be > 0 A and noise_a >= 0 A")
        if (robots is None) != (fleet_size is None):
            raise ValueError("robots and fleet_size go together")
        if robots is not None and fleet_size is not None and not all(0 <= k < fleet_size for k in robots):
            raise ValueError(f"robots {list(robots)}: the fleet has robots 0..{fleet_size - 1}")
        self._resolution = resolution_a
        self._noise = noise_a
        self._rng = rng
        self._block = np.empty(0)
        self._used = 0
        self._robots = None if robots is None else np.asarray(robots, dtype=np.intp)
        self._fleet_size = fleet_size

    def _next_noise(self, size: int) -> np.ndarray:
        """The next ``size`` noise values [A], in the generator's order."""
        if self._used + size > len(self._block):
            fresh = self._noise * self._rng.standard_normal(max(self._NOISE_BLOCK, size))
            self._block = np.concatenate((self._block[self._used:], fresh))
            self._used = 0
        start, self._used = self._used, self._used + size
        return self._block[start:self._used]

    def measure(self, currents_a: np.ndarray) -> np.ndarray:
        """Measured currents [A], the shape of ``currents_a``."""
        if self._robots is None or self._fleet_size is None:
            noise = self._next_noise(currents_a.size).reshape(currents_a.shape)
        else:
            if currents_a.shape[0] != len(self._robots):
                raise ValueError(f"currents of {currents_a.shape[0]} robots for sensors of {len(self._robots)}")
            per_robot = currents_a.shape[1:]
            fleet = self._next_noise(self._fleet_size * math.prod(per_robot)).reshape(self._fleet_size, *per_robot)
            noise = fleet[self._robots]
        # np.rint is what np.round(x) (0 decimals) calls for floats, without its Python wrapper.
        return np.rint((currents_a + noise) / self._resolution) * self._resolution
