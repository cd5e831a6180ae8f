"""Maximum-entropy iLQG with a KL bound per iteration (the trajectory step of guided policy search,
Levine & Abbeel 2014), planning with the process noise.

Each iteration solves, about the nominal (xbar, ubar) of the previous controller p_prev(u | x) and with the
linearised dynamics dx_{t+1} = F_t dtau_t + eta_t, eta_t ~ N(0, Sigma_eta), dx_0 ~ N(0, P_0),

    min_p  E_p[C(tau)]   s.t.   KL(p(tau) || p_prev(tau)) <= epsilon

through its Lagrangian dual: for a multiplier eta > 0 the maximum-entropy problem with the cost
C / eta - log p_prev(u | x) has the linear Gaussian solution

    p(u_t | x_t) = N(ubar_t + k_t + K_t dx_t, Sigma_t),   Sigma_t = eta Q~_uu,t^-1

where (K, k, Q~) is the Riccati sweep of :mod:`~i2c_fg.baselines._common` on the Gauss-Newton cost augmented by
eta (-log p_prev):  L_t += eta D_t^T Sigma_prev,t^-1 D_t,  D_t = [-K_prev,t  I]  (p_prev's mean is ubar + K_prev dx,
so its gradient term vanishes at the nominal). The trajectory KL under the shared dynamics is

    KL = sum_t E_{p(x_t)}[KL(p(u_t | x_t) || p_prev(u_t | x_t))]
       = 1/2 sum_t [tr(S'^-1 S) - du + log det S' - log det S + d_t^T S'^-1 d_t + tr(dK^T S'^-1 dK Sigma_x,t)],
    d_t = k_t + dK mu_x,t,   dK = K_t - K_prev,t,   S = Sigma_t,  S' = Sigma_prev,t

with the state marginals N(mu_x,t, Sigma_x,t) propagated through the linearised closed loop (Sigma_eta enters
here: this is the stochastic planning). KL decreases from infinity (eta -> 0, the iLQR step: as eta -> 0 the
gains tend to those of the unregularised Gauss-Newton sweep) to 0 (eta -> infinity, p = p_prev); eta is found by
bracketing and regula falsi (Illinois) on log eta, returning the smallest eta found with KL <= epsilon and
KL >= (1 - dual_tol) epsilon, or the lower end ``eta_min`` when even that step satisfies the bound (a loose
bound). The new mean controller is rolled out through the nonlinear model (noise free, actions as commanded,
saturated by the task) and its trajectory becomes the next nominal.

No line search and no box QP: the KL bound is the step size, and limits act through the saturating model.
"""

from __future__ import annotations

import numpy as np

from .. import _checks
from ..gaussian import NotPositiveDefinite, psd_solve_batched
from ..problem import Task
from ._common import (
    FD_STEP,
    BaselineResult,
    Expansion,
    Recorder,
    affine_policy,
    check_task,
    expand,
    finish,
    initial_guess,
    inverse,
    iterations_arg,
    riccati,
    rollout,
    total_cost,
)

#: The paper's per-iteration KL bounds.
KL_BOUNDS = {"pendulum": 0.07, "cartpole": 1.0, "double_cartpole": 0.75}


def trajectory_kl(F: np.ndarray, K: np.ndarray, k: np.ndarray, S: np.ndarray, K_prev: np.ndarray,
                  S_prev: np.ndarray, P0: np.ndarray, noise: np.ndarray) -> float:
    """KL(p || p_prev) of the module docstring, in deviation coordinates about the nominal.

    F [T, dx, dx+du]; K, K_prev [T, du, dx]; k [T, du]; S, S_prev [T, du, du]; P0 [dx, dx]; noise [T, dx, dx]."""
    T, du, dx = K.shape
    S_prev_inv = inverse(S_prev)
    logdet = lambda M: 2.0 * np.sum(np.log(np.diagonal(np.linalg.cholesky(M), axis1=1, axis2=2)), axis=1)
    # the state marginals under the new controller
    mu, Sigma = np.zeros((T, dx)), np.empty((T, dx, dx))
    m, P = np.zeros(dx), P0
    for t in range(T):
        mu[t], Sigma[t] = m, P
        A, B = F[t, :, :dx], F[t, :, dx:]
        Acl = A + B @ K[t]
        m = Acl @ m + B @ k[t]
        P = Acl @ P @ Acl.T + B @ S[t] @ B.T + noise[t]
        P = 0.5 * (P + P.T)
    dK = K - K_prev
    d = k + np.einsum("tux,tx->tu", dK, mu)
    terms = (np.einsum("tij,tji->t", S_prev_inv, S) - du + logdet(S_prev) - logdet(S)
             + np.einsum("ti,tij,tj->t", d, S_prev_inv, d)
             + np.einsum("tui,tuv,tvj,tji->t", dK, S_prev_inv, dK, Sigma))
    return float(0.5 * np.sum(terms))


class _Step:
    """The dual's inner problem at one nominal: eta -> (KL, sweep, Sigma)."""

    def __init__(self, ex: Expansion, K_prev: np.ndarray, S_prev: np.ndarray, P0: np.ndarray, noise: np.ndarray):
        T, du, dx = K_prev.shape
        D = np.concatenate([-K_prev, np.broadcast_to(np.eye(du), (T, du, du))], axis=2)
        self.prior_hessian = np.swapaxes(D, 1, 2) @ psd_solve_batched(S_prev, D)  # D^T S'^-1 D
        self.ex, self.K_prev, self.S_prev, self.P0, self.noise = ex, K_prev, S_prev, P0, noise

    def __call__(self, eta: float):
        ex = self.ex._replace(L=self.ex.L + eta * self.prior_hessian)
        try:
            sweep = riccati(ex)
        except NotPositiveDefinite:
            return np.inf, None, None
        S = eta * inverse(sweep.Quu)
        return trajectory_kl(ex.F, sweep.K, sweep.k, S, self.K_prev, self.S_prev, self.P0, self.noise), sweep, S


def _dual(step: _Step, epsilon: float, eta: float, eta_min: float, eta_max: float, tol: float,
          max_evaluations: int = 60):
    """The eta of the module docstring: (eta, KL, sweep, Sigma)."""
    evaluations = 0

    def at(e):
        nonlocal evaluations
        evaluations += 1
        return (e, *step(e))

    lo = hi = None  # lo: KL > epsilon (eta too small), hi: KL <= epsilon
    point = at(eta)
    if point[1] > epsilon:
        lo = point
        while hi is None:
            e = min(lo[0] * 10.0, eta_max)
            point = at(e)
            if point[1] <= epsilon:
                hi = point
            elif e >= eta_max:
                return point  # the bound cannot be met within eta_max
            else:
                lo = point
    else:
        hi = point
        while lo is None:
            if hi[0] <= eta_min:
                return hi  # loose: even the smallest eta satisfies the bound
            point = at(max(hi[0] / 10.0, eta_min))
            if point[1] > epsilon:
                lo = point
            else:
                hi = point
    if hi[1] >= (1.0 - tol) * epsilon:
        return hi
    # Illinois regula falsi on s = log eta, g(s) = log KL - log epsilon (KL = inf at lo: bisect)
    g = lambda p: np.log(max(p[1], 1e-300)) - np.log(epsilon)
    g_lo, g_hi, side = g(lo), g(hi), 0
    while evaluations < max_evaluations:
        s_lo, s_hi = np.log(lo[0]), np.log(hi[0])
        if np.isfinite(g_lo):
            s = s_hi - g_hi * (s_hi - s_lo) / (g_hi - g_lo)
            if not (min(s_lo, s_hi) < s < max(s_lo, s_hi)):
                s = 0.5 * (s_lo + s_hi)
        else:
            s = 0.5 * (s_lo + s_hi)
        point = at(float(np.exp(s)))
        if point[1] <= epsilon:
            hi, g_hi = point, g(point)
            if point[1] >= (1.0 - tol) * epsilon:
                return hi
            if side == 1:
                g_lo *= 0.5
            side = 1
        else:
            lo, g_lo = point, g(point)
            if side == -1:
                g_hi *= 0.5
            side = -1
    return hi


def me_ilqg(task: Task, kl_bound: float | None = None, iterations: int = 200, seed: int = 0,
            initial_actions: np.ndarray | None = None, progress: bool = False, *, initial_std: float = 2.0,
            noise_cov: np.ndarray | None = None, dual_tol: float = 1e-3, eta_min: float = 1e-16,
            eta_max: float = 1e16, fd_step: float = FD_STEP) -> BaselineResult:
    """ME-iLQG on ``task`` from N(initial_actions, initial_std^2 I) (default actions 0.01 N(0, I) from ``seed``).

    kl_bound: epsilon per iteration (default the paper's for the built-in swing-ups, see KL_BOUNDS);
    noise_cov: the Sigma_eta [dx, dx] or [T, dx, dx] to plan with (default the task's); dual_tol: relative
    tolerance of the dual search (KL in [(1 - dual_tol) epsilon, epsilon]); eta_min, eta_max: its range.
    history.cost: the noise-free cost of the mean controller's rollout; history.kl, history.eta: the dual's result.
    """
    task = check_task(task)
    if kl_bound is None:
        if task.name not in KL_BOUNDS:
            raise ValueError(f"kl_bound must be given for task {task.name!r} (defaults exist for "
                             f"{', '.join(sorted(KL_BOUNDS))})")
        kl_bound = KL_BOUNDS[task.name]
    epsilon = _checks.positive_float("kl_bound", kl_bound)
    iterations = iterations_arg(iterations)
    initial_std = _checks.positive_float("initial_std", initial_std)
    dual_tol = _checks.positive_float("dual_tol", dual_tol)
    if dual_tol >= 1.0:
        raise ValueError(f"dual_tol must be in (0, 1), got {dual_tol}")
    eta_min = _checks.positive_float("eta_min", eta_min)
    eta_max = _checks.positive_float("eta_max", eta_max)
    if eta_min >= eta_max:
        raise ValueError(f"eta_min must be < eta_max, got {eta_min} and {eta_max}")
    fd_step = _checks.positive_float("fd_step", fd_step)
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    noise = task.dynamics.noise(T) if noise_cov is None else _checks.stacked("noise_cov", noise_cov, (dx, dx), T)
    _checks.symmetric_psd("noise_cov", noise, definite=False)
    noise = np.broadcast_to(noise, (T, dx, dx))

    u = initial_guess(task, seed, initial_actions)
    x, u = (a[0] for a in rollout(task, task.x0.mean[None], lambda t, _: u[None, t]))
    K = np.zeros((T, du, dx))
    S = np.broadcast_to(initial_std**2 * np.eye(du), (T, du, du)).copy()
    eta = 1.0
    recorder = Recorder("me_ilqg", progress, ("kl", "eta"))
    for _ in range(iterations):
        step = _Step(expand(task, x, u, fd_step), K, S, task.x0.cov, noise)
        eta, kl, sweep, S_new = _dual(step, epsilon, eta, eta_min, eta_max, dual_tol)
        if sweep is None:
            raise ValueError(f"me_ilqg: no eta in [{eta_min:g}, {eta_max:g}] gives a positive definite Q_uu")
        xs, us = rollout(task, task.x0.mean[None],
                         lambda t, xt, x=x, u=u, sweep=sweep: u[t] + sweep.k[t] + (xt - x[t]) @ sweep.K[t].T)
        x, u, K, S = xs[0], us[0], sweep.K, S_new
        recorder.add(float(total_cost(task, x, u)), kl=kl, eta=eta)
    return finish("me_ilqg", task, affine_policy(x, u, K, S), recorder, False, iterations)
