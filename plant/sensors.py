"""Sensor models of the motor drivers: quantised encoders and current sensing."""

from __future__ import annotations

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
    """

    _NOISE_BLOCK = 4096

    def __init__(self, resolution_a: float, noise_a: float, rng: np.random.Generator) -> None:
        if not resolution_a > 0 or noise_a < 0:
            raise ValueError("resolution_a must be > 0 A and noise_a >= 0 A")
        self._resolution = resolution_a
        self._noise = noise_a
        self._rng = rng
        self._block = np.empty(0)
        self._used = 0

    def _next_noise(self, size: int) -> np.ndarray:
        """The next ``size`` noise values [A], in the generator's order."""
        if self._used + size > len(self._block):
            fresh = self._noise * self._rng.standard_normal(max(self._NOISE_BLOCK, size))
            self._block = np.concatenate((self._block[self._used:], fresh))
            self._used = 0
        start, self._used = self._used, self._used + size
        return self._block[start:self._used]

    def measure(self, currents_a: np.ndarray) -> np.ndarray:
        noisy = currents_a + self._next_noise(currents_a.size).reshape(currents_a.shape)
        return np.round(noisy / self._resolution) * self._resolution
