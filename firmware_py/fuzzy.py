"""Fuzzy logic system basis (paper equation (8)).

Gaussian membership functions on a grid over the inputs, product inference
and normalisation. With product inference over a full grid the normalised
basis factorises: ``Theta = kron(mu_1 / sum mu_1, mu_2 / sum mu_2, ...)``,
so it sums to one exactly (up to rounding) and costs one ``exp`` per
membership function instead of one per rule.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class GaussianGridBasis:
    """Normalised fuzzy basis ``Theta(vartheta)`` over a grid of Gaussians.

    Parameters
    ----------
    centres : sequence of sequences of float
        Membership centres for each input (input units, e.g. rad/s).
    widths : sequence of float
        Gaussian width for each input, ``mu = exp(-((x - c)/width)^2)``.

    Raises
    ------
    ValueError
        If an input has no centre, a width is not positive, or the lengths differ.
    """

    def __init__(self, centres: Sequence[Sequence[float]], widths: Sequence[float]) -> None:
        if len(centres) != len(widths) or not centres:
            raise ValueError("need one width per input and at least one input")
        self._centres = [tuple(float(c) for c in cs) for cs in centres]
        if any(len(c) == 0 for c in self._centres):
            raise ValueError("each input needs a non-empty list of centres")
        if any(not w > 0.0 for w in widths):
            raise ValueError(f"widths must be positive, got {list(widths)}")
        self._inv_widths = [1.0 / float(w) for w in widths]
        self.size = math.prod(len(c) for c in self._centres)

    def memberships(self, x: float, which: int) -> list[float]:
        """Normalised memberships of input ``which`` (sum one)."""
        inv_w = self._inv_widths[which]
        exp = math.exp
        mu = [exp(-((x - c) * inv_w) ** 2) for c in self._centres[which]]
        total = sum(mu)
        if not total > 0.0:
            # Far outside the grid every Gaussian underflows: the normalised
            # basis tends to the nearest centre's indicator.
            centres = self._centres[which]
            nearest = min(range(len(centres)), key=lambda k: abs(x - centres[k]))
            return [1.0 if k == nearest else 0.0 for k in range(len(centres))]
        inv = 1.0 / total
        return [m * inv for m in mu]

    def __call__(self, inputs: Sequence[float]) -> np.ndarray:
        """Basis vector, shape ``(size,)``, non-negative, summing to one."""
        if len(inputs) != len(self._centres):
            raise ValueError(f"expected {len(self._centres)} inputs, got {len(inputs)}")
        theta = self.memberships(inputs[0], 0)
        for which in range(1, len(self._centres)):
            # The Kronecker product in plain Python: the same products as np.outer, in
            # the same (row-major) order, without numpy's per-call cost on 25 numbers.
            mu = self.memberships(inputs[which], which)
            theta = [p * q for p in theta for q in mu]
        return np.array(theta)
