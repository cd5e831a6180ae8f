"""The cross-entropy method over open-loop action sequences (Rubinstein; as an MPC planner, Botev et al.).

A factorised Gaussian q(u_{0:T-1}) = prod_{t,i} N(u_t,i; mu_t,i, sigma_t,i^2) is refitted to its elites:

    u^(n) = clip(mu + sigma * eps^(n), low, high),   eps^(n) ~ N(0, I),   n = 1..N         (population)
    J^(n) = C_T(x_T^(n)) + sum_t C_t(x_t^(n), u_t^(n))   (noise-free rollout from m_0: the true cost)
    E = the ``elites`` samples of lowest J (ties by index),   mu <- mean_E u^(n),   sigma <- std_E u^(n)

All N rollouts advance together, one ``task.transition`` call per time step. The start is
mu = the initial actions, sigma = ``initial_std`` (default half the action range, 1 without limits); the samples
come from ``numpy.random.default_rng([seed, 1])``, so a seed reproduces a run bit for bit.
The controller is open loop: u_t ~ N(mu_t, diag(sigma_t^2) + 1e-12 I), K = 0.
"""

from __future__ import annotations

import numpy as np

from .. import _checks
from ..policy import LinearGaussianPolicy
from ..problem import Task
from ._common import (
    BaselineResult,
    Recorder,
    check_task,
    finish,
    initial_guess,
    iterations_arg,
    open_loop_rollout,
    rollout,
    total_cost,
)

#: Variance floor of the returned open-loop policy (the elites' spread can collapse to zero).
VARIANCE_FLOOR = 1e-12


def cem(task: Task, population: int = 100, elites: int | None = None, iterations: int = 50, seed: int = 0,
        initial_actions: np.ndarray | None = None, progress: bool = False, *,
        initial_std: float | np.ndarray | None = None) -> BaselineResult:
    """CEM on ``task``: ``population`` samples per iteration, ``elites`` kept (default 10 %, at least 5);
    initial_actions [T, du] (default 0.01 N(0, I) from ``seed``, as i2c); initial_std: scalar or [du].

    history.cost: the noise-free cost of the mean sequence after each refit.
    """
    task = check_task(task)
    population = _checks.positive_int("population", population, minimum=2)
    elites = max(5, population // 10) if elites is None else _checks.positive_int("elites", elites)
    if elites > population:
        raise ValueError(f"population must be >= elites, got population={population} and elites={elites}")
    iterations = iterations_arg(iterations)
    T, du = task.horizon, task.dim_u
    limits = task.action_limits
    if initial_std is None:
        sigma = 0.5 * (limits[1] - limits[0]) if limits is not None else np.ones(du)
    else:
        sigma = _checks.as_float_array("initial_std", initial_std) * np.ones(du)
        if sigma.shape != (du,) or np.any(sigma <= 0.0):
            raise ValueError(f"initial_std must be a positive scalar or [{du}] vector, got {initial_std!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    mu = initial_guess(task, seed, initial_actions)
    rng = np.random.default_rng([seed, 1])  # the samples' stream, apart from the initial actions'
    sigma = np.broadcast_to(sigma, (T, du)).copy()
    clip = (lambda a: np.clip(a, limits[0], limits[1])) if limits is not None else (lambda a: a)
    x0 = np.repeat(task.x0.mean[None], population, axis=0)
    recorder = Recorder("cem", progress)
    for _ in range(iterations):
        samples = clip(mu + sigma * rng.standard_normal((population, T, du)))
        xs, us = rollout(task, x0, lambda t, _, samples=samples: samples[:, t])
        order = np.argsort(total_cost(task, xs, us), kind="stable")[:elites]
        mu, sigma = samples[order].mean(axis=0), samples[order].std(axis=0)
        recorder.add(float(total_cost(task, *open_loop_rollout(task, mu))))
    cov = np.einsum("ti,ij->tij", sigma**2, np.eye(du)) + VARIANCE_FLOOR * np.eye(du)
    policy = LinearGaussianPolicy.open_loop(mu, cov, T, task.dim_x)
    return finish("cem", task, policy, recorder, False, iterations)
