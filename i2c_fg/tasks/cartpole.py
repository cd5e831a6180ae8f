"""Cart-pole swing-up (the paper's, with the original code's parameters).

| index | name | unit |
|---|---|---|
| 0 | x (cart position) | m |
| 1 | theta (pole angle, 0 upright, + towards +x) | rad |
| 2 | xdot | m/s |
| 3 | thetadot | rad/s |

Action: cart force command u [N], saturated to |u| <= 5 inside the dynamics (the
cost sees the commanded u). Dynamics: the closed form of
:mod:`~i2c_fg.tasks.poles` for one pole (M_c = 0.37 kg, m = 0.127 kg, half-length
0.3365 m, rod inertia m L^2 / 12, g = 9.81), which is the classic
thetaddot = (M_t g sin th - m l sin th cos th thetadot^2 - F cos th) / (l (4/3 M_t - m cos^2 th)).
dt = 0.004 s, semi-implicit Euler (PyBullet's scheme), T = 500 (2 s).
Start x_0 ~ N([0, pi, 0, 0], 1e-5 I); process noise 1e-8 I.
Cost z = [x, sin theta, cos theta, xdot, thetadot, u] -> [0, 0, 1, 0, 0, 0],
Theta = diag(1, 1, 100, 10, 1, 1); terminal on the first five with the same weights.

Recommended settings: cubature, closed-form alpha from 1/80, the expert controller with
Sigma_u = 3 for 20 iterations, up to 10 refining feedback iterations, then the Gauss-Newton
polish (``i2c_fg.converge``). EM finds the swing-up basin within 10 % of the best known cost
by its 9th iteration and the polish converges from there: the default fit's rollout is the best
known 76,617.14 for the seeds 0 to 3 in 0.9 - 1.3 s (``benchmarks/time_to_solution.py``;
100 EM iterations reach the same in 2.6 - 3.1 s). Without the polish, Sigma_u = 3 plans
79,362 after 100 iterations against 84,357 with the original Sigma_u = 1 (the prior's variance
is posterior policy iteration's step size).

MPC (``i2c-fg mpc cartpole``, :mod:`i2c_fg.mpc`): fully observed receding-horizon i2c on the PyBullet plant
with the process noise above and a push of +0.5 rad/s on thetadot after step 300 (1.2 s). An episode is scored by
the task's total cost of the states and actions it ran, and succeeds (:func:`episode_success`) when the pole is
within 8.1 degrees of upright (cos theta > 0.99, any multiple of 2 pi) at every one of the last 100 states
(t = 401..500, the last 0.4 s): it has swung up, caught the push and stays up.

Example::

    import i2c_fg as i2c
    task = i2c.tasks.make("cartpole")
    result = i2c.I2C(task, inference="cubature").fit()
    plant = i2c.plant.make_plant(task)   # PyBullet, headless
"""

from __future__ import annotations

import numpy as np

from ._chain_task import chain_task
from .poles import PoleChainParams, chain_features, chain_terminal_features

#: An MPC episode succeeds when cos theta > UPRIGHT_COS at each of the last SETTLE_STEPS states.
UPRIGHT_COS = 0.99
SETTLE_STEPS = 100

PARAMS = PoleChainParams(cart_mass=0.37, pole_masses=(0.127,), pole_lengths=(2 * 0.3365,), gravity=9.81,
                         gear=1.0, force_limit=5.0, dt=0.004, substeps=1)


def features(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), x[:, 2], x[:, 3], u[:, 0]], axis=1)


def terminal_features(x: np.ndarray) -> np.ndarray:
    return np.stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), x[:, 2], x[:, 3]], axis=1)


def make(horizon: int = 500, params: PoleChainParams = PARAMS, seed: int = 0, integrator: str = "euler"):
    weights = np.array([1.0, 1.0, 100.0, 10.0, 1.0])
    return chain_task(
        name="cartpole", params=params, horizon=horizon, integrator=integrator,
        x0=np.array([0.0, np.pi, 0.0, 0.0]), x0_cov=1e-5, noise=1e-8,
        features=chain_features, target=np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), weight=np.diag(np.r_[weights, 1.0]),
        terminal_features=chain_terminal_features, terminal_target=np.array([0.0, 0.0, 1.0, 0.0, 0.0]),
        terminal_weight=np.diag(weights),
        settings={"inference": "cubature", "alpha": 1.0 / 80.0, "alpha_update": "closed_form",
                  "controller": "expert", "sigma_u": 3.0, "iterations": 20, "refine": 10, "polish": 100},
        seed=seed)


def episode_success(states: np.ndarray) -> bool:
    """MPC episode success: cos theta > UPRIGHT_COS at each of the last SETTLE_STEPS states of ``states`` [T+1, 4]
    (at every state of a shorter episode)."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 4:
        raise ValueError(f"states must have shape [T+1, 4], got {list(states.shape)}")
    return bool(np.all(np.cos(states[-SETTLE_STEPS:, 1]) > UPRIGHT_COS))
