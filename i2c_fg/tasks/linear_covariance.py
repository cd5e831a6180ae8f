"""Minimum-energy covariance control on the paper's unstable linear system (its covariance figure).

    x_{t+1} = A x_t + B u_t + a + eta_t,   eta_t ~ N(0, Sigma_eta),   a = mu* - A mu*
    A = [[1.05, 0], [0.05, 1.01]],  B = [0.1, 0]^T
    minimise E sum_t u_t^T R u_t (R = 1)  subject to  x_T ~ N(mu*, Sigma*)
    x_0 ~ N([5, 5], diag(0.1, 5)),  mu* = [-5, -5],  Sigma* = diag(2, 2),  T = 50

| index | name | unit |
|---|---|---|
| 0 | x_1 | - |
| 1 | x_2 | - |

Action: u in R, unbounded. Process noise: the original configuration's diag(0.1, 0.01) (``NOISE``, which
made the figure); the caption's diag(0.1, 0.1) is ``CAPTION_NOISE`` (pass it as ``noise_cov``).
The stage cost is control-only, written on z = [x; u] with Theta = diag(0, 0, R) so that the factor is
exactly affine; there is no terminal cost: the terminal distribution replaces it.

Recommended solver settings (the exact linear version): beta = 0 at every iteration (EM's default on
affine tasks, :class:`~i2c_fg.covariance.FixedBeta`), the feedback controller, a broad control prior
N(0, 100), a fixed small alpha = 1e-9 (the cost only breaks ties: the control prior's relative entropy
sets the energy), 15 iterations.

Example::

    import i2c_fg as i2c
    task = i2c.tasks.make("linear_covariance")
    result = i2c.I2C(task).fit()
    print(result.history.terminal_kl)
"""

from __future__ import annotations

import numpy as np

from ..gaussian import Gaussian
from ..problem import LinearDynamics, QuadraticCost, Settings, Task

A = np.array([[1.05, 0.0], [0.05, 1.01]])
B = np.array([[0.1], [0.0]])
TARGET = Gaussian(np.array([-5.0, -5.0]), np.diag([2.0, 2.0]))
X0 = Gaussian(np.array([5.0, 5.0]), np.diag([0.1, 5.0]))
NOISE = np.diag([0.1, 0.01])
CAPTION_NOISE = np.diag([0.1, 0.1])
R = 1.0

SETTINGS = Settings(inference="cubature", alpha=1e-9, alpha_update="fixed", controller="feedback",
                    control_prior=Gaussian(np.zeros(1), 100.0 * np.eye(1)), iterations=15)


def make(horizon: int = 50, noise_cov: np.ndarray | None = None) -> Task:
    """The task; noise_cov [2, 2] replaces the configuration's process noise (e.g. CAPTION_NOISE)."""
    noise_cov = NOISE if noise_cov is None else noise_cov
    dynamics = LinearDynamics(A, B, c=TARGET.mean - A @ TARGET.mean, noise_cov=noise_cov)
    cost = QuadraticCost(target=np.zeros(3), weight=np.diag([0.0, 0.0, R]))
    return Task(dynamics, cost, X0, horizon, name="linear_covariance", settings=SETTINGS,
                state_names=("x1", "x2"), action_names=("u",), terminal_distribution=TARGET)
