"""The baselines against independent references: exact LQR, analytic Jacobians, an enumerated box QP, a dense
trajectory-distribution KL, the numpy task models and the best known pendulum cost."""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg import baselines
from i2c_fg.baselines import _common
from i2c_fg.tasks import pendulum as pendulum_module

#: Best known pendulum cost (CasADi + IPOPT multiple shooting on this library's task).
PENDULUM_BEST = 12586.49
#: One iLQR iteration on a linear-quadratic task is the LQR solution up to rounding of the two recursions.
LQR_TOL = 1e-9
#: ME-iLQG at a loose bound runs at eta_min = 1e-16, so its gains differ from iLQR's by ~1e-16 relative.
LOOSE_TOL = 1e-6
#: CasADi and numpy evaluate the same closed forms: they agree to rounding.
MODEL_TOL = 1e-12


def custom_task(name: str = "mystery") -> i2c.Task:
    """A nonlinear task without a CasADi model (and without default KL bound)."""
    dynamics = i2c.FunctionDynamics(lambda x, u: x + 0.1 * np.sin(x) + 0.1 * u, 1, 1)
    cost = i2c.QuadraticCost(np.zeros(2), np.eye(2))
    return i2c.Task(dynamics, cost, i2c.Gaussian(np.ones(1), 1e-4 * np.eye(1)), 10, name=name)


# ---- shared machinery ---------------------------------------------------------------------------------------

def test_pendulum_jacobian_matches_the_analytic_one_inside_and_on_the_limits():
    task = i2c.tasks.make("pendulum")
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(-4, 4, 50), rng.uniform(-5, 5, 50)])
    u = np.concatenate([rng.uniform(-2, 2, (46, 1)), [[2.0], [-2.0], [2.5], [-3.0]]])
    F = _common.dynamics_jacobian(task, x, u)
    p = pendulum_module
    a = 1.5 * p.G / p.LENGTH * np.cos(x[:, 0])
    b = 3.0 / (p.MASS * p.LENGTH**2) * (np.abs(u[:, 0]) <= p.U_MAX)  # on the limit: the plant's authority
    dt = p.DT
    reference = np.empty_like(F)
    reference[:, 1] = np.column_stack([dt * a, np.full(50, 1 - dt * p.DAMPING), dt * b])
    reference[:, 0] = np.column_stack([1 + dt * dt * a, np.full(50, dt * (1 - dt * p.DAMPING)), dt * dt * b])
    np.testing.assert_allclose(F, reference, rtol=0, atol=1e-8)  # central differences at h = 1e-5: O(h^2)


def test_box_qp_matches_an_enumeration_of_active_sets():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = 3
        G = rng.standard_normal((n, n))
        H, g = G @ G.T + 0.1 * np.eye(n), 3.0 * rng.standard_normal(n)
        lower, upper = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
        best, best_value = None, np.inf
        for sides in itertools.product((-1, 0, 1), repeat=n):  # -1 at lower, 1 at upper, 0 free
            x = np.where(np.array(sides) < 0, lower, upper)
            free = np.array(sides) == 0
            if free.any():
                x[free] = np.linalg.solve(H[np.ix_(free, free)], -(g[free] + H[np.ix_(free, ~free)] @ x[~free]))
            if np.all(x >= lower - 1e-12) and np.all(x <= upper + 1e-12):
                value = 0.5 * x @ H @ x + g @ x
                if value < best_value:
                    best, best_value = x, value
        x, free, _ = _common.box_qp(H, g, lower, upper, np.zeros(n))
        np.testing.assert_allclose(x, best, atol=1e-9)
        assert np.all(free == ((x > lower) & (x < upper)) | (np.abs(g + H @ x) < 1e-9))


# ---- iLQR --------------------------------------------------------------------------------------------------

def test_ilqr_one_iteration_is_lqr_on_the_linear_task():
    task = i2c.tasks.make("linear")
    result = baselines.ilqr(task, iterations=1, lambda_init=0.0)  # no Levenberg-Marquardt damping: a Newton step
    lqr = i2c.task_lqr(task)  # no control prior, risk neutral: plain LQR
    x, u = lqr.rollout(task.x0.mean)
    np.testing.assert_allclose(result.policy.K, lqr.K, rtol=0, atol=LQR_TOL)
    np.testing.assert_allclose(result.policy.k, lqr.k, rtol=0, atol=LQR_TOL * np.abs(lqr.k).max())
    np.testing.assert_allclose(result.states, x, rtol=0, atol=LQR_TOL * np.abs(x).max())
    np.testing.assert_allclose(result.actions, u, rtol=0, atol=LQR_TOL * np.abs(u).max())
    assert result.cost == pytest.approx(task.trajectory_cost(x, u).sum(), rel=1e-12)


def test_ilqr_swings_the_pendulum_up_to_the_best_known_cost():
    task = i2c.tasks.make("pendulum")
    # the original lambda_0 = 1 ends in a local minimum (15,757: through upright and round to -2 pi);
    # lambda_0 = 100 damps the first steps and reaches the best known from the same seed-0 guess as i2c
    result = baselines.ilqr(task, iterations=300, seed=0, lambda_init=100.0)
    assert result.converged
    assert result.cost <= 1.02 * PENDULUM_BEST  # measured 12,586.49 in ~210 iterations
    assert np.all(np.abs(result.actions) <= 2.0 + 1e-12)  # the box QP keeps the commands inside the limits
    assert np.all(np.diff(result.history.cost) <= 0.0)
    assert task.success(result.states[-1])


# ---- ME-iLQG -----------------------------------------------------------------------------------------------

def test_me_ilqg_with_a_loose_bound_is_ilqr():
    task = i2c.tasks.make("linear")
    reference = baselines.ilqr(task, iterations=1, lambda_init=0.0)
    result = baselines.me_ilqg(task, kl_bound=1e6, iterations=1)
    assert result.history.eta[0] == 1e-16  # the bound is loose at the smallest eta
    np.testing.assert_allclose(result.policy.K, reference.policy.K, rtol=0, atol=LOOSE_TOL)
    np.testing.assert_allclose(result.policy.k, reference.policy.k, rtol=0, atol=LOOSE_TOL)
    np.testing.assert_allclose(result.actions, reference.actions, rtol=0, atol=LOOSE_TOL)
    np.testing.assert_allclose(result.states, reference.states, rtol=0, atol=LOOSE_TOL)


def test_me_ilqg_keeps_each_step_within_the_kl_bound_on_the_pendulum():
    task = i2c.tasks.make("pendulum")
    result = baselines.me_ilqg(task, iterations=6, dual_tol=1e-3)  # the paper's epsilon = 0.07
    epsilon = 0.07
    assert np.all(result.history.kl <= epsilon)
    assert np.all(result.history.kl >= (1 - 1e-3) * epsilon)  # the bound is active: the dual search's tolerance
    assert result.history.cost[-1] < result.history.cost[0]


def dense_trajectory_gaussian(task: i2c.Task, policy: i2c.LinearGaussianPolicy, noise: np.ndarray):
    """Mean and covariance of v = [x_0, u_0, x_1, ..., x_T] under a linear policy and linear dynamics, from the
    affine map of the independent noises (x_0, eps_0, eta_0, eps_1, ...)."""
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    A, B, c = task.dynamics.A, task.dynamics.B, task.dynamics.c
    n_w = dx + T * (du + dx)
    means, maps = [], []
    x_mean, x_map = task.x0.mean.copy(), np.zeros((dx, n_w))
    x_map[:, :dx] = np.linalg.cholesky(task.x0.cov)
    col = dx
    for t in range(T):
        u_mean = policy.K[t] @ x_mean + policy.k[t]
        u_map = policy.K[t] @ x_map
        u_map[:, col: col + du] = np.linalg.cholesky(policy.cov[t])
        col += du
        means += [x_mean, u_mean]
        maps += [x_map, u_map]
        x_mean, x_map = A @ x_mean + B @ u_mean + c, A @ x_map + B @ u_map
        x_map[:, col: col + dx] = np.linalg.cholesky(noise)
        col += dx
    means.append(x_mean)
    maps.append(x_map)
    G = np.vstack(maps)
    return np.concatenate(means), G @ G.T


def dense_kl(m1, S1, m2, S2) -> float:
    L2 = np.linalg.cholesky(S2)
    M = np.linalg.solve(L2, np.linalg.cholesky(S1))
    d = np.linalg.solve(L2, m2 - m1)
    return 0.5 * (np.sum(M * M) - m1.size + d @ d + 2 * np.sum(np.log(np.diag(L2)))
                  - 2 * np.sum(np.log(np.diag(np.linalg.cholesky(S1)))))


def test_me_ilqg_kl_equals_the_dense_trajectory_kl_on_a_noisy_linear_task():
    noise = 0.01 * np.eye(2)
    task = i2c.tasks.make("linear", horizon=20, noise_cov=noise, x0_cov=0.01)
    u0 = 0.01 * np.random.default_rng(0).standard_normal((20, 1))
    result = baselines.me_ilqg(task, kl_bound=5.0, iterations=1, initial_std=2.0)
    previous = i2c.LinearGaussianPolicy.open_loop(u0, 4.0 * np.eye(1), 20, 2)
    kl = dense_kl(*dense_trajectory_gaussian(task, result.policy, noise),
                  *dense_trajectory_gaussian(task, previous, noise))
    assert kl == pytest.approx(result.history.kl[0], rel=1e-8)
    assert (1 - 1e-3) * 5.0 <= kl <= 5.0 * (1 + 1e-8)


# ---- SQP ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["linear", "pendulum", "cartpole", "double_cartpole"])
def test_casadi_model_equals_the_library_model(name):
    task = i2c.tasks.make(name)
    model = baselines.casadi_model(task, saturate=True)
    dx, du, T = task.dim_x, task.dim_u, task.horizon
    x, u = ca.SX.sym("x", dx), ca.SX.sym("u", du)
    rng = np.random.default_rng(1)
    X = task.x0.mean + rng.standard_normal((20, dx))
    U = 4.0 * rng.standard_normal((20, du)) * (1.0 if task.action_limits is None else task.action_limits[1])
    for t in (0, T - 1):
        f = ca.Function("f", [x, u], [model.transition(x, u, t), model.stage(x, u, t)])
        for i in range(20):
            x_next, c = (np.array(v).ravel() for v in f(X[i], U[i]))
            reference = task.transition(X[i: i + 1], U[i: i + 1], t)[0]
            np.testing.assert_allclose(x_next, reference, rtol=MODEL_TOL, atol=MODEL_TOL)
            assert c[0] == pytest.approx(task.cost.stage(X[i: i + 1], U[i: i + 1], t)[0], rel=MODEL_TOL)
    fT = ca.Function("fT", [x], [model.terminal(x)])
    costs = task.trajectory_cost(np.repeat(X[:, None], T + 1, axis=1), np.zeros((20, T, du)))[:, -1]
    np.testing.assert_allclose([float(fT(X[i])) for i in range(20)], costs, rtol=MODEL_TOL, atol=MODEL_TOL)


def test_sqp_reaches_the_best_known_pendulum_cost():
    task = i2c.tasks.make("pendulum")
    result = baselines.sqp(task, seed=0)
    assert result.converged
    assert result.cost == pytest.approx(PENDULUM_BEST, rel=1e-3)  # measured 12,586.488
    assert result.policy.K.any()  # TV-LQR feedback about the plan


# ---- CEM ---------------------------------------------------------------------------------------------------

def test_cem_is_reproducible_and_improves_the_cost():
    task = i2c.tasks.make("pendulum")
    options = dict(population=40, elites=5, iterations=8)
    first = baselines.solve("cem", task, seed=3, **options)
    second = baselines.cem(task, seed=3, **options)
    other = baselines.cem(task, seed=4, **options)
    assert np.array_equal(first.actions, second.actions) and np.array_equal(first.history.cost, second.history.cost)
    assert not np.array_equal(first.actions, other.actions)
    start = task.trajectory_cost(*_common.open_loop_rollout(task, _common.initial_guess(task, 3, None))).sum()
    assert first.cost < 0.9 * start
    assert not first.policy.K.any()


# ---- bad input ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("call, argument", [
    (lambda t: baselines.solve("lbfgs", t), "method"),
    (lambda t: baselines.ilqr(t, iterations=0), "iterations"),
    (lambda t: baselines.me_ilqg(t, iterations=-1), "iterations"),
    (lambda t: baselines.cem(t, population=4, elites=5), "population"),
    (lambda t: baselines.cem(t, elites=0), "elites"),
    (lambda t: baselines.me_ilqg(t, kl_bound=-1.0), "kl_bound"),
    (lambda t: baselines.ilqr(t, initial_actions=np.zeros((3, 1))), "initial_actions"),
    (lambda t: baselines.ilqr(t, lambda_factor=0.5), "lambda_factor"),
    (lambda t: baselines.ilqr("pendulum"), "task"),
    (lambda t: baselines.sqp(custom_task()), "CasADi model"),
    (lambda t: baselines.me_ilqg(custom_task()), "kl_bound"),
])
def test_bad_input_raises_naming_the_argument(call, argument):
    task = i2c.tasks.make("pendulum")
    with pytest.raises(ValueError, match=argument):
        call(task)
