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

from . import _checks, kernels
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
    def _of(cls, K: np.ndarray, k: np.ndarray, cov: np.ndarray) -> LinearGaussianPolicy:
        """The policy of arrays the library computed (float64, C-contiguous, writeable, of the right shapes,
        and given up by the caller: they become the policy's own, read-only): the constructor's checks in one
        compiled pass (finite, symmetric, positive definite); on a failure the constructor runs and raises
        its error."""
        if not kernels.all_valid(K.reshape(-1), k.reshape(-1), cov, _checks.SYMMETRY_TOL):
            return cls(K, k, cov)
        policy = object.__new__(cls)
        for name, value in (("K", K), ("k", k), ("cov", cov)):
            value.setflags(write=False)
            object.__setattr__(policy, name, value)
        return policy

    @classmethod
    def open_loop(cls, mean: np.ndarray, cov: np.ndarray, horizon: int, dim_x: int) -> LinearGaussianPolicy:
        """u_t ~ N(mean_t, cov_t) independent of x; mean [du] or [T, du], cov [du, du] or [T, du, du]."""
        T = _checks.positive_int("horizon", horizon)
        mean = _checks.as_float_array("control mean", mean)
        du = mean.shape[-1]
        mean = _checks.stacked("control mean", mean, (du,), T)
        cov = _checks.stacked("control cov", cov, (du, du), T)
        return cls(np.zeros((T, du, dim_x)), mean, cov)

    @staticmethod
    def conditional_of_joint(mean: np.ndarray, cov: np.ndarray, dim_x: int):
        """(K [T, du, dx], k [T, du], Sigma [T, du, du]) of p(u_t | x_t) from joint marginals of [x_t; u_t]:
        K = Sigma_ux Sigma_xx^-1, k = mu_u - K mu_x, Sigma = Sigma_uu - K Sigma_xu (the Schur complement).

        mean: [T, dx+du]; cov: [T, dx+du, dx+du]. Raises NotPositiveDefinite when a Sigma_xx is not.
        """
        dx = dim_x
        Sxx, Sxu, Suu = cov[:, :dx, :dx], cov[:, :dx, dx:], cov[:, dx:, dx:]
        K = np.swapaxes(psd_solve_batched(Sxx, Sxu), 1, 2)  # (Sxx^-1 Sxu)^T = Sux Sxx^-1
        k = mean[:, dx:] - np.einsum("tux,tx->tu", K, mean[:, :dx])
        return K, k, symmetrize(Suu - K @ Sxu)

    @classmethod
    def from_joint(cls, mean: np.ndarray, cov: np.ndarray, dim_x: int) -> LinearGaussianPolicy:
        """The conditional p(u_t | x_t) of joint marginals N(mean_t, cov_t) of [x_t; u_t] (see
        :meth:`conditional_of_joint`). mean: [T, dx+du]; cov: [T, dx+du, dx+du]."""
        return cls(*cls.conditional_of_joint(mean, cov, dim_x))

    @property
    def horizon(self) -> int:
        return self.K.shape[0]

    @property
    def dim_u(self) -> int:
        return self.K.shape[1]

    @property
    def dim_x(self) -> int:
        return self.K.shape[2]

    def gaussian_prior(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As a control prior: the time-stacked (K, k, cov), the same for every belief."""
        return self.K, self.k, self.cov

    def __call__(self, t: int, x: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The action at time t for x [dx] or a batch [N, dx]: the mean, or a sample when rng is given.

        Raises ValueError for t outside 0..T-1 or x of another state dimension.
        """
        x = _checked_call(t, x, self.horizon, self.dim_x)
        u = x @ self.K[t].T + self.k[t]
        if rng is not None:
            u = u + rng.standard_normal(u.shape) @ np.linalg.cholesky(self.cov[t]).T
        return u


@dataclass(frozen=True)
class ExpertPolicy:
    """The expert controller: closed loop where the plan is trusted, open loop elsewhere.

        pi_t(u | x) = p_CL(x) N(u; K_t x + k_t, Sigma_pi,t) + (1 - p_CL(x)) N(u; mu_u,t, Sigma_u,t)
        p_CL(x) = exp(-d(x) / 2),   d(x) = (x - mu_x,t)^T Sigma_x,t^-1 (x - mu_x,t)

    with (mu_x, Sigma_x) the planned state marginal; for two degrees of freedom
    exp(-d/2) is the chi-square tail probability of the distance.

    closed_loop: the posterior conditional; open_loop: the posterior u-marginals
    (K = 0); state_mean [T, dx], state_cov [T, dx, dx] (positive definite).
    """

    closed_loop: LinearGaussianPolicy
    open_loop: LinearGaussianPolicy
    state_mean: np.ndarray
    state_cov: np.ndarray

    def __post_init__(self) -> None:
        T, dx = self.closed_loop.horizon, self.closed_loop.dim_x
        mean = _checks.stacked("state_mean", self.state_mean, (dx,), T)
        cov = _checks.stacked("state_cov", self.state_cov, (dx, dx), T)
        whiten, info = kernels.whitening_stack(*kernels.contiguous(cov))
        if info != 0:
            raise ValueError("state_cov must be symmetric positive definite")
        object.__setattr__(self, "state_mean", np.ascontiguousarray(mean))
        object.__setattr__(self, "state_cov", np.ascontiguousarray(cov))
        # whitening L_t^-1, formed once for all t (weight() is called at every step of every E-step)
        object.__setattr__(self, "_whiten", whiten)

    @classmethod
    def _of(cls, closed_loop: LinearGaussianPolicy, open_loop: LinearGaussianPolicy, state_mean: np.ndarray,
            state_cov: np.ndarray) -> ExpertPolicy:
        """The expert of policies and marginals the library computed (the marginals float64, C-contiguous,
        writeable, of the right shapes, given up by the caller): only the whitening the constructor forms;
        when it fails the constructor runs and raises its error."""
        whiten, info = kernels.whitening_stack(state_cov)
        if info != 0:
            return cls(closed_loop, open_loop, state_mean, state_cov)
        expert = object.__new__(cls)
        for name, value in (("closed_loop", closed_loop), ("open_loop", open_loop), ("state_mean", state_mean),
                            ("state_cov", state_cov), ("_whiten", whiten)):
            object.__setattr__(expert, name, value)
        return expert

    @property
    def horizon(self) -> int:
        return self.closed_loop.horizon

    @property
    def dim_x(self) -> int:
        return self.closed_loop.dim_x

    @property
    def dim_u(self) -> int:
        return self.closed_loop.dim_u

    def weight(self, t: int, x: np.ndarray) -> np.ndarray:
        """p_CL for x [dx] (a float) or a batch [N, dx] (-> [N])."""
        x = np.asarray(x, dtype=np.float64)
        w = (np.atleast_2d(x) - self.state_mean[t]) @ self._whiten[t].T
        p = np.exp(-0.5 * np.einsum("ni,ni->n", w, w))
        return p if x.ndim == 2 else float(p[0])

    def gaussian_prior(self) -> None:
        """Belief-dependent: the E-step forms the Gaussian at each forward mean (gaussian_at)."""
        return None

    def gaussian_at(self, t: int, m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mixture moment-matched as u = K x + k + N(0, Sigma) with p_CL fixed at p_CL(m):

            K = p K_t,  k = p k_t + (1 - p) mu_u,t,
            Sigma = p Sigma_pi + (1 - p) Sigma_u + p (1 - p) delta delta^T,  delta = K_t m + k_t - mu_u,t
        """
        p = self.weight(t, m)
        K, k, S_cl = self.closed_loop.K[t], self.closed_loop.k[t], self.closed_loop.cov[t]
        mu_u, S_ol = self.open_loop.k[t], self.open_loop.cov[t]
        delta = K @ m + k - mu_u
        cov = p * S_cl + (1.0 - p) * S_ol + p * (1.0 - p) * np.outer(delta, delta)
        return p * K, p * k + (1.0 - p) * mu_u, cov

    def __call__(self, t: int, x: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The mixture's mean action at time t for x [dx] or [N, dx], or a sample from the mixture with rng.

        Raises ValueError for t outside 0..T-1 or x of another state dimension.
        """
        x = _checked_call(t, x, self.horizon, self.dim_x)
        p = np.atleast_1d(self.weight(t, x))[:, None]
        closed = self.closed_loop(t, x, rng)
        opened = self.open_loop(t, x, rng)
        if rng is None:
            u = p * np.atleast_2d(closed) + (1.0 - p) * np.atleast_2d(opened)
        else:
            pick = rng.random(p.shape) < p
            u = np.where(pick, np.atleast_2d(closed), np.atleast_2d(opened))
        return u if x.ndim == 2 else u[0]


def _checked_call(t, x, horizon: int, dim_x: int) -> np.ndarray:
    """x as float64 after checking a policy call: t an integer in 0..T-1 (a negative t would silently index
    from the end), x of shape [dx] or [N, dx]."""
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 0 <= t < horizon:
        raise ValueError(f"t must be an integer time step in 0..{horizon - 1}, got {t!r}")
    x = np.asarray(x, dtype=np.float64)
    if x.ndim not in (1, 2) or x.shape[-1] != dim_x:
        raise ValueError(f"x must have shape [{dim_x}] or [N, {dim_x}], got shape {list(x.shape)}")
    return x
