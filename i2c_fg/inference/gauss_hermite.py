"""Gauss-Hermite quadrature: a tensor grid of p^d points from probabilists' Hermite nodes.

The 1-D rule of degree p integrates polynomials of degree <= 2p - 1 exactly
against N(0, 1); its weights are normalised to sum to one. The d-dimensional
grid (p^d points; the paper writes d^p, the maths is p^d) is exact for
polynomials of degree <= 2p - 1 in each coordinate. d = 7 with p = 4 is 16,384
points per evaluation, so large grids warn.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import cache
from itertools import product

import numpy as np
from numpy.polynomial.hermite_e import hermegauss

from .quadrature import weighted_moments


@cache
def gauss_hermite_rule(d: int, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit points [p^d, d] and normalised product weights [p^d] (cached)."""
    nodes, weights = hermegauss(degree)
    weights = weights / weights.sum()
    xi = np.array(list(product(nodes, repeat=d)), dtype=np.float64).reshape(-1, d)
    w = np.prod(np.array(list(product(weights, repeat=d)), dtype=np.float64).reshape(-1, d), axis=1)
    xi.setflags(write=False)
    w.setflags(write=False)
    return xi, w


@dataclass(frozen=True)
class GaussHermite:
    """Gauss-Hermite moment matching of the given degree (points per coordinate).

    max_points: above this grid size a RuntimeWarning says how many points a
    call evaluates (the computation still runs).
    """

    degree: int = 3
    max_points: int = 20_000

    def __post_init__(self) -> None:
        # degree 1 is the single point m: zero covariance, a silently wrong E-step under process noise
        if isinstance(self.degree, bool) or not isinstance(self.degree, (int, np.integer)) or self.degree < 2:
            raise ValueError(f"GaussHermite degree must be an integer >= 2, got {self.degree!r}")

    def moments(self, g, m, P, jacobian=None):
        """Moments of g under N(m, P) from this rule's points (jacobian unused)."""
        d = m.shape[0]
        n = self.degree**d
        if n > self.max_points:
            warnings.warn(f"Gauss-Hermite degree {self.degree} in {d} dimensions evaluates {n} points per call "
                          f"(max_points={self.max_points})", RuntimeWarning, stacklevel=2)
        return weighted_moments(g, m, P, *self.rule(d))

    def rule(self, d: int):
        """Unit points and (mean, covariance) weights for dimension d."""
        xi, w = gauss_hermite_rule(d, int(self.degree))
        return xi, w, w
