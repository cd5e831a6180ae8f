"""Cart-pole and double cart-pole swing-ups with cubature: the plan and the PyBullet rollout end upright."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import i2c_fg as i2c


def _solve(name, iterations=None):
    """Solve with the task's recommended settings (iterations=None: exactly those, nothing else given)."""
    task = i2c.tasks.make(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # off-plan sigma points may overflow cos/sin terms
        result = i2c.I2C(task, inference="cubature").fit(iterations=iterations)  # + the task's 10 refining ones
    return task, result


def _poles_upright(task, x):
    poles = task.params.poles
    return np.cos(x[1:1 + poles])


def test_cartpole_swing_up_plan_and_plant_rollout():
    task, result = _solve("cartpole", iterations=40)   # upright from iteration 24 (benchmarks/swing_up.py)
    assert np.all(_poles_upright(task, result.posterior.terminal.mean) > 0.99)
    rollout = i2c.evaluate(task, result.policy, rollouts=5, seed=0, plant="pybullet")
    for states in rollout.states:
        assert np.all(_poles_upright(task, states[-1]) > 0.99)
    # the plant rollout's cost is the plan's, within a percent
    assert rollout.costs.mean() == pytest.approx(result.posterior.total_cost, rel=0.01)


@pytest.mark.slow
def test_double_cartpole_swing_up_plan_and_plant_rollout():
    task, result = _solve("double_cartpole")  # the recommended 200 + 10 iterations, about 12 s
    assert np.all(_poles_upright(task, result.posterior.terminal.mean) > 0.99)
    rollout = i2c.evaluate(task, result.policy, rollouts=5, seed=0, plant="pybullet")
    for states in rollout.states:
        assert np.all(_poles_upright(task, states[-1]) > 0.99)
    assert rollout.costs.mean() == pytest.approx(result.posterior.total_cost, rel=0.05)
