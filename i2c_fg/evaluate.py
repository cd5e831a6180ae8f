"""Seeded rollouts of a policy under process noise, and their cost percentiles.

Rollout i draws its initial state x_0 ~ N(m_0, P_0) and its process noise
eta_t ~ N(0, Sigma_eta) from its own stream ``numpy.random.default_rng([seed, i])``,
and, with ``sample_policy=True``, its actions u_t ~ N(K_t x_t + k_t, Sigma_pi,t) from a
second stream ``default_rng([seed, i, 1])``, so each rollout is the same whatever
the number or order of the others. Otherwise the policy's mean action is applied.
Either way the task saturates the applied action to its limits; costs are in the
paper's units (no 1/2) and penalise the commanded action.

``plant="model"`` simulates the task's model, all rollouts batched;
``plant="pybullet"`` runs each rollout on the task's PyBullet plant, reset to
its x_0, with the noise injected as a disturbance of the state after every step
(see :mod:`i2c_fg.rollout`), which is bit-for-bit reproducible.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import NamedTuple

import numpy as np

from . import _checks
from .plant import make_plant
from .rollout import check_policy, rollout


class Evaluation(NamedTuple):
    """costs [N] (total cost per rollout), states [N, T+1, dx], actions [N, T, du] (commanded)."""

    costs: np.ndarray
    states: np.ndarray
    actions: np.ndarray

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.costs, q))

    @property
    def percentiles(self) -> dict[int, float]:
        """The 10th, 50th and 90th cost percentiles."""
        return {q: self.percentile(q) for q in (10, 50, 90)}


def _root(cov: np.ndarray) -> np.ndarray:
    """A square root R R^T = cov of a PSD matrix (eigendecomposition: Sigma_eta may be singular)."""
    w, V = np.linalg.eigh(cov)
    return V * np.sqrt(np.clip(w, 0.0, None))


PLANTS = ("model", "pybullet")


def _flag(name: str, value) -> bool:
    """A real bool: a string such as "False" is truthy and would silently mean True."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def evaluate(task, policy: Callable, rollouts: int = 100, seed: int = 0, noise: bool = True, plant: str = "model",
             indices: Iterable[int] | None = None, sample_policy: bool = False) -> Evaluation:
    """Simulate closed-loop rollouts of ``policy`` on ``task``.

    policy: any callable policy(t, x [N, dx], rng=None) -> [N, du]; the library's policies
    declare their horizon and dimensions, which must be the task's.
    rollouts: how many (indices 0..rollouts-1); seed: an integer >= 0;
    noise: False removes the process noise (x_0 is still sampled); plant: "model" or "pybullet";
    indices: evaluate these rollout indices (a non-empty list of integers >= 0), in this order,
    instead of 0..rollouts-1; sample_policy: draw each action from the policy's Gaussian
    (needed for covariance control) instead of applying its mean.
    Returns Evaluation(costs [N], states [N, T+1, dx], actions [N, T, du]).
    """
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {PLANTS}, got {plant!r}")
    if plant == "pybullet" and task.params is None:
        raise ValueError(f"plant='pybullet' needs a task with a simulated plant; task {task.name!r} has none")
    seed = _checks.positive_int("seed", seed, minimum=0)
    noise = _flag("noise", noise)
    sample_policy = _flag("sample_policy", sample_policy)
    check_policy(task, policy)
    if indices is None:
        indices = list(range(_checks.positive_int("rollouts", rollouts)))
    else:
        indices = [_checks.positive_int("indices entry", i, minimum=0) for i in indices]
        if not indices:
            raise ValueError("indices must name at least one rollout, got an empty list")
    N, T, dx = len(indices), task.horizon, task.dim_x
    x0_root = _root(task.x0.cov)
    noise_cov = np.broadcast_to(task.dynamics.noise(T), (T, dx, dx))
    roots = np.stack([_root(c) for c in noise_cov]) if noise else np.zeros((T, dx, dx))
    x0 = np.empty((N, dx))
    eta = np.empty((N, T, dx))
    for n, i in enumerate(indices):
        rng = np.random.default_rng([seed, i])
        x0[n] = task.x0.mean + x0_root @ rng.standard_normal(dx)
        eta[n] = np.einsum("tij,tj->ti", roots, rng.standard_normal((T, dx)))
    actions_rng = [np.random.default_rng([seed, i, 1]) for i in indices] if sample_policy else None
    if plant == "model":
        x, u = rollout(task, policy, x0, eta if noise else None, actions_rng=actions_rng)
    else:
        sim = make_plant(task)
        try:
            x, u = rollout(task, policy, x0, eta if noise else None, plant=sim, actions_rng=actions_rng)
        finally:
            sim.close()
    return Evaluation(task.trajectory_cost(x, u).sum(axis=1), x, u)
