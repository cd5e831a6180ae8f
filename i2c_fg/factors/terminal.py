"""Terminal cost factor p(z*_T | x_T, alpha) = N(z*_T; h_T(x_T), (alpha Theta_T)^-1) on X(T).

The same whitened measurement as a stage cost, on the final state only. Its
update shapes the smoothed trajectory through the backward pass in every
backend (the original research code lost it in its quadrature path).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from .linear import LinearGaussian, WhitenedMeasurement, jacobian_factor


@dataclass(frozen=True)
class TerminalFactor:
    """One measurement of z*_T from h_T(x_T) (None: z_T = x_T) with weight Theta_T."""

    measurement: WhitenedMeasurement  # time axis of length 1
    h: Callable[[np.ndarray], np.ndarray] | None
    horizon: int
    affine: LinearGaussian | None

    @classmethod
    def from_cost(cls, cost, horizon: int) -> TerminalFactor | None:
        if not cost.has_terminal:
            return None
        m = WhitenedMeasurement.from_weights(cost.terminal_target[None], cost.terminal_weight[None])
        affine = None
        if cost.terminal_h is None:
            _, r, _ = m.E.shape
            affine = LinearGaussian(m.E[0], np.zeros(r), np.zeros((r, r)))
        return cls(m, cost.terminal_h, horizon, affine)

    def function(self) -> Callable[[np.ndarray], np.ndarray]:
        E, h = self.measurement.E[0], self.h
        return lambda x: h(x) @ E.T

    def linearize(self, mean: np.ndarray, cov: np.ndarray, backend) -> LinearGaussian:
        """(H, b, Omega) at the belief N(mean, cov) of x_T."""
        if self.affine is not None:
            return self.affine
        from ..inference import statistical_linearization

        return statistical_linearization(backend, self.function(), mean, cov, "terminal cost",
                                         self.horizon, self.measurement.E.shape[1])

    def expected_cost(self, mean: np.ndarray, cov: np.ndarray, backend) -> float:
        """E_q[C_T] under N(mean, cov) of x_T."""
        lin = self.linearize(mean, cov, backend)
        stacked = LinearGaussian(lin.H[None], lin.b[None], lin.Omega[None])
        return float(self.measurement.expected_cost(stacked, mean[None], cov[None])[0])

    def to_gtsam(self, lin: LinearGaussian, alpha: float) -> gtsam.JacobianFactor:
        r = lin.b.shape[0]
        return jacobian_factor([X(self.horizon)], [lin.H], self.measurement.target[0] - lin.b,
                               lin.Omega + np.eye(r) / alpha)
