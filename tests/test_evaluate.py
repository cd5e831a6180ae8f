"""evaluate: bad arguments named before any work, sampled actions, seeded and order-independent rollouts."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c


@pytest.fixture(scope="module")
def linear():
    return i2c.tasks.make("linear", horizon=30)


def _policy(T: int, dx: int = 2, du: int = 1, cov: float = 1.0) -> i2c.LinearGaussianPolicy:
    return i2c.LinearGaussianPolicy.open_loop(np.zeros(du), cov * np.eye(du), T, dx)


@pytest.mark.parametrize("kwargs, message", [
    ({"policy": _policy(60)}, "policy must have the task's horizon 30, got 60"),
    ({"policy": _policy(30, dx=3)}, "policy must have the task's state dimension dx 2, got 3"),
    ({"seed": -1}, "seed must be an integer >= 0, got -1"),
    ({"seed": 1.5}, "seed must be an integer >= 0"),
    ({"indices": []}, "indices must name at least one rollout"),
    ({"indices": [0, -2]}, "indices entry must be an integer >= 0, got -2"),
    ({"noise": "False"}, "noise must be True or False, got 'False'"),
    ({"sample_policy": "yes"}, "sample_policy must be True or False"),
    ({"plant": "mujoco"}, "plant must be one of"),
    ({"plant": "pybullet"}, "needs a task with a simulated plant"),
    ({"rollouts": 0}, "rollouts must be an integer >= 1"),
])
def test_bad_arguments_raise_naming_the_argument(linear, kwargs, message):
    arguments = {"policy": _policy(30)} | kwargs
    policy = arguments.pop("policy")
    with pytest.raises(ValueError, match=message):
        i2c.evaluate(linear, policy, **arguments)


def test_policy_calls_reject_a_time_step_out_of_range_and_a_wrong_state_dimension():
    policy = _policy(30)
    expert = i2c.ExpertPolicy(policy, policy, np.zeros((30, 2)), np.broadcast_to(np.eye(2), (30, 2, 2)))
    for p in (policy, expert):
        for t in (-1, 30, 2.0):
            with pytest.raises(ValueError, match=r"t must be an integer time step in 0..29"):
                p(t, np.zeros(2))
        with pytest.raises(ValueError, match=r"x must have shape \[2\] or \[N, 2\], got shape \[4, 3\]"):
            p(0, np.zeros((4, 3)))
        assert np.asarray(p(29, np.zeros((4, 2)))).shape == (4, 1)


def test_sampled_actions_spread_the_states_as_the_policy_covariance_says():
    """x_1 = A x_0 + B u_0 + c with u_0 ~ N(0, s^2): Var(x_1[0]) = 0.1^2 s^2 (x_0 spread 1e-12, no noise)."""
    task = i2c.tasks.make("linear", horizon=2)
    policy = _policy(2, cov=4.0)
    N = 4000
    sampled = i2c.evaluate(task, policy, rollouts=N, seed=1, noise=False, sample_policy=True)
    mean_only = i2c.evaluate(task, policy, rollouts=N, seed=1, noise=False)
    variance = sampled.states[:, 1, 0].var(ddof=1)
    # sample variance of N Gaussian draws: relative standard error sqrt(2 / (N - 1)) = 2.2 %; allow 4 of them
    assert variance == pytest.approx(0.01 * 4.0, rel=4 * np.sqrt(2 / (N - 1)))
    assert np.all(mean_only.actions == 0.0)
    assert sampled.actions[:, 0, 0].std() == pytest.approx(2.0, rel=0.05)


def test_sampled_rollouts_are_seeded_and_independent_of_the_others(linear):
    task = i2c.tasks.make("linear", horizon=5, noise_cov=1e-4 * np.eye(2))
    policy = _policy(5, cov=0.5)
    full = i2c.evaluate(task, policy, rollouts=4, seed=7, sample_policy=True)
    picked = i2c.evaluate(task, policy, seed=7, indices=[3, 1], sample_policy=True)
    assert np.array_equal(picked.states, full.states[[3, 1]]) and np.array_equal(picked.actions, full.actions[[3, 1]])
    # the sampled actions draw from their own stream: the x_0 and noise draws are those of the mean policy
    mean_only = i2c.evaluate(task, policy, rollouts=4, seed=7)
    assert np.array_equal(mean_only.states[:, 0], full.states[:, 0])
    assert not np.array_equal(i2c.evaluate(task, policy, rollouts=4, seed=8, sample_policy=True).actions,
                              full.actions)


def test_costs_are_the_task_cost_of_the_rollout(linear):
    ev = i2c.evaluate(linear, _policy(30), rollouts=3, seed=2)
    assert ev.costs == pytest.approx(linear.trajectory_cost(ev.states, ev.actions).sum(axis=1), rel=1e-12)
    assert set(ev.percentiles) == {10, 50, 90}
