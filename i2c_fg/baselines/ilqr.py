"""Control-limited iLQR (box-DDP; Tassa, Mansard & Todorov 2014), certainty equivalent, with feedback.

Each iteration expands the problem about the current nominal (xbar, ubar) (Gauss-Newton on the cost's features,
see :mod:`~i2c_fg.baselines._common`), runs the Riccati sweep with a box QP per step for the action limits
(clamped rows get zero gain) and the Levenberg-Marquardt term lambda I on Q_uu, and then a backtracking line
search over the steps alpha in 10^linspace(0, -3, 11), all rolled out in one batch:

    u_t = clip(ubar_t + alpha k_t + K_t (x_t - xbar_t)),   x_{t+1} = f_t(x_t, sat(u_t)),   x_0 = m_0

A step is acceptable when its actual cost reduction over the predicted one, -(alpha dV_1 + alpha^2 dV_2), exceeds
``min_improvement``; of those, the one that reduces the cost most is taken (the original's parallel line
search). lambda follows the original's schedule: on success dlambda = min(dlambda / factor, 1 / factor),
lambda = lambda dlambda (0 below lambda_min); on failure (a non-positive-definite Q~_uu or no accepted step)
dlambda = max(dlambda factor, factor), lambda = max(lambda dlambda, lambda_min), and the run stops above
lambda_max. It stops converged when an accepted step reduces the cost by less than ``tol_fun``, or when
mean_t max_i |k_t,i| / (|ubar_t,i| + 1) < ``tol_grad`` with lambda < 1e-5.

The returned controller is u = ubar_t + K_t (x - xbar_t) about the final trajectory with the gains of the last
sweep; its covariance is Q~_uu,t^-1 (the Laplace width of the action's cost-to-go, not used by the mean).
``box=False`` is the original code's variant: an unconstrained sweep, actions clipped in the forward pass.
With lambda_init = 0 one iteration on a linear-quadratic task is the exact LQR solution.
"""

from __future__ import annotations

import numpy as np

from .. import _checks
from ..gaussian import NotPositiveDefinite
from ..problem import Task
from ..rollout import affine_rollouts
from ._common import (
    FD_STEP,
    BaselineResult,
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

#: The original's line-search steps.
ALPHAS = 10.0 ** np.linspace(0.0, -3.0, 11)


def ilqr(task: Task, iterations: int = 200, seed: int = 0, initial_actions: np.ndarray | None = None,
         progress: bool = False, *, box: bool = True, lambda_init: float = 1.0, lambda_factor: float = 1.6,
         lambda_min: float = 1e-6, lambda_max: float = 1e3, tol_fun: float = 1e-7, tol_grad: float = 1e-4,
         min_improvement: float = 0.0, alphas: np.ndarray | None = None, fd_step: float = FD_STEP) -> BaselineResult:
    """Box-DDP on ``task`` from ``initial_actions`` [T, du] (default 0.01 N(0, I) from ``seed``, as i2c).

    iterations: at most this many sweeps; progress: one line per iteration to stderr; the rest as in the
    module docstring. The initial actions are clipped to the limits when ``box``.
    Returns a :class:`BaselineResult` (history.cost: the nominal's cost after each iteration).
    """
    task = check_task(task)
    iterations = iterations_arg(iterations)
    if not (np.isfinite(lambda_init) and lambda_init >= 0.0):
        raise ValueError(f"lambda_init must be a finite number >= 0, got {lambda_init!r}")
    lambda_factor = _checks.positive_float("lambda_factor", lambda_factor)
    if lambda_factor <= 1.0:
        raise ValueError(f"lambda_factor must be > 1, got {lambda_factor}")
    lambda_min = _checks.positive_float("lambda_min", lambda_min)
    lambda_max = _checks.positive_float("lambda_max", lambda_max)
    tol_fun = _checks.positive_float("tol_fun", tol_fun)
    tol_grad = _checks.positive_float("tol_grad", tol_grad)
    fd_step = _checks.positive_float("fd_step", fd_step)
    alphas = ALPHAS if alphas is None else _checks.vector("alphas", alphas)
    if alphas.size == 0 or np.any(alphas <= 0.0):
        raise ValueError(f"alphas must be a non-empty vector of positive steps, got {alphas}")
    u = initial_guess(task, seed, initial_actions)
    limits = task.action_limits
    clip = (lambda a: np.clip(a, limits[0], limits[1])) if limits is not None else (lambda a: a)
    if box:
        u = clip(u)

    x, u = rollout(task, task.x0.mean[None], lambda t, _: u[None, t])
    x, u = x[0], u[0]
    cost = float(total_cost(task, x, u))
    lam, dlam = float(lambda_init), 1.0
    recorder = Recorder("ilqr", progress, ("step", "regularization"))
    sweep, converged, done = None, False, 0

    def increase(lam: float, dlam: float) -> tuple[float, float]:
        dlam = max(dlam * lambda_factor, lambda_factor)
        return max(lam * dlam, lambda_min), dlam

    def decrease(lam: float, dlam: float) -> tuple[float, float]:
        dlam = min(dlam / lambda_factor, 1.0 / lambda_factor)
        lam = lam * dlam
        return (lam if lam > lambda_min else 0.0), dlam

    for _ in range(iterations):
        done += 1
        ex = expand(task, x, u, fd_step)
        bounds = (limits[0] - u, limits[1] - u) if (box and limits is not None) else None
        while True:
            try:
                sweep = riccati(ex, lam, bounds, None if sweep is None else sweep.k)
                break
            except NotPositiveDefinite:
                lam, dlam = increase(lam, dlam)
                if lam > lambda_max:
                    break
        if lam > lambda_max:
            recorder.add(cost, step=0.0, regularization=lam)
            break
        gradient = float(np.mean(np.max(np.abs(sweep.k) / (np.abs(u) + 1.0), axis=1)))
        if gradient < tol_grad and lam < 1e-5:
            lam, dlam = decrease(lam, dlam)
            recorder.add(cost, step=0.0, regularization=lam)
            converged = True
            break

        xs, us, costs = affine_rollouts(task, u, sweep.K, sweep.k, x, alphas, clip=limits is not None)
        reduction = cost - costs
        predicted = -(alphas * sweep.dV[0] + alphas**2 * sweep.dV[1])
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(predicted > 0.0, reduction / predicted, np.sign(reduction))
        accepted = np.flatnonzero(np.isfinite(costs) & (ratio > min_improvement))
        if accepted.size:
            i = accepted[np.argmax(reduction[accepted])]
            x, u, cost = xs[i], us[i], float(costs[i])
            lam, dlam = decrease(lam, dlam)
            recorder.add(cost, step=alphas[i], regularization=lam)
            if reduction[i] < tol_fun:
                converged = True
                break
        else:
            lam, dlam = increase(lam, dlam)
            recorder.add(cost, step=0.0, regularization=lam)
            if lam > lambda_max:
                break

    if sweep is None:  # not one sweep succeeded: the open-loop initial guess
        policy = affine_policy(x, u, np.zeros((task.horizon, task.dim_u, task.dim_x)),
                               np.broadcast_to(np.eye(task.dim_u), (task.horizon, task.dim_u, task.dim_u)))
    else:
        policy = affine_policy(x, u, sweep.K, inverse(sweep.Quu))
    return finish("ilqr", task, policy, recorder, converged, done)
