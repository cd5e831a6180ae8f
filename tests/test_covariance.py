"""Covariance control: the terminal-distribution E-step against a dense joint Gaussian, EM on the linear and
pendulum tasks checked by exact propagation and by rollouts, the KL against a closed form, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.covariance import (
    FixedBeta,
    HarmonicBeta,
    LinearBeta,
    closed_loop,
    control_energy,
    kl_gaussian,
    terminal_estep,
)
from i2c_fg.estep import estep
from i2c_fg.factors.terminal import TerminalDistributionFactor
from i2c_fg.graph import ControlGraph

from reference import dense_covariance, random_problem, random_spd

#: The recursions and the dense solves differ only by round-off on these well-conditioned problems.
EXACT = 1e-9
#: An independent dense computation on the linear problem: KL 8e-15 after 15 iterations; the goal is <= 1e-6.
LINEAR_KL = 1e-6
#: The issue's goal for the pendulum's 2,000 stochastic rollouts.
PENDULUM_KL = 0.05


# --- the dense reference --------------------------------------------------------------------------

def dense_tempered(p, target_mean: np.ndarray, target_cov: np.ndarray, beta: float):
    """The dense joint Gaussian of v = [x_0, u_0, ..., x_T] given the stage costs, with x_T's marginal
    N(m, P) replaced by p*(x_T) p(x_T)^beta: v_rest | x_T is kept, so mean' = mean + G (s - m),
    cov' = cov + G (S - P) G^T, G = Cov(v, x_T) P^-1 (written from scratch with explicit inverses)."""
    ref = dense_covariance(p)
    sT = p.index(p.T)
    m, P = ref.v_mean[sT], ref.v_cov[sT, sT]
    S = np.linalg.inv(np.linalg.inv(target_cov) + beta * np.linalg.inv(P))
    s = S @ (np.linalg.inv(target_cov) @ target_mean + beta * np.linalg.inv(P) @ m)
    G = ref.v_cov[:, sT] @ np.linalg.inv(P)
    mean = ref.v_mean + G @ (s - m)
    cov = ref.v_cov + G @ (S - P) @ G.T
    return ref.__class__(p, mean, 0.5 * (cov + cov.T))


def _task_and_prior(p, target: i2c.Gaussian):
    dynamics = i2c.LinearDynamics(p.A, p.B, c=p.c, noise_cov=p.N)
    task = i2c.Task(dynamics, i2c.QuadraticCost(p.z, p.W), i2c.Gaussian(p.m0, p.P0), p.T,
                    terminal_distribution=target)
    return task, i2c.LinearGaussianPolicy(p.K, p.k, p.Spi)


def _problem(seed: int, target_scale: float):
    rng = np.random.default_rng(seed)
    p = random_problem(rng, 3, 2, T=10, noise=0.05, feedback_prior=True)
    p.WT = np.zeros((3, 3))  # no terminal cost: the dense reference conditions on the stage costs only
    # the existence condition: Sigma* >= Sigma_eta of the last step
    target = i2c.Gaussian(rng.standard_normal(3), random_spd(rng, 3, target_scale) + p.N[-1])
    return p, target


def _assert_matches(post, ref):
    np.testing.assert_allclose(post.mean, ref.mean, rtol=0, atol=EXACT)
    np.testing.assert_allclose(post.cov, ref.cov, rtol=0, atol=EXACT)
    np.testing.assert_allclose(post.terminal.mean, ref.terminal[0], rtol=0, atol=EXACT)
    np.testing.assert_allclose(post.terminal.cov, ref.terminal[1], rtol=0, atol=EXACT)


@pytest.mark.parametrize("beta", [0.0, 0.3, 1.0])
def test_factor_estep_equals_dense_joint_with_the_tempered_terminal_marginal(beta):
    """The factor in the graph, through the forward filter and all three backward passes (a tight target,
    so its information is PSD), and the covariance-form terminal E-step, against the dense reference."""
    p, target = _problem(5, 0.05)
    task, prior = _task_and_prior(p, target)
    graph = ControlGraph.from_task(task, prior, p.alpha).with_beta(beta)
    ref = dense_tempered(p, target.mean, target.cov, beta)
    for smoother in ("information", "rts", "gtsam"):
        _assert_matches(estep(graph, smoother=smoother)[0], ref)
    _assert_matches(terminal_estep(graph)[0], ref)


def test_beta_one_is_the_plain_measurement_and_beta_zero_the_target():
    p, target = _problem(6, 0.05)
    task, prior = _task_and_prior(p, target)
    graph = ControlGraph.from_task(task, prior, p.alpha)
    # beta = 1: the terminal cost x_T = mu* + N(0, Sigma*), i.e. z*_T = mu*, alpha W_T = Sigma*^-1
    p_cost = dataclasses.replace(p, zT=target.mean, WT=np.linalg.inv(target.cov) / p.alpha)
    _assert_matches(estep(graph.with_beta(1.0))[0], dense_covariance(p_cost))
    smoothed = estep(graph.with_beta(0.0))[0].terminal
    np.testing.assert_allclose(smoothed.mean, target.mean, rtol=0, atol=EXACT)
    np.testing.assert_allclose(smoothed.cov, target.cov, rtol=0, atol=EXACT)


def test_a_wide_tempered_target_needs_the_terminal_estep():
    """A target wider than the tempered prediction is negative information: the factor raises, the
    covariance-form E-step is still exact."""
    p, target = _problem(7, 50.0)
    task, prior = _task_and_prior(p, target)
    graph = ControlGraph.from_task(task, prior, p.alpha).with_beta(0.0)
    with pytest.raises(i2c.NumericalError, match="tighter than the tempered target|tighter than the target"):
        estep(graph)
    _assert_matches(terminal_estep(graph)[0], dense_tempered(p, target.mean, target.cov, 0.0))


# --- EM -------------------------------------------------------------------------------------------

def test_linear_covariance_reaches_the_target_by_exact_propagation():
    task = i2c.tasks.make("linear_covariance")
    result = i2c.I2C(task).fit()
    assert result.history.iterations == 15
    law = closed_loop(task, result.policy)  # the stochastic policy through the true dynamics, noise included
    kl = kl_gaussian(law.terminal, task.terminal_distribution)
    assert kl <= LINEAR_KL
    assert result.history.terminal_kl[-1] == pytest.approx(kl, rel=1e-6, abs=1e-14)
    np.testing.assert_array_equal(result.history.beta, 0.0)
    assert result.history.terminal_kl[0] > 0.1  # 0.59 after one iteration (computed apart): the loop works
    # the closed form against 5,000 seeded rollouts of the same policy (sampling error ~ 2 / sqrt(N) relative)
    ev = i2c.evaluate(task, result.policy, rollouts=5_000, seed=3, sample_policy=True)
    xT = ev.states[:, -1]
    np.testing.assert_allclose(xT.mean(axis=0), law.terminal.mean, atol=4 * np.sqrt(2.0 / 5_000))
    np.testing.assert_allclose(np.cov(xT.T), law.terminal.cov, atol=4 * 2.0 * np.sqrt(2.0 / 5_000))
    # the energy split against the rollouts' commanded actions
    energy = control_energy(law, result.policy, np.eye(1))
    assert energy.total == pytest.approx(float(np.mean(np.sum(ev.actions[..., 0] ** 2, axis=1))), rel=0.02)


def test_pendulum_covariance_rollouts_meet_the_target():
    """Harmonic annealing, the task's settings, 100 of its 300 iterations (measured: closed-loop KL 5e-5,
    rollout fit 6e-3 at 100; 4 s on one core)."""
    task = i2c.tasks.make("pendulum_covariance")
    result = i2c.I2C(task).fit(iterations=100)
    np.testing.assert_allclose(result.history.beta, 1.0 / np.arange(1, 101))
    ev = i2c.evaluate(task, result.policy, rollouts=2000, seed=0, sample_policy=True)
    xT = ev.states[:, -1]
    fit = i2c.Gaussian(xT.mean(axis=0), np.cov(xT.T))
    target = task.terminal_distribution
    assert kl_gaussian(fit, target) <= PENDULUM_KL
    assert np.all(np.abs(fit.mean - target.mean) <= np.sqrt(np.diag(target.cov)))
    # only the stochastic policy meets it: its mean action leaves the terminal spread far too small
    ev_mean = i2c.evaluate(task, result.policy, rollouts=500, seed=0, sample_policy=False)
    xm = ev_mean.states[:, -1]
    assert kl_gaussian(i2c.Gaussian(xm.mean(axis=0), np.cov(xm.T)), target) > 10 * PENDULUM_KL


# --- the metric and the schedules -------------------------------------------------------------------

def test_kl_gaussian_against_closed_forms():
    # 1-D: log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2
    p, q = i2c.Gaussian(np.array([0.3]), np.array([[0.5]])), i2c.Gaussian(np.array([-1.0]), np.array([[2.0]]))
    closed = np.log(np.sqrt(2.0 / 0.5)) + (0.5 + 1.3**2) / (2 * 2.0) - 0.5
    assert kl_gaussian(p, q) == pytest.approx(closed, rel=1e-14)
    # independent dimensions add up; a rotation of both leaves it unchanged
    a = i2c.Gaussian(np.array([0.3, 1.0]), np.diag([0.5, 3.0]))
    b = i2c.Gaussian(np.array([-1.0, 0.0]), np.diag([2.0, 1.0]))
    second = np.log(np.sqrt(1.0 / 3.0)) + (3.0 + 1.0) / 2.0 - 0.5
    assert kl_gaussian(a, b) == pytest.approx(closed + second, rel=1e-14)
    c, s = np.cos(0.7), np.sin(0.7)
    Q = np.array([[c, -s], [s, c]])
    rot = lambda g: i2c.Gaussian(Q @ g.mean, Q @ g.cov @ Q.T)  # noqa: E731
    assert kl_gaussian(rot(a), rot(b)) == pytest.approx(closed + second, rel=1e-12)
    assert kl_gaussian(a, a) == pytest.approx(0.0, abs=1e-15)


def test_schedules():
    assert [HarmonicBeta()(i) for i in (1, 2, 300)] == [1.0, 0.5, 1.0 / 300]
    lin = LinearBeta(5, floor=0.1)
    assert [lin(i) for i in (1, 3, 5, 9)] == pytest.approx([1.0, 0.55, 0.1, 0.1])
    assert FixedBeta(0.2)(7) == 0.2
    for bad in (lambda: LinearBeta(1), lambda: LinearBeta(5, floor=1.0), lambda: FixedBeta(-0.1),
                lambda: TerminalDistributionFactor(i2c.Gaussian(np.zeros(2), np.eye(2)), 3, beta=1.5)):
        with pytest.raises(ValueError):
            bad()


# --- bad input ------------------------------------------------------------------------------------

def _linear_task(**changes):
    task = i2c.tasks.make("linear_covariance")
    return dataclasses.replace(task, **changes)


def test_bad_terminal_distributions_name_the_argument():
    with pytest.raises(ValueError, match="terminal_distribution cov must be symmetric positive definite"):
        _linear_task(terminal_distribution=i2c.Gaussian(np.zeros(2), np.diag([1.0, 0.0])))
    with pytest.raises(ValueError, match="Gaussian cov must be symmetric positive semi-definite"):
        i2c.Gaussian(np.zeros(2), np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="terminal_distribution must have dimension dx = 2, got 3"):
        _linear_task(terminal_distribution=i2c.Gaussian(np.zeros(3), np.eye(3)))
    with pytest.raises(ValueError, match="terminal_distribution must be an i2c_fg.Gaussian"):
        _linear_task(terminal_distribution=(np.zeros(2), np.eye(2)))
    with_terminal_cost = i2c.QuadraticCost(np.zeros(3), np.diag([0.0, 0.0, 1.0]), terminal_target=np.zeros(2),
                                           terminal_weight=np.eye(2))
    with pytest.raises(ValueError, match="terminal_distribution and a terminal cost .* are exclusive"):
        _linear_task(cost=with_terminal_cost)
    # Sigma* = diag(2, 2) against Sigma_eta = diag(0.1, 3): the existence condition fails in x_2
    with pytest.raises(ValueError, match="Sigma\\* - Sigma_eta PSD.*-1"):
        i2c.tasks.make("linear_covariance", noise_cov=np.diag([0.1, 3.0]))
    with pytest.raises(ValueError, match="Sigma\\* - Sigma_eta PSD"):
        i2c.tasks.make("pendulum_covariance", target_cov=1e-6)
    with pytest.raises(ValueError, match="beta must be a schedule"):
        i2c.I2C(i2c.tasks.make("linear_covariance"), beta=0.5)
    with pytest.raises(ValueError, match="closed_loop needs a backend"):
        task = i2c.tasks.make("pendulum_covariance")
        closed_loop(task, i2c.LinearGaussianPolicy.open_loop(np.zeros(1), np.eye(1), task.horizon, 2))
    with pytest.raises(ValueError, match="p and q must have the same dimension"):
        kl_gaussian(i2c.Gaussian(np.zeros(1), np.eye(1)), i2c.Gaussian(np.zeros(2), np.eye(2)))
