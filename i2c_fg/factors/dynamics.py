"""Dynamics factors p(x_{t+1} | x_t, u_t) = N(x_{t+1}; f_t(x_t, sat(u_t)), Sigma_eta,t): conditionals
from (X(t), U(t)) to X(t+1).

Affine dynamics are exact; nonlinear ones are moment-matched at the filtered belief of tau_t,
x_{t+1} = F tau_t + c + N(0, Omega + Sigma_eta). The applied action is saturated to the task's
action limits (``Task.transition``). With Sigma_eta = 0 (deterministic, or certainty-equivalent
planning) the GTSAM factor is a hard constraint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from gtsam.symbol_shorthand import U, X

from .. import kernels
from ..gaussian import LinearGaussian
from ..inference import checked_moments, statistical_linearization
from ..problem import FunctionDynamics
from .base import Keys, affine_at


@dataclass(frozen=True)
class DynamicsFactor:
    """The T dynamics factors of a task.

    transition: the task's f_t(x, sat(u)) (``Task.transition``); jacobian: batched
    d f / d [x, u] [N, dx, dx+du] of the applied action, or None; limits: the action limits
    (None: unbounded); dim_x; noise: Sigma_eta [T, dx, dx]; affine: exact (F, c, 0) or None; compiled: the
    task's f when it is a numba function (the compiled sweep applies the action limits itself), else None;
    model: a time-invariant f(x, u) of the task (FunctionDynamics) that is not compiled, for the compiled
    sweep to call back, else None.
    """

    transition: Callable[[np.ndarray, np.ndarray, int], np.ndarray]
    jacobian: Callable[[np.ndarray, np.ndarray], np.ndarray] | None
    limits: tuple[np.ndarray, np.ndarray] | None
    dim_x: int
    noise_cov: np.ndarray
    affine: LinearGaussian | None
    compiled: object | None = None
    model: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    kind: ClassVar[str] = "dynamics"
    is_cost: ClassVar[bool] = False

    @classmethod
    def from_task(cls, task, stochastic: bool = True) -> DynamicsFactor:
        T, dx = task.horizon, task.dim_x
        noise = np.asarray(task.dynamics.noise(T)) if stochastic else np.zeros((T, dx, dx))
        noise = np.ascontiguousarray(np.broadcast_to(noise, (T, dx, dx)))
        exact = task.dynamics.affine(T) if task.action_limits is None else None
        affine = None
        if exact is not None:
            F, c = exact
            affine = LinearGaussian(np.ascontiguousarray(F), c, np.zeros((T, dx, dx)))
        f = task.dynamics.f if isinstance(task.dynamics, FunctionDynamics) else None  # time-invariant f(x, u)
        compiled = kernels.as_stage_function(f) if affine is None and kernels.is_compiled(f) else None
        model = f if affine is None and compiled is None else None
        return cls(task.transition, task.dynamics.jacobian, task.action_limits, dx, noise, affine, compiled, model)

    @property
    def steps(self) -> range:
        return range(self.noise_cov.shape[0])

    def keys(self, t: int) -> Keys:
        return Keys((X(t), U(t)), X(t + 1))

    def noise(self, t: int, alpha: float) -> np.ndarray:
        return self.noise_cov[t]

    def function(self, t: int) -> Callable[[np.ndarray], np.ndarray]:
        """g(tau [N, d]) = f_t(x, sat(u))."""
        f, dx = self.transition, self.dim_x
        return lambda tau: f(tau[:, :dx], tau[:, dx:], t)

    def function_jacobian(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """d g / d tau [N, dx, d] from the model's Jacobian at the applied action, with the columns of
        saturated action components zeroed (the clip's derivative), or None without a model Jacobian."""
        if self.jacobian is None:
            return None
        jacobian, dx, limits = self.jacobian, self.dim_x, self.limits

        def jac(tau):
            u = tau[:, dx:]
            if limits is None:
                return jacobian(tau[:, :dx], u)
            applied = np.clip(u, limits[0], limits[1])
            J = np.array(jacobian(tau[:, :dx], applied), dtype=np.float64)
            J[:, :, dx:] *= (applied == u)[:, None, :]
            return J

        return jac

    def moments(self, t: int, mean: np.ndarray, cov: np.ndarray, backend):
        """(mu, S, C) of f_t under the belief N(mean, cov) of tau_t (nonlinear dynamics)."""
        return checked_moments(backend, self.function(t), mean, cov, "dynamics", t, self.dim_x,
                               self.function_jacobian())

    def linear_at(self, t: int, mean: np.ndarray, cov: np.ndarray, backend) -> LinearGaussian:
        """(F, c, Omega) of step t at the filtered belief N(mean, cov) of tau_t."""
        if self.affine is not None:
            return affine_at(self, t)
        return statistical_linearization(backend, self.function(t), mean, cov, "dynamics", t, self.dim_x,
                                         self.function_jacobian())
