"""Third-order spherical cubature: 2d points m +- sqrt(d) L e_i, weights 1/(2d), no centre point.

Exact for polynomials of degree <= 3 (the mean of any cubic, the covariance of
any linear map). The original research code also evaluated a zero-weight
centre point: wasted work, not done here.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from .quadrature import weighted_moments


@cache
def cubature_rule(d: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit points [2d, d] and equal weights [2d] (cached per dimension, read-only)."""
    xi = np.sqrt(d) * np.vstack([np.eye(d), -np.eye(d)])
    w = np.full(2 * d, 1.0 / (2 * d))
    xi.setflags(write=False)
    w.setflags(write=False)
    return xi, w


@dataclass(frozen=True)
class Cubature:
    """Spherical cubature moment matching (2d evaluations per call)."""

    def rule(self, d: int):
        """Unit points and (mean, covariance) weights for dimension d."""
        xi, w = cubature_rule(d)
        return xi, w, w

    def moments(self, g, m, P, jacobian=None):
        """Moments of g under N(m, P) from this rule's points (jacobian unused)."""
        return weighted_moments(g, m, P, *self.rule(m.shape[0]))
