"""The unscented transform: 2d+1 points with separate mean and covariance weights.

    lambda = a^2 (d + kappa) - d
    points: m, m +- sqrt(d + lambda) L e_i
    w_m,0 = lambda / (d + lambda),   w_c,0 = w_m,0 + 1 - a^2 + beta,   w_i = 1 / (2 (d + lambda))

(a, beta, kappa) = (1, 0, 0) is spherical cubature (a zero-weight centre).
The original research code used the covariance weights for the mean too,
which is wrong whenever beta != a^2 - 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from .quadrature import weighted_moments


@cache
def unscented_rule(d: int, a: float, beta: float, kappa: float):
    """Unit points [2d+1, d], mean weights and covariance weights (cached)."""
    lam = a * a * (d + kappa) - d
    if d + lam <= 0.0:
        raise ValueError(f"unscented parameters give d + lambda = {d + lam:.3g} <= 0 (d={d}, alpha={a}, "
                         f"kappa={kappa}); increase alpha or kappa")
    scale = np.sqrt(d + lam)
    xi = np.vstack([np.zeros(d), scale * np.eye(d), -scale * np.eye(d)])
    w_m = np.full(2 * d + 1, 0.5 / (d + lam))
    w_m[0] = lam / (d + lam)
    w_c = w_m.copy()
    w_c[0] += 1.0 - a * a + beta
    for array in (xi, w_m, w_c):
        array.setflags(write=False)
    return xi, w_m, w_c


@dataclass(frozen=True)
class Unscented:
    """Unscented moment matching with spread alpha, prior-knowledge beta and kappa."""

    alpha: float = 1.0
    beta: float = 0.0
    kappa: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"Unscented alpha must be > 0, got {self.alpha!r}")
        if not (np.isfinite(self.beta) and np.isfinite(self.kappa)):
            raise ValueError(f"Unscented beta and kappa must be finite, got {self.beta!r}, {self.kappa!r}")

    def rule(self, d: int):
        """Unit points and (mean, covariance) weights for dimension d."""
        return unscented_rule(d, float(self.alpha), float(self.beta), float(self.kappa))

    def moments(self, g, m, P, jacobian=None):
        """Moments of g under N(m, P) from this rule's points (jacobian unused)."""
        return weighted_moments(g, m, P, *self.rule(m.shape[0]))
