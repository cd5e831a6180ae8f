"""LQR references, and the i2c posterior controller against them."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.estep import estep
from i2c_fg.graph import ControlGraph

from conftest import to_graph, to_task  # noqa: E402
from reference import dense_covariance, dlqr_gain, random_problem  # noqa: E402

#: Riccati and the smoother are different recursions; on these problems they meet to ~1e-12.
GAIN_TOL = 1e-8


def test_finite_horizon_lqr_with_dare_terminal_reproduces_dlqr():
    """With the infinite-horizon cost-to-go as terminal cost, every finite-horizon gain is dlqr's."""
    rng = np.random.default_rng(0)
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.3], [0.1, 0.0, 1.05]])
    B = rng.standard_normal((3, 2))
    Q = np.diag([1.0, 2.0, 0.5])
    R = np.array([[1.0, 0.2], [0.2, 0.5]])
    K_inf, P_inf = dlqr_gain(A, B, Q, R)
    T = 25
    F = np.broadcast_to(np.hstack([A, B]), (T, 3, 5))
    W = np.broadcast_to(np.block([[Q, np.zeros((3, 2))], [np.zeros((2, 3)), R]]), (T, 5, 5))
    sol = i2c.solve_lqr(F, np.zeros((T, 3)), W, np.zeros((T, 5)), P_inf, np.zeros(3))
    np.testing.assert_allclose(sol.K, np.broadcast_to(K_inf, sol.K.shape), atol=1e-10)
    np.testing.assert_allclose(sol.P[0], P_inf, rtol=1e-10)
    np.testing.assert_allclose(sol.k, 0.0, atol=1e-12)


def test_affine_tracking_lqr_minimises_the_cost():
    """The LQR trajectory's cost is below that of perturbed control sequences (first-order optimality)."""
    task = i2c.tasks.make("linear", horizon=20)
    sol = i2c.task_lqr(task)
    x, u = sol.rollout(task.x0.mean)
    best = task.trajectory_cost(x, u).sum()
    rng = np.random.default_rng(1)
    for _ in range(20):
        du = 1e-3 * rng.standard_normal(u.shape)
        xp = [task.x0.mean]
        for t in range(task.horizon):
            xp.append(task.dynamics(xp[-1][None], (u[t] + du[t])[None], t)[0])
        assert task.trajectory_cost(np.array(xp), u + du).sum() > best
    # the value function gives the optimal cost: x0^T P0 x0 - 2 p0^T x0 + const, so compare gradients
    grad = 2 * sol.P[0] @ task.x0.mean - 2 * sol.p[0]
    eps = 1e-5
    for i in range(2):
        e = np.zeros(2)
        e[i] = eps
        costs = []
        for sgn in (1, -1):
            xs, us = sol.rollout(task.x0.mean + sgn * e)
            costs.append(task.trajectory_cost(xs, us).sum())
        assert (costs[0] - costs[1]) / (2 * eps) == pytest.approx(grad[i], rel=1e-6)


@pytest.mark.parametrize("dx,du", [(2, 1), (4, 2)])
def test_one_estep_open_loop_deterministic_equals_lqr_with_prior_weight(dx, du):
    """Deterministic dynamics, prior N(mu_u, Sigma_u): K_t, k_t are LQR's with R + (alpha Sigma_u)^-1
    and the linear term pulling u towards mu_u."""
    p = random_problem(np.random.default_rng(dx), dx, du, T=20, noise=None, alpha=2.5)
    post, _ = estep(to_graph(p))
    policy = post.policy()
    lqr = i2c.task_lqr(to_task(p), control_prior=i2c.LinearGaussianPolicy(p.K, p.k, p.Spi), alpha=p.alpha)
    np.testing.assert_allclose(policy.K, lqr.K, rtol=0, atol=GAIN_TOL)
    np.testing.assert_allclose(policy.k, lqr.k, rtol=0, atol=GAIN_TOL)
    # and the dense posterior's conditional agrees too
    K_ref, k_ref = dense_covariance(p).gains()
    np.testing.assert_allclose(policy.K, K_ref, atol=GAIN_TOL)
    np.testing.assert_allclose(policy.k, k_ref, atol=GAIN_TOL)


def test_linear_task_one_estep_equals_lqr_and_gap_shrinks_like_one_over_sigma_u():
    task = i2c.tasks.make("linear")
    plain = i2c.task_lqr(task)
    gaps = []
    for sigma_u in (10.0, 100.0, 1000.0, 10000.0):
        prior = i2c.LinearGaussianPolicy.open_loop(np.zeros(1), sigma_u * np.eye(1), task.horizon, 2)
        post, _ = estep(ControlGraph.from_task(task, prior, alpha=1.0))
        reg = i2c.task_lqr(task, control_prior=prior, alpha=1.0)
        np.testing.assert_allclose(post.policy().K, reg.K, atol=GAIN_TOL)
        np.testing.assert_allclose(post.policy().k, reg.k, atol=GAIN_TOL)
        gaps.append(np.abs(post.policy().K - plain.K).max())
    ratios = np.array(gaps[:-1]) / np.array(gaps[1:])
    # gap ~ 1 / Sigma_u as Sigma_u grows: each tenfold increase shrinks it about tenfold
    # (measured 9.49, 9.95, 9.99; at Sigma_u = 1 the ratio is still 6.8)
    assert np.all((ratios > 9.0) & (ratios < 11.0)), ratios


@pytest.mark.parametrize("dx,du", [(2, 1), (4, 2)])
def test_one_estep_with_process_noise_equals_risk_sensitive_recursion(dx, du):
    p = random_problem(np.random.default_rng(10 + dx), dx, du, T=20, noise=0.2, alpha=1.5)
    post, _ = estep(to_graph(p))
    policy = post.policy()
    prior = i2c.LinearGaussianPolicy(p.K, p.k, p.Spi)
    risk = i2c.task_lqr(to_task(p), control_prior=prior, alpha=p.alpha, risk_sensitive=True)
    neutral = i2c.task_lqr(to_task(p), control_prior=prior, alpha=p.alpha, risk_sensitive=False)
    np.testing.assert_allclose(policy.K, risk.K, rtol=0, atol=GAIN_TOL)
    np.testing.assert_allclose(policy.k, risk.k, rtol=0, atol=GAIN_TOL)
    # plain LQR does not match: the noise regularises the value before each backup
    assert np.abs(policy.K - neutral.K).max() > 1e-3


def test_feedback_em_with_fixed_alpha_converges_to_plain_lqr():
    task = i2c.tasks.make("linear")
    plain = i2c.task_lqr(task)
    gaps = []

    def record(i, posterior, alpha):
        gaps.append(np.abs(posterior.policy().K - plain.K).max())

    solver = i2c.I2C(task, alpha=300.0, alpha_update="fixed", controller="feedback",
                     control_prior=i2c.Gaussian(np.zeros(1), 100.0 * np.eye(1)))
    result = solver.fit(iterations=25, callback=record)
    gaps = np.array(gaps)
    assert np.all(np.diff(gaps) <= 1e-12), gaps  # monotone trend
    # Each feedback prior is the last posterior conditional, so the prior precision accumulates
    # over iterations and the gap to plain LQR falls like 1 / iteration (measured 8.63e-5 -> 3.45e-6
    # in 25 iterations, exactly 1/25).
    n = len(gaps)
    assert gaps[-1] < 1.2 * gaps[0] / n
    assert gaps[-1] < 5e-6 * np.abs(plain.K).max()
    # the posterior mean trajectory follows the LQR rollout from the same x0
    x_lqr, _ = plain.rollout(result.posterior.state_mean[0])
    np.testing.assert_allclose(result.posterior.state_mean, x_lqr, atol=1e-4)


def test_smoothed_precision_is_forward_precision_plus_alpha_times_value():
    """Lambda_{x_t|T} = Lambda_{x_t, forward} + alpha P_t: the backward message is the value function."""
    p = random_problem(np.random.default_rng(21), 3, 2, T=15, noise=None, alpha=0.8)
    graph = to_graph(p)
    post, fwd = estep(graph)
    lqr = i2c.task_lqr(to_task(p), control_prior=i2c.LinearGaussianPolicy(p.K, p.k, p.Spi), alpha=p.alpha)
    Lam_post = np.linalg.inv(post.state_cov)
    Lam_fwd = np.linalg.inv(fwd.predicted_cov)
    # inverting covariances for the comparison costs digits: agreement is ~1e-10 relative here
    np.testing.assert_allclose(Lam_post - Lam_fwd, p.alpha * lqr.P, rtol=1e-7, atol=1e-7)
