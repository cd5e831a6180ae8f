"""Closed-loop rollouts: the one loop shared by ``evaluate``, the CLI, ``LQRSolution.rollout`` and notebooks.

For rollouts n = 1..N from x_{n,0}, with a policy pi and optional disturbances eta_{n,t}:

    u_{n,t} = pi(t, x_{n,t})                   (the mean action, or a draw u ~ pi_t(u | x) with actions_rng)
    x_{n,t+1} = f_t(x_{n,t}, sat(u_{n,t})) + eta_{n,t}

On the model, f_t is ``model.transition`` (a Task saturates the action to its
``action_limits`` there) and the N rollouts are stepped as one batch. On a plant
(an object with ``reset(x0) -> x`` and ``step(u) -> x``, e.g.
:class:`~i2c_fg.plant.PyBulletPlant`) the rollouts run one after another, and each
disturbance is injected by resetting the plant to the disturbed state after the
step, which keeps a plant rollout bit-for-bit reproducible. The returned actions
are the commanded ones (what the cost penalises), not the saturated ones.

:func:`affine_rollouts` is the noise-free special case the solvers call in their loops (EM's per-iteration
rollout cost, the Gauss-Newton line search): affine controllers on a task, with their costs, in one compiled
call when the task's dynamics and cost features are numba functions, else through :func:`rollout`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from . import _checks, kernels
from .problem import FunctionDynamics


class Model(Protocol):
    """What a rollout steps: a :class:`~i2c_fg.problem.Task` is one."""

    @property
    def horizon(self) -> int: ...

    @property
    def dim_x(self) -> int: ...

    @property
    def dim_u(self) -> int: ...

    def transition(self, x: np.ndarray, u: np.ndarray, t: int = 0) -> np.ndarray: ...


@runtime_checkable
class Plant(Protocol):
    """A simulated system stepped one rollout at a time."""

    def reset(self, x0: np.ndarray) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class DeclaredPolicy(Protocol):
    """A policy that declares its sizes (the library's LinearGaussianPolicy and ExpertPolicy do); any
    callable policy(t, x [N, dx], rng=None) -> [N, du] can be rolled out, these are checked up front."""

    @property
    def horizon(self) -> int: ...

    @property
    def dim_x(self) -> int: ...

    @property
    def dim_u(self) -> int: ...

    def __call__(self, t: int, x: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray: ...


class AffineModel(NamedTuple):
    """x_{t+1} = F_t [x_t; u_t] + c_t without action limits; F [T, dx, dx+du], c [T, dx]."""

    F: np.ndarray
    c: np.ndarray

    @property
    def horizon(self) -> int:
        return self.F.shape[0]

    @property
    def dim_x(self) -> int:
        return self.F.shape[1]

    @property
    def dim_u(self) -> int:
        return self.F.shape[2] - self.F.shape[1]

    def transition(self, x: np.ndarray, u: np.ndarray, t: int = 0) -> np.ndarray:
        return np.concatenate([x, u], axis=-1) @ self.F[t].T + self.c[t]


class Rollout(NamedTuple):
    """x [N, T+1, dx] (or [T+1, dx] for one unbatched x0), u [N, T, du] (or [T, du]): commanded actions."""

    x: np.ndarray
    u: np.ndarray


def check_policy(model: Model, policy: Callable) -> None:
    """Raise ValueError when a policy that declares its sizes does not fit the model's T, dx, du."""
    if not callable(policy):
        raise ValueError(f"policy must be callable as policy(t, x [N, dx]) -> [N, du], got {type(policy).__name__}")
    if isinstance(policy, DeclaredPolicy):
        declared = (policy.horizon, policy.dim_x, policy.dim_u)
        expected = (model.horizon, model.dim_x, model.dim_u)
        for name, got, want in zip(("horizon", "state dimension dx", "action dimension du"), declared, expected):
            if got != want:
                raise ValueError(f"policy must have the task's {name} {want}, got {got}")


def rollout(model: Model, policy: Callable, x0: np.ndarray, noise: np.ndarray | None = None,
            plant: Plant | None = None,
            actions_rng: np.random.Generator | Sequence[np.random.Generator] | None = None) -> Rollout:
    """Roll ``policy`` out from ``x0`` for ``model.horizon`` steps (see the module docstring).

    model: a Task (or any :class:`Model`); policy: policy(t, x [N, dx], rng=None) -> [N, du];
    x0: [N, dx], or [dx] for one rollout (then x and u come back without the N axis);
    noise: disturbances eta [N, T, dx] ([T, dx] for an unbatched x0), None for none;
    plant: step this plant instead of the model (reset to each x0 in turn; not closed here);
    actions_rng: sample the actions from the policy instead of taking its mean; one Generator
    draws for the whole batch at each step, a sequence of N Generators gives rollout n its own
    stream (then each rollout is the same whatever the others are).
    """
    T, dx, du = model.horizon, model.dim_x, model.dim_u
    check_policy(model, policy)
    x0 = _checks.as_float_array("x0", x0)
    single = x0.ndim == 1
    x0 = np.atleast_2d(x0)
    if x0.ndim != 2 or x0.shape[1] != dx:
        raise ValueError(f"x0 must have shape [{dx}] or [N, {dx}], got shape {list(np.shape(x0))}")
    N = x0.shape[0]
    if noise is not None:
        noise = _checks.as_float_array("noise", noise)
        expected = (T, dx) if single else (N, T, dx)
        if noise.shape != expected:
            raise ValueError(f"noise must have shape {list(expected)}, got shape {list(noise.shape)}")
        noise = noise.reshape(N, T, dx)
    streams = _streams(actions_rng, N)
    if plant is not None and not isinstance(plant, Plant):
        raise ValueError(f"plant must have reset(x0) and step(u) methods, got {type(plant).__name__}")
    x = np.empty((N, T + 1, dx))
    u = np.empty((N, T, du))
    x[:, 0] = x0
    if plant is None:
        for t in range(T):
            u[:, t] = _act(policy, t, x[:, t], streams, du)
            x[:, t + 1] = model.transition(x[:, t], u[:, t], t)
            if noise is not None:
                x[:, t + 1] += noise[:, t]
    else:
        for n in range(N):
            plant.reset(x[n, 0])
            stream = None if streams is None else [streams[0] if len(streams) == 1 else streams[n]]
            for t in range(T):
                u[n, t] = _act(policy, t, x[n, t][None], stream, du)[0]
                x[n, t + 1] = plant.step(u[n, t])
                if noise is not None:
                    x[n, t + 1] += noise[n, t]
                    plant.reset(x[n, t + 1])
    return Rollout(x[0], u[0]) if single else Rollout(x, u)


def _streams(actions_rng, N: int) -> list[np.random.Generator] | None:
    """None, one shared Generator (as a list of one) or N Generators, one per rollout."""
    if actions_rng is None:
        return None
    if isinstance(actions_rng, np.random.Generator):
        return [actions_rng]
    streams = list(actions_rng)
    if len(streams) != N or not all(isinstance(g, np.random.Generator) for g in streams):
        raise ValueError(f"actions_rng must be a numpy Generator or a sequence of {N} Generators (one per rollout)")
    return streams


def _act(policy: Callable, t: int, x: np.ndarray, streams: list[np.random.Generator] | None, du: int) -> np.ndarray:
    """The actions [N, du] at time t for states x [N, dx]."""
    if streams is None:
        u = policy(t, x)
    elif len(streams) == 1:
        u = policy(t, x, streams[0])
    else:
        u = np.concatenate([np.atleast_2d(policy(t, x[n][None], g)) for n, g in enumerate(streams)])
    u = np.asarray(u, dtype=np.float64)
    if u.shape != (x.shape[0], du):
        raise ValueError(f"policy must return actions of shape [{x.shape[0]}, {du}] for {x.shape[0]} states at "
                         f"t = {t}, got shape {list(u.shape)}")
    return u


def affine_rollouts(task, ubar: np.ndarray, K: np.ndarray, k: np.ndarray | None = None,
                    xbar: np.ndarray | None = None, alphas: np.ndarray | None = None,
                    clip: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free rollouts from ``task.x0.mean`` of u_t = ubar_t + a k_t + K_t (x_t - xbar_t), one per step
    size a in ``alphas`` (default [1]; k and xbar default to 0), the commanded actions clipped to the
    task's limits when ``clip``: (x [n, T+1, dx], u [n, T, du], summed costs [n]). One compiled call for a
    FunctionDynamics task (numba functions called directly, numpy ones called back through
    :func:`i2c_fg.kernels.python_functions`), else one ``transition`` per step in Python.
    ubar [T, du], K [T, du, dx], k [T, du], xbar [T+1, dx] (its last row unused)."""
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    k = np.zeros((T, du)) if k is None else k
    xbar = np.zeros((T + 1, dx)) if xbar is None else xbar
    alphas = np.ones(1) if alphas is None else np.asarray(alphas, dtype=np.float64)
    for name, value, shape in (("ubar", ubar, (T, du)), ("K", K, (T, du, dx)), ("k", k, (T, du)),
                               ("xbar", xbar, (T + 1, dx))):
        if np.shape(value) != shape:
            raise ValueError(f"{name} must have shape {list(shape)} (the task's horizon and dimensions), got "
                             f"shape {list(np.shape(value))}")
    if alphas.ndim != 1 or alphas.size == 0:
        raise ValueError(f"alphas must be a non-empty vector, got shape {list(alphas.shape)}")
    limits = task.action_limits
    low, high = (np.full(du, -np.inf), np.full(du, np.inf)) if limits is None else limits
    cost = task.cost
    if isinstance(task.dynamics, FunctionDynamics):  # time-invariant f(x, u): the compiled loop
        Z, W = cost.targets(T)
        z_T, W_T = ((cost.terminal_target, cost.terminal_weight) if cost.has_terminal
                    else (np.zeros(0), np.zeros((0, 0))))
        arrays = (*kernels.readable(task.x0.mean, xbar, ubar, K, k, alphas, low, high), bool(clip),
                  *kernels.readable(Z, W, z_T, W_T))
        f, h, h_T = task.dynamics.f, cost.h, cost.terminal_h
        python = [None if g is None or kernels.is_compiled(g) else (g, width)
                  for g, width in ((f, dx), (h, cost.dim_z), (h_T, z_T.shape[0]))]
        compiled = (kernels.as_stage_function(f) if python[0] is None else None,
                    kernels.as_stage_function(h) if h is not None and python[1] is None else None,
                    kernels.as_state_function(h_T) if h_T is not None and python[2] is None else None)
        flags = tuple(p is not None for p in python)
        # a Python h is called once on every step's states after the loop, not once per step inside it
        with kernels.python_functions(*python):  # numpy models are called back from the compiled loop
            x, u, costs, status, step = kernels.affine_rollouts(*compiled, *arrays, python=flags,
                                                                stage_costs=not flags[1])
        if status != 0:
            name = ("dynamics f(x, u)", "cost features h(x, u)", "terminal features h_T(x)")[status - 1]
            raise ValueError(f"the {name} returned an array of the wrong shape at time step {step} (or raised "
                             f"inside numba)")
        if flags[1]:
            costs = costs + _stage_costs(cost, x[:, :T], u, Z, W)
        return x, u, costs

    def controller(t: int, x: np.ndarray) -> np.ndarray:
        u = ubar[t] + alphas[:, None] * k[t] + (x - xbar[t]) @ K[t].T
        return np.clip(u, low, high) if clip else u

    x, u = rollout(task, controller, np.repeat(task.x0.mean[None], alphas.size, axis=0))
    return x, u, task.trajectory_cost(x, u).sum(axis=-1)


def summed_costs(task, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The total cost sum_t C_t(x_t, u_t) + C_T(x_T) of trajectories x [n, T+1, dx], u [n, T, du]: [n], by one
    call of the cost features on all n T steps and one of the terminal features (:meth:`Task.trajectory_cost`
    calls them once per step)."""
    cost, T = task.cost, task.horizon
    Z, W = cost.targets(T)
    total = _stage_costs(cost, x[:, :T], u, Z, W)
    if cost.has_terminal:
        z = _features(cost.terminal_features, (x[:, T],), cost.terminal_target.shape[0], "terminal features h_T(x)")
        total = total + kernels.quadratic_costs(*kernels.contiguous(cost.terminal_target[None], z[:, None],
                                                                    cost.terminal_weight[None]))
    return total


def _stage_costs(cost, x: np.ndarray, u: np.ndarray, Z: np.ndarray, W: np.ndarray) -> np.ndarray:
    """sum_t (z*_t - h(x_t, u_t))^T Theta_t (...) for x [n, T, dx], u [n, T, du], by one call of h on all n T rows."""
    n, T, dx = x.shape
    z = _features(cost.features, (x.reshape(n * T, dx), u.reshape(n * T, -1)), Z.shape[1], "cost features h(x, u)")
    if W.strides[0] == 0:  # a constant weight, broadcast over the steps: read once
        W = W[:1]
    return kernels.quadratic_costs(*kernels.contiguous(Z, z.reshape(n, T, -1), W))


def _features(h, args, width: int, name: str) -> np.ndarray:
    z = np.asarray(h(*args), dtype=np.float64)
    if z.shape != (args[0].shape[0], width):
        raise ValueError(f"the {name} returned shape {list(z.shape)} for {args[0].shape[0]} states, expected "
                         f"{[args[0].shape[0], width]}")
    return z


def is_compiled(task) -> bool:
    """True when the task's dynamics and cost features are numba functions (the built-in tasks): its
    rollouts run compiled."""
    f, cost = getattr(task.dynamics, "f", None), task.cost
    return kernels.is_compiled(f) and all(fn is None or kernels.is_compiled(fn) for fn in (cost.h, cost.terminal_h))
