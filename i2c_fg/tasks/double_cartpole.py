"""Double cart-pole swing-up (the paper's, with the original code's parameters; physical inertia).

| index | name | unit |
|---|---|---|
| 0 | x (cart position) | m |
| 1 | theta_1 (lower pole, absolute, 0 upright) | rad |
| 2 | theta_2 (upper pole, absolute) | rad |
| 3 | xdot | m/s |
| 4 | theta_1 dot | rad/s |
| 5 | theta_2 dot | rad/s |

Action: force command u, applied as 3 clip(u, -10, 10) N (gear 3). Dynamics: the
Lagrangian closed form of :mod:`~i2c_fg.tasks.poles` (M_c = 0.37 kg, two poles of
0.127 kg and 0.3365 m, centre of mass at L/2, rod inertia m L^2 / 12: the original
code used m L / 12, a missing square). dt = 0.008 s, semi-implicit Euler,
T = 250 (2 s). Start x_0 ~ N([0, pi, pi, 0, 0, 0], 1e-6 I); process noise 1e-6 I.
Cost z = [x, sin th1, cos th1, sin th2, cos th2, xdot, th1dot, th2dot, u] ->
[0, 0, 1, 0, 1, 0, 0, 0, 0], Theta = 1e-3 diag(1, 1, 100, 1, 100, 10, 1, 1) and 1e-4 on u;
the terminal cost uses the state part.

Recommended settings (measured in ``benchmarks/swing_up.py``): cubature, alpha from 20
with the closed-form update limited to 1 % per iteration, the expert controller with
Sigma_u = 3 for 160 iterations, then 10 refining feedback iterations (without them the
executed feedback policy falls over; with the original Sigma_u = 1 the plan costs 40.6
against 35.0) and the Gauss-Newton polish. 160 iterations, as 200, take 9 of the prior seeds
0 - 9 to the best known cost 28.3735 (seed 8 ends at 42.7 with either); fewer are not safe
(120 from seed 0 ends in another basin).

PyBullet's URDF has a relative second joint (q_2 = theta_2 - theta_1); the plant
converts both ways.

Example::

    import i2c_fg as i2c
    task = i2c.tasks.make("double_cartpole")
    result = i2c.I2C(task, inference="cubature").fit()
    rollouts = i2c.evaluate(task, result.policy, rollouts=10, seed=0, plant="pybullet")
"""

from __future__ import annotations

import numpy as np

from ._chain_task import chain_task
from .poles import PoleChainParams, chain_features, chain_terminal_features

PARAMS = PoleChainParams(cart_mass=0.37, pole_masses=(0.127, 0.127), pole_lengths=(0.3365, 0.3365), gravity=9.81,
                         gear=3.0, force_limit=10.0, dt=0.008, substeps=1)


def features(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.concatenate([terminal_features(x), u[:, :1]], axis=1)


def terminal_features(x: np.ndarray) -> np.ndarray:
    return np.stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), np.sin(x[:, 2]), np.cos(x[:, 2]),
                     x[:, 3], x[:, 4], x[:, 5]], axis=1)


def make(horizon: int = 250, params: PoleChainParams = PARAMS, seed: int = 0, integrator: str = "euler"):
    weights = 1e-3 * np.array([1.0, 1.0, 100.0, 1.0, 100.0, 10.0, 1.0, 1.0])
    return chain_task(
        name="double_cartpole", params=params, horizon=horizon, integrator=integrator,
        x0=np.array([0.0, np.pi, np.pi, 0.0, 0.0, 0.0]), x0_cov=1e-6, noise=1e-6,
        features=chain_features, target=np.array([0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
        weight=np.diag(np.r_[weights, 1e-4]), terminal_features=chain_terminal_features,
        terminal_target=np.array([0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0]), terminal_weight=np.diag(weights),
        settings={"inference": "cubature", "alpha": 20.0, "alpha_update": "ratio_limited",
                  "controller": "expert", "sigma_u": 3.0, "iterations": 160, "refine": 10, "polish": 100},
        seed=seed)
