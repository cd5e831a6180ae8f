"""Cost factors p(z*_t | x_t, u_t, alpha) = N(z*_t; h_t(x_t, u_t), (alpha Theta_t)^-1).

A Gaussian measurement of the target z*_t on (X(t), U(t)) whose likelihood
is exp(-alpha C_t / 2). Held in whitened coordinates (see
:class:`~i2c_fg.factors.linear.WhitenedMeasurement`). With h = None (z = [x; u])
the factor is exactly affine; otherwise it is linearised statistically at the
forward belief of tau_t.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import U, X

from .linear import LinearGaussian, WhitenedMeasurement, jacobian_factor


@dataclass(frozen=True)
class CostFactor:
    """The T stage-cost factors of a task.

    measurement: whitened targets and weights; h: None or batched h(x, u) -> [N, dz];
    dim_x: splits tau = [x; u]; affine: the exact linear form when h is None.
    """

    measurement: WhitenedMeasurement
    h: Callable[[np.ndarray, np.ndarray], np.ndarray] | None
    dim_x: int
    affine: LinearGaussian | None

    @classmethod
    def from_cost(cls, cost, horizon: int, dim_x: int, dim_u: int) -> CostFactor:
        targets, weights = cost.targets(horizon)
        m = WhitenedMeasurement.from_weights(np.asarray(targets), np.asarray(weights))
        affine = None
        if cost.h is None:
            T, r, _ = m.E.shape
            affine = LinearGaussian(m.E, np.zeros((T, r)), np.zeros((T, r, r)))
        return cls(m, cost.h, dim_x, affine)

    def function(self, t: int) -> Callable[[np.ndarray], np.ndarray]:
        """g(tau [N, d]) = E_t h(x, u), the whitened measurement function of step t."""
        E, dx, h = self.measurement.E[t], self.dim_x, self.h
        return lambda tau: h(tau[:, :dx], tau[:, dx:]) @ E.T

    def moments(self, t: int, mean: np.ndarray, cov: np.ndarray, backend):
        """(mu, S, C) of the whitened measurement of step t under N(mean, cov) of tau_t (nonlinear h)."""
        from ..inference import checked_moments

        return checked_moments(backend, self.function(t), mean, cov, "cost", t, self.measurement.E.shape[1])

    def linearize(self, t: int, mean: np.ndarray, cov: np.ndarray, backend) -> LinearGaussian:
        """(H, b, Omega) of step t at the belief N(mean, cov) of tau_t."""
        if self.affine is not None:
            return LinearGaussian(self.affine.H[t], self.affine.b[t], self.affine.Omega[t])
        from ..inference import statistical_linearization

        return statistical_linearization(backend, self.function(t), mean, cov, "cost", t,
                                         self.measurement.E.shape[1])

    def expected_cost(self, mean: np.ndarray, cov: np.ndarray, backend) -> np.ndarray:
        """E_q[C_t] under the marginals N(mean_t, cov_t) of tau_t: [T] (cost units)."""
        if self.affine is not None:
            return self.measurement.expected_cost(self.affine, mean, cov)
        rule = getattr(backend, "rule", None)
        if rule is not None:  # point-set backends: every step in one batched call of h
            from ..inference.quadrature import expected_squared_distance

            dx, E, h = self.dim_x, self.measurement.E, self.h

            def g_all(X):
                T, n, d = X.shape
                Z = np.asarray(h(X[..., :dx].reshape(T * n, dx), X[..., dx:].reshape(T * n, d - dx)))
                return np.einsum("trz,tnz->tnr", E, Z.reshape(T, n, -1))

            return expected_squared_distance(g_all, self.measurement.target, mean, cov, *rule(mean.shape[1]))
        lins = [self.linearize(t, mean[t], cov[t], backend) for t in range(mean.shape[0])]
        lin = LinearGaussian(*(np.stack(parts) for parts in zip(*lins)))
        return self.measurement.expected_cost(lin, mean, cov)

    def to_gtsam(self, t: int, lin: LinearGaussian, alpha: float) -> gtsam.JacobianFactor:
        """H_x x_t + H_u u_t - (y*_t - b) ~ N(0, Omega + I / alpha)."""
        dx = self.dim_x
        r = lin.b.shape[0]
        cov = lin.Omega + np.eye(r) / alpha
        return jacobian_factor([X(t), U(t)], [lin.H[:, :dx], lin.H[:, dx:]],
                               self.measurement.target[t] - lin.b, cov)
