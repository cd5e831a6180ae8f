"""Pendulum swing-up, the expert controller, and seeded evaluation."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.em import expert_prior, open_loop_prior
from i2c_fg.tasks import pendulum


@pytest.fixture(scope="module")
def task():
    return i2c.tasks.make("pendulum")


@pytest.fixture(scope="module")
def solved(task):
    return i2c.I2C(task, inference="cubature").fit(polish=0)  # EM itself (the polish: tests/test_swing_up.py)


def _upright(posterior):
    theta, thetadot = posterior.terminal.mean
    return np.cos(theta), abs(thetadot)


def test_task_parameters_and_dynamics(task):
    assert (task.horizon, task.dim_x, task.dim_u, task.dt) == (100, 2, 1, 0.05)
    np.testing.assert_array_equal(task.x0.mean, [np.pi, 0.0])
    x = np.array([[0.3, -0.4]])
    thetaddot = 1.5 * 9.80665 * np.sin(0.3) - 0.01 * -0.4 + 3.0 * 2.0  # torque saturates at 2
    expected_v = -0.4 + 0.05 * thetaddot
    np.testing.assert_allclose(pendulum.dynamics(x, np.array([[7.0]])), [[0.3 + 0.05 * expected_v, expected_v]])
    # the cost sees the commanded (unclipped) action
    assert task.cost.stage(np.zeros((1, 2)), np.array([[7.0]]), 0)[0] == pytest.approx(2.0 * 49.0)


def test_cubature_swing_up_with_closed_form_alpha(task, solved):
    cos_theta, speed = _upright(solved.posterior)
    assert cos_theta > 0.99 and speed < 0.1
    assert solved.history.alpha[-1] != solved.history.alpha[0]   # alpha was updated in closed form
    # the mean policy, rolled out on the noiseless model, ends upright too
    noiseless = i2c.evaluate(task, solved.policy, rollouts=1, seed=0, noise=False)
    assert np.cos(noiseless.states[0, -1, 0]) > 0.99


@pytest.mark.parametrize("inference", ["linearize", "unscented"])
def test_other_backends_swing_up(task, inference):
    result = i2c.I2C(task, inference=inference).fit()
    cos_theta, speed = _upright(result.posterior)
    assert cos_theta > 0.99 and speed < 0.1


def test_expert_weight_is_one_at_the_plan_and_decays_with_mahalanobis_distance(solved):
    expert = expert_prior(solved.posterior, None)
    t = 40
    mean, cov = solved.posterior.state_mean[t], solved.posterior.state_cov[t]
    assert expert.weight(t, mean) == pytest.approx(1.0)
    L = np.linalg.cholesky(cov)
    direction = L @ np.array([0.6, 0.8])  # unit Mahalanobis length
    weights = [expert.weight(t, mean + r * direction) for r in (0.5, 1.0, 2.0, 3.0)]
    np.testing.assert_allclose(weights, np.exp(-0.5 * np.array([0.25, 1.0, 4.0, 9.0])), rtol=1e-10)
    batch = expert.weight(t, mean + np.outer([0.5, 1.0], direction))
    np.testing.assert_allclose(batch, weights[:2])
    # at the plan the expert acts closed loop, far away open loop
    far = mean + 50 * direction
    np.testing.assert_allclose(expert(t, mean), solved.policy(t, mean))
    np.testing.assert_allclose(expert(t, far), solved.posterior.action_mean[t], atol=1e-12)


def test_expert_controller_runs_in_em(task):
    result = i2c.I2C(task, controller="expert").fit(iterations=60, polish=0)
    assert isinstance(result.prior, i2c.ExpertPolicy)
    assert np.isfinite(result.posterior.total_cost)


def test_feedback_reduces_the_spread_of_rollout_costs(task, solved):
    """Under the task's process noise the posterior feedback policy keeps the rollout costs together.

    Measured (100 rollouts, seed 3, 10th / 90th percentiles): open loop 17,193 / 17,388 (it also
    misses the top), feedback 13,785 / 13,899. The expert mixture as an *execution* policy does not
    reduce the spread on this task (13,833 / 17,254: blending in the open-loop action loses some
    swing-ups), so it is used during EM, where it helps, and the feedback policy is executed.
    """
    spread = {}
    for name, policy in [("open_loop", open_loop_prior(solved.posterior, None)), ("feedback", solved.policy)]:
        costs = i2c.evaluate(task, policy, rollouts=100, seed=3).costs
        spread[name] = np.percentile(costs, 90) - np.percentile(costs, 10)
    assert spread["feedback"] < 0.7 * spread["open_loop"], spread


def test_evaluation_is_seeded_and_rollouts_are_independent_of_each_other(task, solved):
    a = i2c.evaluate(task, solved.policy, rollouts=6, seed=11)
    b = i2c.evaluate(task, solved.policy, rollouts=6, seed=11)
    np.testing.assert_array_equal(a.costs, b.costs)
    first = i2c.evaluate(task, solved.policy, rollouts=3, seed=11)
    np.testing.assert_array_equal(first.costs, a.costs[:3])
    c = i2c.evaluate(task, solved.policy, rollouts=6, seed=12)
    assert not np.array_equal(a.costs, c.costs)
    assert set(a.percentiles) == {10, 50, 90}
    # costs are the task's (no 1/2), recomputed from the stored trajectories
    np.testing.assert_allclose(a.costs, task.trajectory_cost(a.states, a.actions).sum(1))
