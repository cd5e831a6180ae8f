"""Minimum-energy covariance control of the pendulum swing-up (the paper's nonlinear covariance figure).

    the pendulum task's dynamics (:mod:`i2c_fg.tasks.pendulum`: |u| <= 2, dt = 0.05, semi-implicit Euler)
    minimise E sum_t u_t^2  subject to  x_T ~ N(mu*, Sigma*),  mu* = [0, 0] (upright, at rest),
    Sigma* = diag(1e-3, 1e-3) on the raw angle (end at 0, not 2 pi: this breaks the hanging symmetry)
    x_0 ~ N([pi, 0], 1e-5 I),  Sigma_eta = 1e-5 I,  T = 100 (5 s)

| index | name | unit |
|---|---|---|
| 0 | theta | rad |
| 1 | thetadot | rad/s |

Action: torque u, saturated to |u| <= 2 in the dynamics (the cost sees the commanded u). The stage cost
is control-only, on z = [x; u] with Theta = diag(0, 0, 1) (an exactly affine factor).

Recommended solver settings (the paper's): cubature, a fixed alpha = 1/300, the expert controller from
the control prior N(0, 0.5), 300 iterations, with the terminal distribution annealed by the harmonic
schedule beta_i = 1 / i (EM's default on nonlinear tasks, :class:`~i2c_fg.covariance.HarmonicBeta`).
Only the *stochastic* policy meets the target: roll it out with ``evaluate(..., sample_policy=True)``.

Example::

    import i2c_fg as i2c
    task = i2c.tasks.make("pendulum_covariance")
    result = i2c.I2C(task).fit()
"""

from __future__ import annotations

import numpy as np

from ..gaussian import Gaussian
from ..problem import FunctionDynamics, QuadraticCost, Settings, Task
from . import pendulum

TARGET = Gaussian(np.zeros(2), np.diag([1e-3, 1e-3]))

SETTINGS = Settings(inference="cubature", alpha=1.0 / 300.0, alpha_update="fixed", controller="expert",
                    control_prior=Gaussian(np.zeros(1), 0.5 * np.eye(1)), iterations=300)


def make(horizon: int = 100, noise: float = 1e-5, target_cov: float = 1e-3) -> Task:
    """The task; target_cov scales Sigma* = target_cov I (must be at least the noise: existence)."""
    target = Gaussian(TARGET.mean, target_cov * np.eye(2))
    dyn = FunctionDynamics(pendulum.dynamics, 2, 1, noise_cov=noise * np.eye(2))
    cost = QuadraticCost(target=np.zeros(3), weight=np.diag([0.0, 0.0, 1.0]))
    limits = (np.array([-pendulum.U_MAX]), np.array([pendulum.U_MAX]))
    return Task(dyn, cost, Gaussian(np.array([np.pi, 0.0]), 1e-5 * np.eye(2)), horizon, name="pendulum_covariance",
                settings=SETTINGS, action_limits=limits, dt=pendulum.DT,
                success=lambda x: bool(np.cos(x[0]) > 0.99 and abs(x[1]) < 0.5),
                state_names=("theta [rad]", "thetadot [rad/s]"), action_names=("torque [Nm]",),
                terminal_distribution=target)
