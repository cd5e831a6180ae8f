"""Covariance control: the closed-loop state law of a stochastic linear policy, its terminal KL to the
target, its expected control energy, and the schedules that anneal the terminal distribution.

A policy u_t = K_t x_t + k_t + eps_t, eps_t ~ N(0, Sigma_pi,t), run from x_0 ~ N(m_0, P_0) through the
task's true dynamics with process noise eta_t ~ N(0, Sigma_eta,t). On affine dynamics without action
limits the state law is Gaussian and propagates exactly:

    mu_{t+1}    = (A + B K_t) mu_t + B k_t + a
    Sigma_{t+1} = (A + B K_t) Sigma_t (A + B K_t)^T + B Sigma_pi,t B^T + Sigma_eta,t

Otherwise it is moment-matched by a backend on the joint [x_t; eps_t] ~ N([mu_t; 0], blkdiag(Sigma_t,
Sigma_pi,t)) through g(x, eps) = f_t(x, sat(K_t x + k_t + eps)), plus Sigma_eta,t.

The expected energy of step t splits into the mean action, the feedback's spread and the injected noise:

    E[u_t^T R u_t] = v_t^T R v_t + tr(R K_t Sigma_t K_t^T) + tr(R Sigma_pi,t),   v_t = K_t mu_t + k_t

and the distance to the target is the Gaussian KL divergence

    KL(N_c || N*) = 1/2 [tr(Sigma*^-1 Sigma_c) + (mu* - mu_c)^T Sigma*^-1 (mu* - mu_c) - d
                         + ln det Sigma* - ln det Sigma_c].

The E-step with a terminal distribution (:func:`terminal_estep`): the forward filter of the graph
without it gives the prediction N(m, P) of x_T; the terminal marginal is set to
p(x_T) ∝ p*(x_T) p_fwd(x_T)^beta, S_T = (Sigma*^-1 + beta P^-1)^-1, s_T = S_T (Sigma*^-1 mu* + beta P^-1 m),
and the covariance-form RTS sweep runs unchanged from (s_T, S_T). This is exact for every beta, also when
S_T is wider than P in some direction, where the factor form of the terminal distribution (negative
information, see :mod:`i2c_fg.factors.terminal`) cannot be eliminated in square-root form. Annealing
widens the terminal marginal at every iteration (the fixed point Sigma_T = (1 - beta) Sigma* grows as beta
falls), so the annealed version needs this form.

Annealing (the nonlinear case): EM iteration i (1-based) uses p(x_T) ∝ p*(x_T) p_fwd(x_T)^beta_i with
beta_i from a schedule: :class:`HarmonicBeta` beta_i = 1 / i (the prediction covariance scaled by i,
i.e. the temperature rising linearly; the team's recommendation), :class:`LinearBeta` beta falling
linearly from 1 to a floor, :class:`FixedBeta` (beta = 0: the exact linear version). A fixed beta > 0
has the fixed point Sigma_T = (1 - beta) Sigma*, a KL floor of about d beta^2 / 4.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from . import _checks
from .estep import Forward, Posterior, forward, rts
from .gaussian import Gaussian, NotPositiveDefinite, NumericalError, cho_solve, cholesky, symmetrize
from .graph import ControlGraph
from .inference import checked_moments
from .policy import LinearGaussianPolicy

# --- the metric -----------------------------------------------------------------------------------


def kl_gaussian(p: Gaussian, q: Gaussian) -> float:
    """KL(p || q) of two Gaussians of the same dimension with positive definite covariances (nats)."""
    for name, g in (("p", p), ("q", q)):
        if not isinstance(g, Gaussian):
            raise ValueError(f"{name} must be an i2c_fg.Gaussian, got {type(g).__name__}")
    if p.dim != q.dim:
        raise ValueError(f"p and q must have the same dimension, got {p.dim} and {q.dim}")
    factors = []
    for name, g in (("p", p), ("q", q)):
        try:
            factors.append(cholesky(g.cov))
        except NotPositiveDefinite:
            raise ValueError(f"{name} cov must be positive definite for a finite KL divergence") from None
    Lp, Lq = factors
    diff = q.mean - p.mean
    trace = float(np.trace(cho_solve(Lq, p.cov)))
    mahalanobis = float(diff @ cho_solve(Lq, diff))
    log_det = 2.0 * float(np.sum(np.log(np.diag(Lq))) - np.sum(np.log(np.diag(Lp))))
    return 0.5 * (trace + mahalanobis - p.dim + log_det)


# --- the closed-loop law --------------------------------------------------------------------------


class ClosedLoop(NamedTuple):
    """The closed-loop state law N(mean_t, cov_t), t = 0..T: mean [T+1, dx], cov [T+1, dx, dx]."""

    mean: np.ndarray
    cov: np.ndarray

    @property
    def terminal(self) -> Gaussian:
        return Gaussian(self.mean[-1], self.cov[-1])


def closed_loop(task, policy, backend=None) -> ClosedLoop:
    """The law of x_t under ``policy`` (a LinearGaussianPolicy: K, k, cov) from the task's x_0 prior
    through its true dynamics with process noise: exact on affine dynamics without action limits,
    otherwise moment-matched by ``backend`` (a MomentMatcher; required then)."""
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    K, k, Spi = (np.asarray(a, dtype=np.float64) for a in (policy.K, policy.k, policy.cov))
    if K.shape != (T, du, dx):
        raise ValueError(f"policy must have horizon {T}, dim_u {du}, dim_x {dx}; got K of shape {list(K.shape)}")
    noise = np.broadcast_to(task.dynamics.noise(T), (T, dx, dx))
    exact = task.dynamics.affine(T) if task.action_limits is None else None
    if exact is None and backend is None:
        raise ValueError(f"task {task.name!r} is nonlinear or saturates its actions: closed_loop needs a backend")
    mean, cov = np.empty((T + 1, dx)), np.empty((T + 1, dx, dx))
    mean[0], cov[0] = task.x0.mean, task.x0.cov
    for t in range(T):
        if exact is not None:
            F, c = exact[0][t], exact[1][t]
            A, B = F[:, :dx], F[:, dx:]
            Acl = A + B @ K[t]
            mean[t + 1] = Acl @ mean[t] + B @ k[t] + c
            cov[t + 1] = symmetrize(Acl @ cov[t] @ Acl.T + B @ Spi[t] @ B.T + noise[t])
        else:
            g = _closed_loop_step(task, K[t], k[t], t)
            joint_mean = np.concatenate([mean[t], np.zeros(du)])
            joint_cov = np.zeros((dx + du, dx + du))
            joint_cov[:dx, :dx], joint_cov[dx:, dx:] = cov[t], Spi[t]
            mu, S, _ = checked_moments(backend, g, joint_mean, joint_cov, "closed loop", t, dx)
            mean[t + 1], cov[t + 1] = mu, symmetrize(S + noise[t])
    return ClosedLoop(mean, cov)


def _closed_loop_step(task, K: np.ndarray, k: np.ndarray, t: int):
    dx = task.dim_x

    def g(z: np.ndarray) -> np.ndarray:
        x, eps = z[:, :dx], z[:, dx:]
        return task.transition(x, x @ K.T + k + eps, t)

    return g


def terminal_kl(task, policy, backend=None) -> float:
    """KL(closed-loop x_T || task.terminal_distribution) of ``policy`` (see :func:`closed_loop`)."""
    if task.terminal_distribution is None:
        raise ValueError(f"task {task.name!r} has no terminal_distribution")
    return kl_gaussian(closed_loop(task, policy, backend).terminal, task.terminal_distribution)


class ControlEnergy(NamedTuple):
    """E[u_t^T R u_t] per step [T], split into the mean action, the feedback and the injected noise."""

    mean: np.ndarray
    feedback: np.ndarray
    injected: np.ndarray

    @property
    def per_step(self) -> np.ndarray:
        return self.mean + self.feedback + self.injected

    @property
    def total(self) -> float:
        return float(np.sum(self.per_step))


def control_energy(law: ClosedLoop, policy, R: np.ndarray) -> ControlEnergy:
    """The expected energy of ``policy`` under the state law ``law`` (module docstring); R [du, du] PSD.
    (With action limits this is the energy of the commanded action.)"""
    K, k, Spi = policy.K, policy.k, policy.cov
    R = _checks.as_float_array("R", R)
    if R.shape != (K.shape[1], K.shape[1]):
        raise ValueError(f"R must have shape [{K.shape[1]}, {K.shape[1]}], got shape {list(R.shape)}")
    _checks.symmetric_psd("R", R, definite=False)
    v = np.einsum("tux,tx->tu", K, law.mean[:-1]) + k
    KS = K @ law.cov[:-1]
    return ControlEnergy(np.einsum("tu,uv,tv->t", v, R, v), np.einsum("uv,tvx,tux->t", R, KS, K),
                         np.einsum("uv,tvu->t", R, Spi))


# --- the E-step with a terminal distribution -------------------------------------------------------


def terminal_estep(graph: ControlGraph, backend=None) -> tuple[Posterior, Forward]:
    """One E-step of a graph with a terminal distribution (module docstring): forward filter without it,
    terminal marginal set to the tempered target, covariance-form RTS. Returns the posterior (its
    controller the conditional p(u_t | x_t) of the smoothed joints, its log-likelihood that of the stage
    costs) and the forward messages of the graph without the terminal distribution, with (s_T, S_T) as
    their terminal belief."""
    family = graph.terminal_distribution
    if family is None:
        raise ValueError("graph has no terminal distribution: use i2c_fg.estep.estep")
    rest = graph.without_terminal_distribution()
    fwd = forward(rest, backend)
    try:
        target = family.posterior(fwd.terminal_mean, fwd.terminal_cov)
    except NotPositiveDefinite:
        raise NumericalError("the forward prediction of x_T is not positive definite", time_step=graph.horizon) \
            from None
    fwd = fwd._replace(terminal_mean=target.mean, terminal_cov=target.cov)
    mean, cov = rts(fwd)
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise NumericalError("non-finite values in the smoothed marginals")
    try:
        controller = LinearGaussianPolicy.from_joint(mean, cov, graph.dim_x)
    except (NotPositiveDefinite, ValueError) as error:
        raise NumericalError(f"the posterior controller is not valid: {error}") from None
    expected = np.zeros(graph.horizon + 1)
    for cost in rest.costs:  # stage costs only: a terminal distribution excludes a terminal cost
        steps = np.asarray(cost.steps)
        m, c = mean[steps], cov[steps]
        if cost.on_state:
            m, c = m[:, : graph.dim_x], c[:, : graph.dim_x, : graph.dim_x]
        expected[steps] += cost.expected_cost(m, c, backend)
    posterior = Posterior(mean, cov, target, expected, fwd.log_likelihood, rest.cost_rank, controller)
    return posterior, fwd


# --- the annealing schedules ------------------------------------------------------------------------


class BetaSchedule(Protocol):
    """beta_i for EM iteration i (1-based), in [0, 1]."""

    def __call__(self, iteration: int) -> float: ...


@dataclass(frozen=True)
class HarmonicBeta:
    """beta_i = 1 / i: the forward prediction's covariance inflated by i at iteration i."""

    def __call__(self, iteration: int) -> float:
        return 1.0 / _checks.positive_int("iteration", iteration)


@dataclass(frozen=True)
class LinearBeta:
    """beta falls linearly from 1 at iteration 1 to ``floor`` at iteration ``iterations``, then stays there."""

    iterations: int
    floor: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "iterations", _checks.positive_int("iterations", self.iterations, minimum=2))
        floor = float(self.floor)
        if not (np.isfinite(floor) and 0.0 <= floor < 1.0):
            raise ValueError(f"floor must be a number in [0, 1), got {self.floor!r}")
        object.__setattr__(self, "floor", floor)

    def __call__(self, iteration: int) -> float:
        i = _checks.positive_int("iteration", iteration)
        return max(self.floor, 1.0 - (1.0 - self.floor) * (i - 1) / (self.iterations - 1))


@dataclass(frozen=True)
class FixedBeta:
    """beta_i = beta for every iteration (beta = 0: the target itself, the exact linear version)."""

    beta: float = 0.0

    def __post_init__(self) -> None:
        beta = float(self.beta)
        if not (np.isfinite(beta) and 0.0 <= beta <= 1.0):
            raise ValueError(f"beta must be a number in [0, 1], got {self.beta!r}")
        object.__setattr__(self, "beta", beta)

    def __call__(self, iteration: int) -> float:
        return self.beta

