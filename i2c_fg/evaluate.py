"""Seeded rollouts of a policy under process noise, and their cost percentiles.

Rollout i draws its initial state x_0 ~ N(m_0, P_0) and its process noise
eta_t ~ N(0, Sigma_eta) from its own stream ``numpy.random.default_rng([seed, i])``,
so each rollout is the same whatever the number or order of the others. The
policy's mean action is applied (the dynamics saturate it where the task has
limits); costs are in the paper's units (no 1/2) and penalise the commanded action.

``plant="model"`` simulates the task's model, all rollouts batched;
``plant="pybullet"`` runs each rollout on the task's PyBullet plant, reset to
its x_0, with the noise injected as a disturbance of the state after every step
(the plant is reset to the disturbed state), which is bit-for-bit reproducible.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import _checks


class Evaluation(NamedTuple):
    """costs [N] (total cost per rollout), states [N, T+1, dx], actions [N, T, du]."""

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
    w, V = np.linalg.eigh(cov)
    return V * np.sqrt(np.clip(w, 0.0, None))


PLANTS = ("model", "pybullet")


def evaluate(task, policy, rollouts: int = 100, seed: int = 0, noise: bool = True, plant: str = "model",
             indices=None) -> Evaluation:
    """Simulate ``rollouts`` closed-loop rollouts of ``policy`` (any callable policy(t, x [N, dx]) -> [N, du]).

    noise=False removes the process noise (x_0 is still sampled); plant: "model" or "pybullet";
    indices: evaluate these rollout indices, in this order, instead of 0..rollouts-1.
    """
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {PLANTS}, got {plant!r}")
    if indices is None:
        indices = range(_checks.positive_int("rollouts", rollouts))
    indices = [int(i) for i in indices]
    N = len(indices)
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    x0_root = _root(task.x0.cov)
    noise_cov = np.broadcast_to(task.dynamics.noise(T), (T, dx, dx))
    roots = np.stack([_root(c) for c in noise_cov]) if noise else np.zeros((T, dx, dx))
    x = np.empty((N, T + 1, dx))
    u = np.empty((N, T, du))
    eta = np.empty((N, T, dx))
    for n, i in enumerate(indices):
        rng = np.random.default_rng([seed, i])
        x[n, 0] = task.x0.mean + x0_root @ rng.standard_normal(dx)
        eta[n] = np.einsum("tij,tj->ti", roots, rng.standard_normal((T, dx)))
    if plant == "model":
        for t in range(T):
            u[:, t] = policy(t, x[:, t])
            x[:, t + 1] = task.dynamics(x[:, t], u[:, t], t) + eta[:, t]
    else:
        sim = task.make_plant()
        try:
            for n in range(N):
                sim.reset(x[n, 0])
                for t in range(T):
                    u[n, t] = policy(t, x[n, t][None])[0]
                    x[n, t + 1] = sim.step(u[n, t]) + eta[n, t]
                    if noise:
                        sim.reset(x[n, t + 1])
        finally:
            sim.close()
    return Evaluation(task.trajectory_cost(x, u).sum(axis=1), x, u)
