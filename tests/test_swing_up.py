"""Swing-ups with the tasks' recommended settings: within 1 % of the best known cost, and upright on PyBullet."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.rollout import rollout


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


#: Best known deterministic costs of the library's task definitions (CasADi + IPOPT multiple shooting from
#: many guesses; the optimum of the same discrete dynamics and cost).
BEST_KNOWN = {"pendulum": 12586.49, "cartpole": 76617.14, "double_cartpole": 28.3735}
#: The goal: the default fit's policy within 1 % of the best known, judged by its noise-free rollout.
WITHIN = 1.01


@pytest.fixture(scope="module")
def default_fits():
    """``I2C(task).fit()`` with nothing but the task's settings, once per task (about 40 s in all)."""
    fits = {}
    for name in BEST_KNOWN:
        task = i2c.tasks.make(name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # off-plan sigma points may overflow cos/sin terms
            fits[name] = (task, i2c.I2C(task).fit())
    return fits


@pytest.mark.slow
@pytest.mark.parametrize("name", list(BEST_KNOWN))
def test_default_fit_is_within_one_percent_of_the_best_known_cost(default_fits, name):
    task, result = default_fits[name]
    x, u = rollout(task, result.policy, task.x0.mean)  # independent of the history's own accounting
    achieved = float(task.trajectory_cost(x, u).sum())
    assert achieved <= WITHIN * BEST_KNOWN[name], achieved / BEST_KNOWN[name]
    assert achieved >= BEST_KNOWN[name] * (1 - 1e-4)  # nobody beats the optimum by more than its digits
    assert result.history.rollout_cost[-1] == pytest.approx(achieved, rel=1e-12)
    assert result.history.phase[-1] == "polish"


@pytest.mark.slow
def test_double_cartpole_swing_up_plan_and_plant_rollout(default_fits):
    task, result = default_fits["double_cartpole"]
    assert np.all(_poles_upright(task, result.posterior.terminal.mean) > 0.99)
    run = i2c.evaluate(task, result.policy, rollouts=5, seed=0, plant="pybullet")
    for states in run.states:
        assert np.all(_poles_upright(task, states[-1]) > 0.99)
    assert run.costs.mean() == pytest.approx(result.posterior.total_cost, rel=0.05)


@pytest.mark.slow
def test_certainty_equivalent_planning_reaches_it_too():
    """S (the default: plan with the process noise) and CE (stochastic=False) both solve the pendulum."""
    task = i2c.tasks.make("pendulum")
    result = i2c.I2C(task, stochastic=False).fit()
    x, u = rollout(task, result.policy, task.x0.mean)
    assert task.trajectory_cost(x, u).sum() <= WITHIN * BEST_KNOWN["pendulum"]


def test_max_time_bounds_the_fit_and_tol_stops_em_on_the_rollout_cost():
    task = i2c.tasks.make("pendulum")
    quick = i2c.I2C(task).fit(iterations=2000, max_time=0.02, polish=0)  # 2000 iterations take ~4 s
    assert quick.history.iterations < 2000 and quick.history.time.sum() < 0.02 + 3 * quick.history.time.max()
    early = i2c.I2C(task).fit(iterations=2000, tol=1e-3, polish=0)
    change = np.abs(np.diff(early.history.rollout_cost[-2:])) / early.history.rollout_cost[-2]
    assert early.history.iterations < 2000 and change[0] <= 1e-3
