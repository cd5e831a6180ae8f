"""Pendulum swing-up (the paper's, with the original code's parameters).

    thetaddot = (3 g / (2 l)) sin(theta) - b thetadot + 3 clip(u, -2, 2) / (m l^2)
    semi-implicit Euler, dt = 0.05:  thetadot' = thetadot + dt thetaddot,  theta' = theta + dt thetadot'

with m = l = 1, g = 9.80665, b = 0.01. Angle 0 is upright, pi hanging.

| index | name | unit |
|---|---|---|
| 0 | theta | rad |
| 1 | thetadot | rad/s |

Action: torque u, saturated to |u| <= 2 inside the dynamics; the cost sees the
commanded u. Horizon T = 100 (5 s), x_0 ~ N([pi, 0], 1e-5 I), process noise 1e-5 I.
Cost z = [sin theta, cos theta, thetadot, u] -> [0, 1, 0, 0] with
Theta = diag(1, 100, 1, 2); terminal z_T = [sin, cos, thetadot] with diag(1, 100, 1).

Saturation and sigma points: the clip is part of f, so a quadrature backend
sees it: points beyond the limit all apply the same torque, which lowers the
predicted effect and spread of u, and the statistical linearisation's control
gain shrinks smoothly as the action belief crosses the limit. Linearisation
instead sees a zero Jacobian for a saturated mean (no control authority at all)
and the full gain just inside.

The hanging start is a symmetric equilibrium: with an initial action mean of
exactly zero EM never leaves it, so the recommended control prior has a small
seeded random mean (0.01 N(0, 1)). Recommended settings (measured in
``benchmarks/pendulum.py``): cubature, closed-form alpha from 1/100, the expert
controller and Sigma_u = 0.5, 30 iterations, then the Gauss-Newton polish (measured with
``benchmarks/time_to_solution.py``: 30 iterations reach the same optimum as 200 from six prior seeds,
in about a tenth of the time; the paper's tables were made with 200). The original configuration
(open-loop controller, Sigma_u = 2) plans a swing-up too, but its posterior
feedback gains do not carry a rollout of the model to the top.

Example::

    import i2c_fg as i2c
    result = i2c.I2C(i2c.tasks.make("pendulum"), inference="cubature").fit()
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..gaussian import Gaussian
from ..policy import LinearGaussianPolicy
from ..problem import FunctionDynamics, QuadraticCost, Settings, Task

G, MASS, LENGTH, DAMPING, DT, U_MAX = 9.80665, 1.0, 1.0, 0.01, 0.05, 2.0


@nb.njit(cache=True)
def dynamics(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Batched one step: x [N, 2], u [N, 1] -> [N, 2] (numba-compiled; callable from numpy)."""
    out = np.empty((x.shape[0], 2))
    for i in range(x.shape[0]):
        torque = min(max(u[i, 0], -U_MAX), U_MAX)
        thetaddot = 1.5 * G / LENGTH * np.sin(x[i, 0]) - DAMPING * x[i, 1] + 3.0 * torque / (MASS * LENGTH**2)
        thetadot_next = x[i, 1] + DT * thetaddot
        out[i, 0] = x[i, 0] + DT * thetadot_next
        out[i, 1] = thetadot_next
    return out


@nb.njit(cache=True)
def features(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """z = [sin theta, cos theta, thetadot, u]: [N, 4] (numba-compiled)."""
    out = np.empty((x.shape[0], 4))
    for i in range(x.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = np.sin(x[i, 0]), np.cos(x[i, 0]), x[i, 1], u[i, 0]
    return out


@nb.njit(cache=True)
def terminal_features(x: np.ndarray) -> np.ndarray:
    """z_T = [sin theta, cos theta, thetadot]: [N, 3] (numba-compiled)."""
    out = np.empty((x.shape[0], 3))
    for i in range(x.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = np.sin(x[i, 0]), np.cos(x[i, 0]), x[i, 1]
    return out


def make(horizon: int = 100, seed: int = 0, noise: float = 1e-5) -> Task:
    """The pendulum task; seed draws the small initial action mean of the recommended prior."""
    dyn = FunctionDynamics(dynamics, 2, 1, noise_cov=noise * np.eye(2))
    cost = QuadraticCost(target=np.array([0.0, 1.0, 0.0, 0.0]), weight=np.diag([1.0, 100.0, 1.0, 2.0]),
                         h=features, terminal_target=np.array([0.0, 1.0, 0.0]),
                         terminal_weight=np.diag([1.0, 100.0, 1.0]), terminal_h=terminal_features)
    mu_u = 0.01 * np.random.default_rng(seed).standard_normal((horizon, 1))
    settings = Settings(inference="cubature", alpha=1.0 / 100.0, alpha_update="closed_form", controller="expert",
                        control_prior=LinearGaussianPolicy.open_loop(mu_u, 0.5 * np.eye(1), horizon, 2),
                        iterations=30, polish=100)
    return Task(dyn, cost, Gaussian(np.array([np.pi, 0.0]), 1e-5 * np.eye(2)), horizon, name="pendulum",
                settings=settings, action_limits=(np.array([-U_MAX]), np.array([U_MAX])), dt=DT,
                success=lambda x: bool(np.cos(x[0]) > 0.99 and abs(x[1]) < 0.5),
                state_names=("theta [rad]", "thetadot [rad/s]"), action_names=("torque [Nm]",))
