"""Dynamics factors p(x_{t+1} | x_t, u_t) = N(x_{t+1}; f_t(x_t, u_t), Sigma_eta,t).

A between factor on (X(t), U(t)) and X(t+1). Affine dynamics are exact;
nonlinear ones are linearised statistically at the filtered belief of tau_t,
x_{t+1} = F tau_t + c + N(0, Omega + Sigma_eta). With Sigma_eta = 0
(deterministic, or certainty-equivalent planning) the GTSAM factor is a hard
constraint.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import U, X

from .linear import LinearGaussian, jacobian_factor


@dataclass(frozen=True)
class DynamicsFactor:
    """The T dynamics factors. noise: Sigma_eta [T, dx, dx]; affine: exact (F, c, 0) or None."""

    dynamics: object
    noise: np.ndarray
    affine: LinearGaussian | None

    @classmethod
    def from_dynamics(cls, dynamics, horizon: int, stochastic: bool = True) -> DynamicsFactor:
        dx = dynamics.dim_x
        noise = np.asarray(dynamics.noise(horizon)) if stochastic else np.zeros((horizon, dx, dx))
        noise = np.ascontiguousarray(np.broadcast_to(noise, (horizon, dx, dx)))
        exact = dynamics.affine(horizon)
        affine = None
        if exact is not None:
            F, c = exact
            affine = LinearGaussian(np.ascontiguousarray(F), c, np.zeros((horizon, dx, dx)))
        return cls(dynamics, noise, affine)

    def function(self, t: int):
        """g(tau [N, d]) = f_t(x, u), carrying the model's Jacobian (g.jacobian) when it has one."""
        f, dx = self.dynamics, self.dynamics.dim_x

        def g(tau):
            return f(tau[:, :dx], tau[:, dx:], t)

        jacobian = getattr(f, "jacobian", None)
        g.jacobian = None if jacobian is None else (lambda tau: jacobian(tau[:, :dx], tau[:, dx:])[0])
        return g

    def moments(self, t: int, mean: np.ndarray, cov: np.ndarray, backend):
        """(mu, S, C) of f_t(x, u) under the belief N(mean, cov) of tau_t (nonlinear dynamics)."""
        from ..inference import checked_moments

        return checked_moments(backend, self.function(t), mean, cov, "dynamics", t, self.noise.shape[-1])

    def linearize(self, t: int, mean: np.ndarray, cov: np.ndarray, backend) -> LinearGaussian:
        """(F, c, Omega) of step t at the filtered belief N(mean, cov) of tau_t."""
        if self.affine is not None:
            return LinearGaussian(self.affine.H[t], self.affine.b[t], self.affine.Omega[t])
        from ..inference import statistical_linearization

        return statistical_linearization(backend, self.function(t), mean, cov, "dynamics", t,
                                         self.noise.shape[-1])

    def to_gtsam(self, t: int, lin: LinearGaussian) -> gtsam.JacobianFactor:
        """x_{t+1} - F_x x_t - F_u u_t - c ~ N(0, Omega + Sigma_eta)."""
        dx = self.noise.shape[-1]
        return jacobian_factor([X(t), U(t), X(t + 1)], [-lin.H[:, :dx], -lin.H[:, dx:], np.eye(dx)],
                               lin.b, lin.Omega + self.noise[t])
