"""The paper's tasks, by name: ``i2c_fg.tasks.make("linear")``.

Each entry builds a :class:`~i2c_fg.problem.Task` whose ``settings`` carry the
solver settings recommended for it (used by :class:`~i2c_fg.I2C` for every
argument it is not given).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

from ..problem import Task
from . import cartpole, double_cartpole, linear, linear_covariance, pendulum, pendulum_covariance, quadcopter

_REGISTRY: dict[str, Callable[..., Task]] = {
    "linear": linear.make,
    "pendulum": pendulum.make,
    "cartpole": cartpole.make,
    "double_cartpole": double_cartpole.make,
    "quadcopter": quadcopter.make,
    "linear_covariance": linear_covariance.make,
    "pendulum_covariance": pendulum_covariance.make,
}


def names() -> list[str]:
    """The registered task names."""
    return sorted(_REGISTRY)


def parameters(name: str) -> list[str]:
    """The keyword arguments task ``name`` accepts in :func:`make`."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; available: {', '.join(names())}")
    return list(inspect.signature(_REGISTRY[name]).parameters)


def make(name: str, **overrides) -> Task:
    """Build the task ``name``; keyword arguments override its parameters (see each module)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; available: {', '.join(names())}")
    return _REGISTRY[name](**overrides)
