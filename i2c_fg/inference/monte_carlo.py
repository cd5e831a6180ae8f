"""Monte Carlo moment matching with a fixed, seeded set of standard-normal samples.

The same N unit samples (drawn once per dimension from ``seed``) are reused at
every call, so an E-step is a deterministic function of its inputs
(common random numbers) and results reproduce exactly given the seed.

The unit samples are standardised (moment-matched): shifted to sample mean 0
and whitened to sample covariance I. Then the samples x_i = m + L xi_i have
exactly the belief's mean and covariance, so Monte Carlo is exact for affine
functions like the other backends, and its error on nonlinear ones comes from
the higher moments only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .quadrature import weighted_moments


@lru_cache(maxsize=32)
def monte_carlo_rule(d: int, samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    if samples <= d:
        raise ValueError(f"MonteCarlo needs more samples than dimensions to standardise them, got {samples} <= {d}")
    xi = np.random.default_rng(seed).standard_normal((samples, d))
    xi -= xi.mean(axis=0)
    L = np.linalg.cholesky(xi.T @ xi / samples)
    xi = np.linalg.solve(L, xi.T).T
    w = np.full(samples, 1.0 / samples)
    xi.setflags(write=False)
    w.setflags(write=False)
    return xi, w


@dataclass(frozen=True)
class MonteCarlo:
    """Moments from ``samples`` seeded samples (weights 1/N, centred deviations)."""

    samples: int = 1000
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.samples, bool) or not isinstance(self.samples, (int, np.integer)) or self.samples < 2:
            raise ValueError(f"MonteCarlo samples must be an integer >= 2, got {self.samples!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"MonteCarlo seed must be an integer, got {self.seed!r}")

    def rule(self, d: int):
        """Unit points and (mean, covariance) weights for dimension d."""
        xi, w = monte_carlo_rule(d, int(self.samples), int(self.seed))
        return xi, w, w

    def moments(self, g, m, P, jacobian=None):
        """Moments of g under N(m, P) from this rule's points (jacobian unused)."""
        return weighted_moments(g, m, P, *self.rule(m.shape[0]))
