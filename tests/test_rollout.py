"""The shared rollout loop against hand-written recursions, on the model and on a plant object."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg import kernels
from i2c_fg.rollout import AffineModel, affine_rollouts, rollout, summed_costs

#: Exact arithmetic paths (same operations in another order): round-off only.
EXACT = 1e-12


def _policy(T: int, dx: int, du: int, seed: int = 0) -> i2c.LinearGaussianPolicy:
    rng = np.random.default_rng(seed)
    return i2c.LinearGaussianPolicy(0.1 * rng.standard_normal((T, du, dx)), rng.standard_normal((T, du)),
                                    np.broadcast_to(0.3 * np.eye(du), (T, du, du)))


def test_linear_task_rollout_is_the_affine_recursion_batched_and_unbatched():
    task = i2c.tasks.make("linear", horizon=12)
    A, B = np.array([[1.1, 0.0], [0.1, 1.1]]), np.array([[0.1], [0.0]])
    c = np.array([1.0, -1.0]) - A @ np.array([1.0, -1.0])
    policy = _policy(12, 2, 1)
    rng = np.random.default_rng(1)
    x0, eta = rng.standard_normal((3, 2)), 0.01 * rng.standard_normal((3, 12, 2))
    x, u = rollout(task, policy, x0, eta)
    assert x.shape == (3, 13, 2) and u.shape == (3, 12, 1)
    for n in range(3):
        xr = x0[n].copy()
        for t in range(12):
            ur = policy.K[t] @ xr + policy.k[t]
            assert np.abs(u[n, t] - ur).max() < EXACT
            xr = A @ xr + B @ ur + c + eta[n, t]
            assert np.abs(x[n, t + 1] - xr).max() < EXACT
        single = rollout(task, policy, x0[n], eta[n])
        assert single.x.shape == (13, 2) and np.abs(single.x - x[n]).max() < EXACT


def test_the_action_is_saturated_by_the_task_and_the_commanded_one_returned():
    task = i2c.tasks.make("pendulum", horizon=3)
    push = i2c.LinearGaussianPolicy(np.zeros((3, 1, 2)), np.full((3, 1), 7.0), np.ones((3, 1, 1)))
    x, u = rollout(task, push, np.array([np.pi, 0.0]))
    assert np.all(u == 7.0)  # commanded, what the cost penalises
    theta, omega, dt = np.pi, 0.0, 0.05
    for t in range(3):  # the pendulum's equation written out, torque clipped at 2 N m
        omega = omega + dt * (1.5 * 9.80665 * np.sin(theta) - 0.01 * omega + 3.0 * 2.0)
        theta = theta + dt * omega
        assert np.abs(x[t + 1] - [theta, omega]).max() < EXACT


class RecordingPlant:
    """A plant stepping x' = F [x; u] + c, recording its resets."""

    def __init__(self, model: AffineModel) -> None:
        self.model, self.resets, self.x = model, [], None
        self.t = 0

    def reset(self, x0):
        self.x = np.array(x0, dtype=float)
        self.resets.append(self.x.copy())
        return self.x

    def step(self, u):
        self.x = self.model.transition(self.x[None], np.atleast_2d(u), self.t)[0]
        self.t = (self.t + 1) % self.model.horizon
        return self.x


def test_a_plant_rollout_injects_the_noise_by_reset_and_matches_the_model():
    rng = np.random.default_rng(2)
    T, dx, du = 6, 3, 2
    model = AffineModel(rng.standard_normal((T, dx, dx + du)) * 0.5, rng.standard_normal((T, dx)))
    policy = _policy(T, dx, du, seed=3)
    x0, eta = rng.standard_normal((2, dx)), rng.standard_normal((2, T, dx))
    plant = RecordingPlant(model)
    on_plant = rollout(model, policy, x0, eta, plant=plant)
    on_model = rollout(model, policy, x0, eta)
    assert np.abs(on_plant.x - on_model.x).max() < EXACT
    assert len(plant.resets) == 2 * (T + 1)  # one reset to x_0 and one per disturbed step, per rollout
    assert np.abs(plant.resets[T + 1] - x0[1]).max() == 0.0
    quiet = RecordingPlant(model)
    rollout(model, policy, x0, None, plant=quiet)
    assert len(quiet.resets) == 2  # no disturbance: only the initial resets


def test_sampled_actions_follow_the_policy_gaussian_and_per_rollout_streams_are_independent():
    model = AffineModel(np.concatenate([np.eye(2), np.eye(2)], axis=1)[None], np.zeros((1, 2)))
    S = np.array([[0.5, 0.2], [0.2, 0.3]])
    policy = i2c.LinearGaussianPolicy(np.array([[[1.0, 0.0], [0.5, -1.0]]]), np.array([[0.3, -0.2]]), S[None])
    N = 20_000
    x0 = np.tile([1.0, 2.0], (N, 1))
    _, u = rollout(model, policy, x0, actions_rng=np.random.default_rng(4))
    mean = policy.K[0] @ [1.0, 2.0] + policy.k[0]
    # Monte Carlo: the sample mean within 5 standard errors, the covariance within 5 % of its scale
    assert np.all(np.abs(u[:, 0].mean(0) - mean) < 5 * np.sqrt(np.diag(S) / N))
    assert np.abs(np.cov(u[:, 0].T) - S).max() < 0.05 * np.abs(S).max()
    streams = [np.random.default_rng([9, i]) for i in range(3)]
    batch = rollout(model, policy, x0[:3], actions_rng=streams)
    alone = rollout(model, policy, x0[2], actions_rng=[np.random.default_rng([9, 2])])
    assert np.abs(batch.u[2] - alone.u).max() == 0.0


@pytest.mark.parametrize("kwargs, message", [
    ({"x0": np.zeros(3)}, "x0 must have shape"),
    ({"noise": np.zeros((4, 2))}, "noise must have shape"),
    ({"plant": object()}, "plant must have reset"),
    ({"actions_rng": [np.random.default_rng(0)] * 2}, "actions_rng must be"),
    ({"policy": lambda t, x, rng=None: np.zeros((x.shape[0], 2))}, "policy must return actions of shape"),
    ({"policy": _policy(5, 2, 1)}, "policy must have the task's horizon 3"),
    ({"policy": _policy(3, 3, 1)}, "policy must have the task's state dimension dx 2"),
])
def test_bad_rollout_arguments_name_themselves(kwargs, message):
    task = i2c.tasks.make("linear", horizon=3)
    arguments = {"policy": _policy(3, 2, 1), "x0": np.zeros(2)} | kwargs
    policy, x0 = arguments.pop("policy"), arguments.pop("x0")
    with pytest.raises(ValueError, match=message):
        rollout(task, policy, x0, **arguments)


def test_lqr_rollout_is_the_shared_loop_on_the_affine_model():
    task = i2c.tasks.make("linear", horizon=8)
    lqr = i2c.task_lqr(task)
    x, u = lqr.rollout(task.x0.mean)
    xr = task.x0.mean.copy()
    for t in range(8):
        ur = lqr.K[t] @ xr + lqr.k[t]
        xr = task.transition(xr[None], ur[None], t)[0]
        assert np.abs(u[t] - ur).max() < EXACT and np.abs(x[t + 1] - xr).max() < 1e-10


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "quadcopter"])
def test_compiled_affine_rollouts_equal_the_python_rollout(name):
    """rollout.affine_rollouts runs in one compiled call for the built-in (numba) tasks: the same states,
    actions and costs as the Python rollout of the same controllers through Task.transition."""
    task = i2c.tasks.make(name)
    assert kernels.is_compiled(task.dynamics.f)  # so affine_rollouts takes its compiled path
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    rng = np.random.default_rng(5)
    low, high = task.action_limits
    ubar = rng.uniform(low, high, (T, du))
    K, k = 0.05 * rng.standard_normal((T, du, dx)), rng.standard_normal((T, du))
    xbar = task.x0.mean + 0.1 * rng.standard_normal((T + 1, dx))
    alphas = np.array([1.0, 0.3, 0.01])
    for clip in (False, True):
        x, u, costs = affine_rollouts(task, ubar, K, k, xbar, alphas, clip=clip)

        def controller(t, states, clip=clip):
            a = ubar[t] + alphas[:, None] * k[t] + (states - xbar[t]) @ K[t].T
            return np.clip(a, low, high) if clip else a

        ref_x, ref_u = rollout(task, controller, np.repeat(task.x0.mean[None], 3, axis=0))
        np.testing.assert_allclose(x, ref_x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(u, ref_u, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(costs, task.trajectory_cost(ref_x, ref_u).sum(axis=1), rtol=1e-12)


def test_affine_rollouts_of_a_numpy_model_call_it_back_from_the_compiled_loop():
    """The same rollouts for a task whose f and h are plain Python callables (called back through
    kernels.python_functions), and the user's exception comes out of it unchanged."""
    base = i2c.tasks.make("pendulum")
    c = base.cost
    calls = {"n": 0}

    def f(x, u):
        calls["n"] += 1
        if calls["n"] > 10**6:
            raise RuntimeError("the user's f failed")
        return base.dynamics.f(x, u)

    dyn = i2c.FunctionDynamics(f, 2, 1, noise_cov=base.dynamics.noise_cov)
    cost = i2c.QuadraticCost(c.target, c.weight, h=lambda x, u: c.h(x, u), terminal_target=c.terminal_target,
                             terminal_weight=c.terminal_weight, terminal_h=lambda x: c.terminal_h(x))
    task = i2c.Task(dyn, cost, base.x0, base.horizon, action_limits=base.action_limits)
    rng = np.random.default_rng(6)
    ubar, K = rng.uniform(-1.0, 1.0, (100, 1)), 0.05 * rng.standard_normal((100, 1, 2))
    x, u, costs = affine_rollouts(task, ubar, K)
    ref_x, ref_u, ref_costs = affine_rollouts(base, ubar, K)  # the compiled task
    np.testing.assert_allclose(x, ref_x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(costs, ref_costs, rtol=1e-12)
    assert calls["n"] > 100  # called back once per step (the Task's probe was the first)
    calls["n"] = 10**6
    with pytest.raises(RuntimeError, match="the user's f failed"):
        affine_rollouts(task, ubar, K)


@pytest.mark.parametrize("name", ["pendulum", "double_cartpole", "quadcopter", "linear"])
def test_summed_costs_are_the_per_step_costs_summed(name):
    """The rollout monitor's one-call costing (features of every step at once, the quadratic forms compiled)
    against Task.trajectory_cost's step-by-step costs, to round-off, time-varying weights included."""
    task = i2c.tasks.make(name)
    rng = np.random.default_rng(3)
    x = rng.standard_normal((4, task.horizon + 1, task.dim_x))
    u = rng.standard_normal((4, task.horizon, task.dim_u))
    expected = task.trajectory_cost(x, u).sum(axis=1)
    np.testing.assert_allclose(summed_costs(task, x, u), expected, rtol=1e-13)
    cost = task.cost
    Z, W = cost.targets(task.horizon)
    ramp = np.linspace(0.5, 2.0, task.horizon)[:, None, None] * W  # time-varying weights
    varying = i2c.QuadraticCost(Z, ramp, h=cost.h, terminal_target=cost.terminal_target,
                                terminal_weight=cost.terminal_weight, terminal_h=cost.terminal_h)
    task = i2c.Task(task.dynamics, varying, task.x0, task.horizon, name=name, settings=task.settings,
                    action_limits=task.action_limits, dt=task.dt)
    np.testing.assert_allclose(summed_costs(task, x, u), task.trajectory_cost(x, u).sum(axis=1), rtol=1e-13)
