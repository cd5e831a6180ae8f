"""The statistically linearised E-step: exact where it must be, and GTSAM agreement on nonlinear tasks."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.estep import estep
from i2c_fg.graph import ControlGraph

from conftest import to_graph, to_prior  # noqa: E402
from reference import random_problem  # noqa: E402

BACKENDS = {
    "linearize": i2c.Linearize(),
    "cubature": i2c.Cubature(),
    "unscented": i2c.Unscented(0.5, 2.0, 1.0),
    "gauss_hermite": i2c.GaussHermite(2),
    "monte_carlo": i2c.MonteCarlo(200, seed=1),
}


def _as_nonlinear(p):
    """The same linear problem, with dynamics and cost given as opaque batched functions."""
    A, B, c = p.A[0], p.B[0], p.c[0]
    dyn = i2c.FunctionDynamics(lambda x, u: x @ A.T + u @ B.T + c, p.dx, p.du, noise_cov=p.N[0])
    cost = i2c.QuadraticCost(p.z, p.W, h=lambda x, u: np.concatenate([x, u], 1), terminal_target=p.zT,
                             terminal_weight=p.WT, terminal_h=lambda x: 1.0 * x)
    return i2c.Task(dyn, cost, i2c.Gaussian(p.m0, p.P0), p.T)


@pytest.mark.parametrize("name", list(BACKENDS))
def test_every_backend_is_exact_on_a_linear_task(name):
    rng = np.random.default_rng(42)
    p = random_problem(rng, 3, 2, T=10, noise=0.05, feedback_prior=True)
    p.A[:], p.B[:], p.c[:], p.N[:] = p.A[0], p.B[0], p.c[0], p.N[0]   # time-invariant for the function form
    exact, _ = estep(to_graph(p))
    graph = ControlGraph.from_task(_as_nonlinear(p), to_prior(p), p.alpha)
    assert not graph.is_affine
    approx, _ = estep(graph, BACKENDS[name])
    # finite differences of an affine map are exact up to round-off over the step (~1e-11 here)
    tol = 1e-9
    np.testing.assert_allclose(approx.mean, exact.mean, rtol=0, atol=tol)
    np.testing.assert_allclose(approx.cov, exact.cov, rtol=0, atol=tol)
    np.testing.assert_allclose(approx.terminal.mean, exact.terminal.mean, atol=tol)
    np.testing.assert_allclose(approx.expected_cost, exact.expected_cost, rtol=1e-9)
    assert approx.log_likelihood == pytest.approx(exact.log_likelihood, rel=1e-9)


@pytest.mark.parametrize("name", ["linearize", "cubature", "unscented", "gauss_hermite"])
def test_gtsam_backward_pass_agrees_with_rts_on_the_pendulum(name):
    task = i2c.tasks.make("pendulum", horizon=40)
    result = i2c.I2C(task, inference=BACKENDS[name], controller="feedback").fit(iterations=5)
    graph = ControlGraph.from_task(task, result.prior, result.alpha)
    rts, _ = estep(graph, BACKENDS[name], smoother="rts")
    gt, _ = estep(graph, BACKENDS[name], smoother="gtsam")
    np.testing.assert_allclose(gt.mean, rts.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(gt.cov, rts.cov, rtol=0, atol=1e-8)
    np.testing.assert_allclose(gt.terminal.mean, rts.terminal.mean, atol=1e-8)


@pytest.mark.parametrize("name", list(BACKENDS))
def test_terminal_cost_shapes_the_smoothed_trajectory(name):
    """A terminal cost on the pendulum moves the smoothed x_T towards its target, in every backend."""
    base = i2c.tasks.make("pendulum", horizon=30)
    cost = base.cost
    no_terminal = i2c.Task(base.dynamics, i2c.QuadraticCost(cost.target, cost.weight, h=cost.h), base.x0, 30)
    target = np.array([np.pi - 0.5, 0.0])  # a displaced final state, z_T = x_T
    with_terminal = i2c.Task(base.dynamics, i2c.QuadraticCost(cost.target, cost.weight, h=cost.h,
                                                              terminal_target=target,
                                                              terminal_weight=np.diag([100.0, 1.0])), base.x0, 30)
    mu_u = 0.01 * np.random.default_rng(0).standard_normal((30, 1))
    prior = i2c.LinearGaussianPolicy.open_loop(mu_u, 2.0 * np.eye(1), 30, 2)
    posts = [estep(ControlGraph.from_task(t, prior, 0.1), BACKENDS[name])[0] for t in (no_terminal, with_terminal)]
    assert np.abs(posts[1].mean - posts[0].mean).max() > 1e-2
    d0 = abs(posts[0].terminal.mean[0] - target[0])
    d1 = abs(posts[1].terminal.mean[0] - target[0])
    assert d1 < 0.85 * d0, (d0, d1)  # measured: 0.47 -> 0.37 (linearize) in one E-step
    assert posts[1].expected_cost[-1] > 0 and posts[0].expected_cost[-1] == 0


def test_user_function_with_wrong_shape_is_reported_with_factor_and_step():
    def f(x, u):  # fine for one point (the Task probe), wrong for a batch
        return x if x.shape[0] == 1 else x[:, :1]

    task = i2c.Task(i2c.FunctionDynamics(f, 2, 1), i2c.QuadraticCost(np.zeros(3), np.eye(3)),
                    i2c.Gaussian(np.zeros(2), np.eye(2)), 5)
    message = r"dynamics factor: function returned shape \[6, 1\] for 6 points, expected \[6, 2\]"
    with pytest.raises(i2c.NumericalError, match=message + r".*EM iteration 1, time step 0"):
        i2c.I2C(task, inference="cubature").fit(iterations=1)


def test_cost_function_with_non_finite_values_is_reported():
    def h(x, u):  # undefined for |x_1| > 2: the state drifts there at t = 3 (x_1 = 0.7 t)
        z = np.concatenate([x, u], 1)
        return np.where(np.abs(z[:, :1]) > 2.0, np.nan, z)

    dyn = i2c.LinearDynamics(np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[0.0], [1e-3]]))
    task = i2c.Task(dyn, i2c.QuadraticCost(np.zeros(3), 1e-6 * np.eye(3), h=h),
                    i2c.Gaussian(np.array([0.0, 0.7]), 1e-6 * np.eye(2)), 8)
    with pytest.raises(i2c.NumericalError, match=r"cost factor: function returned non-finite values") as info:
        i2c.I2C(task, inference="cubature", alpha_update="fixed").fit(iterations=1)
    assert info.value.time_step == 3 and info.value.iteration == 1


def test_certainty_equivalent_planning_ignores_the_process_noise():
    base = i2c.tasks.make("pendulum", horizon=30)
    loud = i2c.Task(i2c.FunctionDynamics(base.dynamics.f, 2, 1, noise_cov=1e-2 * np.eye(2)), base.cost, base.x0, 30)
    prior = base.settings.control_prior
    prior = i2c.LinearGaussianPolicy(prior.K[:30], prior.k[:30], prior.cov[:30])
    s = estep(ControlGraph.from_task(loud, prior, 0.1, stochastic=True), i2c.Cubature())[0]
    ce = estep(ControlGraph.from_task(loud, prior, 0.1, stochastic=False), i2c.Cubature())[0]
    quiet = i2c.Task(i2c.FunctionDynamics(base.dynamics.f, 2, 1), base.cost, base.x0, 30)
    ref = estep(ControlGraph.from_task(quiet, prior, 0.1), i2c.Cubature())[0]
    np.testing.assert_allclose(ce.mean, ref.mean, atol=1e-12)
    assert np.trace(s.state_cov[-1]) > 2 * np.trace(ce.state_cov[-1])  # measured 0.87 against 0.37


def test_linearize_uses_the_models_jacobian_when_given():
    from i2c_fg.tasks import pendulum

    def jacobian(x, u):
        theta = x[:, 0]
        dt, a = pendulum.DT, 1.5 * pendulum.G / pendulum.LENGTH
        saturated = np.abs(u[:, 0]) > pendulum.U_MAX
        dacc = np.stack([a * np.cos(theta), np.full_like(theta, -pendulum.DAMPING),
                         np.where(saturated, 0.0, 3.0)], axis=1)  # d thetaddot / d (theta, thetadot, u)
        dv = dt * dacc + np.array([0.0, 1.0, 0.0])
        dth = dt * dv + np.array([1.0, 0.0, 0.0])
        return np.stack([dth, dv], axis=1)

    calls = []
    base = i2c.tasks.make("pendulum", horizon=20)
    jac = lambda x, u: calls.append(1) or jacobian(x, u)
    with_jac = i2c.Task(i2c.FunctionDynamics(pendulum.dynamics, 2, 1, noise_cov=base.dynamics.noise_cov,
                                             jacobian=jac), base.cost, base.x0, 20)
    assert len(calls) == 1  # the Task's probe of its shape at the initial state
    calls.clear()
    prior = i2c.LinearGaussianPolicy.open_loop(np.full((20, 1), 0.3), np.eye(1), 20, 2)
    fd = estep(ControlGraph.from_task(base, prior, 0.1), i2c.Linearize())[0]
    exact = estep(ControlGraph.from_task(with_jac, prior, 0.1), i2c.Linearize())[0]
    assert len(calls) == 20  # one Jacobian per dynamics factor
    np.testing.assert_allclose(exact.mean, fd.mean, atol=1e-7)
    np.testing.assert_allclose(exact.cov, fd.cov, atol=1e-7)


def test_gtsam_agrees_with_rts_under_the_expert_prior():
    """The expert prior's Gaussian form depends on the forward belief; the exported graph carries it."""
    task = i2c.tasks.make("pendulum", horizon=40)
    result = i2c.I2C(task, controller="expert").fit(iterations=5, polish=0)
    assert isinstance(result.prior, i2c.ExpertPolicy)
    graph = ControlGraph.from_task(task, result.prior, result.alpha)
    assert not graph.is_affine
    rts, _ = estep(graph, i2c.Cubature(), smoother="rts")
    gt, _ = estep(graph, i2c.Cubature(), smoother="gtsam")
    np.testing.assert_allclose(gt.mean, rts.mean, atol=1e-8)
    np.testing.assert_allclose(gt.cov, rts.cov, atol=1e-8)


def test_calibrated_alpha_on_a_nonlinear_task():
    """alpha calibrated once on the simulated prior of the pendulum: finite, positive, then frozen."""
    task = i2c.tasks.make("pendulum", horizon=40)
    result = i2c.I2C(task, alpha_update="calibrated").fit(iterations=3)
    alphas = result.history.alpha
    assert np.isfinite(alphas[0]) and alphas[0] > 0 and np.all(alphas == alphas[0])
