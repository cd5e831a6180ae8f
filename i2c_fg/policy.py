"""Time-varying linear Gaussian policies.

    pi_t(u | x) = N(u; K_t x + k_t, Sigma_pi,t)

The posterior controller of an E-step is read off the smoothed joint marginal
of tau_t = [x_t; u_t]:

    K_t = Sigma_ux Sigma_xx^-1,   k_t = mu_u - K_t mu_x,   Sigma_pi,t = Sigma_uu - K_t Sigma_xu

The same object is the control prior p(u_t | x_t) of the next EM iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _checks
from .gaussian import psd_solve_batched, symmetrize


@dataclass(frozen=True)
class LinearGaussianPolicy:
    """u_t ~ N(K_t x + k_t, cov_t) for t = 0..T-1.

    K: [T, du, dx]; k: [T, du]; cov: [T, du, du], symmetric positive definite.
    """

    K: np.ndarray
    k: np.ndarray
    cov: np.ndarray

    def __post_init__(self) -> None:
        K = _checks.as_float_array("K", self.K)
        if K.ndim != 3:
            raise ValueError(f"K must have shape [T, du, dx], got shape {list(K.shape)}")
        T, du, dx = K.shape
        k = _checks.stacked("k", self.k, (du,), T)
        cov = _checks.stacked("cov", self.cov, (du, du), T)
        _checks.symmetric_psd("cov", cov, definite=True)
        for name, value in (("K", K), ("k", np.ascontiguousarray(k)), ("cov", np.ascontiguousarray(cov))):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def open_loop(cls, mean: np.ndarray, cov: np.ndarray, horizon: int, dim_x: int) -> "LinearGaussianPolicy":
        """u_t ~ N(mean_t, cov_t) independent of x; mean [du] or [T, du], cov [du, du] or [T, du, du]."""
        T = _checks.positive_int("horizon", horizon)
        mean = _checks.as_float_array("control mean", mean)
        du = mean.shape[-1]
        mean = _checks.stacked("control mean", mean, (du,), T)
        cov = _checks.stacked("control cov", cov, (du, du), T)
        return cls(np.zeros((T, du, dim_x)), mean, cov)

    @classmethod
    def from_joint(cls, mean: np.ndarray, cov: np.ndarray, dim_x: int) -> "LinearGaussianPolicy":
        """The conditional p(u_t | x_t) of joint marginals N(mean_t, cov_t) of [x_t; u_t].

        mean: [T, dx+du]; cov: [T, dx+du, dx+du].
        """
        dx = dim_x
        Sxx, Sxu, Suu = cov[:, :dx, :dx], cov[:, :dx, dx:], cov[:, dx:, dx:]
        K = np.swapaxes(psd_solve_batched(Sxx, Sxu), 1, 2)  # (Sxx^-1 Sxu)^T = Sux Sxx^-1
        k = mean[:, dx:] - np.einsum("tux,tx->tu", K, mean[:, :dx])
        Spi = symmetrize(Suu - K @ Sxu)
        return cls(K, k, Spi)

    @property
    def horizon(self) -> int:
        return self.K.shape[0]

    @property
    def dim_u(self) -> int:
        return self.K.shape[1]

    @property
    def dim_x(self) -> int:
        return self.K.shape[2]

    def __call__(self, t: int, x: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The action at time t for x [dx] or a batch [N, dx]: the mean, or a sample when rng is given."""
        x = np.asarray(x, dtype=np.float64)
        u = x @ self.K[t].T + self.k[t]
        if rng is not None:
            L = np.linalg.cholesky(self.cov[t])
            u = u + rng.standard_normal(u.shape) @ L.T
        return u
