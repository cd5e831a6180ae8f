"""Build a Task for a cart-pole chain from its parameter object (shared by the cart-pole tasks)."""

from __future__ import annotations

from functools import partial

import numpy as np

from ..gaussian import Gaussian
from ..policy import LinearGaussianPolicy
from ..problem import FunctionDynamics, QuadraticCost, Settings, Task


def chain_task(name, params, horizon, integrator, x0, x0_cov, noise, features, target, weight, terminal_features,
               terminal_target, terminal_weight, settings, seed) -> Task:
    if integrator not in ("euler", "rk4"):
        raise ValueError(f"integrator must be 'euler' or 'rk4', got {integrator!r}")
    dx = params.dim_x
    # the numba-compiled closed form (equal to params.step to round-off): the compiled E-step calls it directly
    dynamics = FunctionDynamics(params.compiled_step(integrator), dx, 1, noise_cov=noise * np.eye(dx))
    cost = QuadraticCost(target, weight, h=features, terminal_target=terminal_target,
                         terminal_weight=terminal_weight, terminal_h=terminal_features)
    settings = dict(settings)
    sigma_u = settings.pop("sigma_u")
    mu_u = 0.01 * np.random.default_rng(seed).standard_normal((horizon, 1))
    settings = Settings(**settings,
                        control_prior=LinearGaussianPolicy.open_loop(mu_u, sigma_u * np.eye(1), horizon, dx))
    limit = params.force_limit
    return Task(dynamics, cost, Gaussian(x0, x0_cov * np.eye(dx)), horizon, name=name, settings=settings,
                action_limits=(np.array([-limit]), np.array([limit])), dt=params.dt, params=params,
                success=partial(upright, poles=params.poles), state_names=state_names(params.poles),
                action_names=(f"force command (x{params.gear:g} N)",))


def state_names(poles: int) -> tuple[str, ...]:
    angles = ["theta"] if poles == 1 else [f"theta{i + 1}" for i in range(poles)]
    return ("x [m]", *(f"{a} [rad]" for a in angles), "xdot [m/s]", *(f"{a}dot [rad/s]" for a in angles))


def upright(x: np.ndarray, poles: int, tol: float = 0.99) -> bool:
    """Every pole angle has cos > tol at state x."""
    return bool(np.all(np.cos(x[1: 1 + poles]) > tol))
