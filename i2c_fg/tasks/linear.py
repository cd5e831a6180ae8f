"""The paper's unstable linear system, the exact linear-quadratic case.

    x_{t+1} = A x_t + B u_t + a,   a = x_g - A x_g  (x_g is a fixed point under u = 0)
    A = [[1.1, 0], [0.1, 1.1]],  B = [0.1, 0]^T,  x_g = [1, -1]
    C_t = (x_t - x_g)^T Q (x_t - x_g) + R u_t^2,  Q = diag(10, 10),  R = 1,  C_T with Q_f = Q

| index | name | unit |
|---|---|---|
| 0 | x_1 | - |
| 1 | x_2 | - |

Action: u in R, unbounded. Horizon T = 60, x_0 ~ N([5, 5], 1e-12 I), deterministic
dynamics by default (noise_cov adds process noise). The small initial covariance
keeps the smoothed x_0 at the given start (with 1e-6 I the cost pulls it ~1 away,
since the unstable system makes the value's curvature ~1e6); it does not affect
the gains. Both eigenvalues of A are
1.1, so the system is unstable; only x_1 is actuated and x_2 is driven through
the coupling 0.1 x_1.

Recommended solver settings: feedback controller, a broad control prior
N(0, 100) and a fixed alpha = 300, with which EM converges to the LQR gains.
With process noise (``noise_cov``) the recommendation plans certainty-equivalent
(``stochastic=False``): planning with the noise at alpha = 300 is the risk-seeking
regime, where alpha Sigma_eta is large against the value's curvature and the
risk-sensitive recursion P~ = (P^-1 + alpha Sigma_eta)^-1 discounts most of the
noise's cost, so the plan stops predicting what the policy achieves (measured with
noise 1e-4 I: planned 837, rollout median 2.7e8, LQR 28,145). For a linear-quadratic
problem certainty equivalence is exact: the LQR gains are optimal with additive noise too.
"""

from __future__ import annotations

import numpy as np

from ..gaussian import Gaussian
from ..problem import LinearDynamics, QuadraticCost, Settings, Task

A = np.array([[1.1, 0.0], [0.1, 1.1]])
B = np.array([[0.1], [0.0]])
GOAL = np.array([1.0, -1.0])

SETTINGS = Settings(alpha=300.0, alpha_update="fixed", controller="feedback",
                    control_prior=Gaussian(np.zeros(1), 100.0 * np.eye(1)), iterations=30)


def make(horizon: int = 60, noise_cov: np.ndarray | None = None, x0_cov: float = 1e-12) -> Task:
    """The linear task; noise_cov [2, 2] adds process noise (default deterministic)."""
    dynamics = LinearDynamics(A, B, c=GOAL - A @ GOAL, noise_cov=noise_cov)
    cost = QuadraticCost(
        target=np.concatenate([GOAL, [0.0]]),
        weight=np.diag([10.0, 10.0, 1.0]),
        terminal_target=GOAL,
        terminal_weight=np.diag([10.0, 10.0]),
    )
    settings = SETTINGS if noise_cov is None else SETTINGS.replace(stochastic=False)
    return Task(dynamics, cost, Gaussian(np.array([5.0, 5.0]), x0_cov * np.eye(2)), horizon, name="linear",
                settings=settings, success=lambda x: bool(np.linalg.norm(x - GOAL) < 0.1),
                state_names=("x1", "x2"), action_names=("u",))
