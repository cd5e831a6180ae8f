"""The graph is the model: the default smoother's precision, ranks, results carrying their graph, limits."""

from __future__ import annotations

import dataclasses
import warnings

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import U, X

import i2c_fg as i2c
from i2c_fg.estep import estep, forward
from i2c_fg.gaussian import whitener

from conftest import GAIN_RTOL, ROUND_OFF, to_graph, to_task  # noqa: E402
from reference import dense_precision, random_problem  # noqa: E402


def _ill_conditioned(seed: int):
    """A random deterministic system with 8 states and 1 input, scaled to be unstable, with an x_0
    covariance down to 1e-8 and alpha over four decades: predicted covariances with condition numbers
    up to ~1e16, where the covariance-form backward pass cancels digits."""
    rng = np.random.default_rng(seed)
    p = random_problem(rng, 8, 1, T=int(rng.integers(5, 40)), noise=None, alpha=float(10 ** rng.uniform(-2, 2)))
    p.A = p.A * rng.uniform(0.8, 1.6)
    p.P0 = p.P0 * 10 ** rng.uniform(-8, 0)
    return p


def _relative_gain_error(p, smoother: str) -> float:
    K = estep(to_graph(p), smoother=smoother)[0].policy().K
    lqr = i2c.task_lqr(to_task(p), control_prior=i2c.LinearGaussianPolicy(p.K, p.k, p.Spi), alpha=p.alpha)
    return float(np.abs(K - lqr.K).max() / np.abs(lqr.K).max())


def test_default_smoother_keeps_full_precision_on_150_ill_conditioned_systems():
    """Gains = LQR with R + (alpha Sigma_u)^-1 to 1e-8 relative on every system (measured: <= 1e-14),
    where the covariance-form RTS pass misses on some (measured: 13 of 150, worst 9e-6)."""
    default = [_relative_gain_error(_ill_conditioned(s), "information") for s in range(150)]
    assert max(default) < GAIN_RTOL, (int(np.argmax(default)), max(default))
    rts = [_relative_gain_error(_ill_conditioned(s), "rts") for s in (25, 72, 129)]
    assert min(rts) > GAIN_RTOL  # the sweep has teeth: the cancelling formulation fails on these


def test_rank_of_a_semi_definite_weight_is_revealed_not_assumed():
    v = np.array([0.7, 0.1])
    assert whitener(np.outer(v, v)).E.shape == (1, 2)  # a Cholesky of v v^T succeeds and would say 2
    rng = np.random.default_rng(0)
    wrong = 0
    for _ in range(2000):
        n = int(rng.integers(2, 7))
        r = int(rng.integers(1, n))
        G = rng.standard_normal((n, r))
        wrong += whitener(G @ G.T).E.shape[0] != r
    assert wrong == 0


def test_rank_deficient_weights_give_the_exact_posterior_and_the_closed_form_alpha():
    """Rotated rank-1 weights: the posterior equals the precision-form dense solve, and the closed form
    divides the true rank (T + 1 rank-1 blocks) by the dense expected cost."""
    rng = np.random.default_rng(3)
    p = random_problem(rng, 1, 1, T=4, noise=0.1, alpha=0.5)
    v = np.array([0.7, 0.1])
    p.W = np.stack([np.outer(v, v)] * p.T)
    p.WT = np.array([[2.0]])
    post, _ = estep(to_graph(p))
    ref = dense_precision(p)
    np.testing.assert_allclose(post.mean, ref.mean, atol=1e-10)
    np.testing.assert_allclose(post.cov, ref.cov, atol=1e-10)
    assert post.cost_rank == p.T + 1
    dense_cost = float(np.sum(ref.expected_costs()))
    assert i2c.closed_form_alpha(post) == pytest.approx((p.T + 1) / dense_cost, rel=1e-9)


def test_a_zero_weight_is_a_step_without_cost_and_an_all_zero_cost_is_rejected():
    task = i2c.tasks.make("linear", horizon=6)
    weights = np.stack([np.zeros((3, 3))] + [np.diag([10.0, 10.0, 1.0])] * 5)
    cost = i2c.QuadraticCost(np.zeros(3), weights, terminal_target=np.zeros(2), terminal_weight=np.eye(2))
    zero_first = i2c.Task(task.dynamics, cost, task.x0, 6)
    post = i2c.I2C(zero_first, alpha_update="fixed").fit(iterations=1).posterior
    assert post.expected_cost[0] == 0.0 and post.cost_rank == 5 * 3 + 2
    with pytest.raises(ValueError, match="the cost is zero everywhere"):
        i2c.QuadraticCost(np.zeros(3), np.zeros((3, 3)))


def _gtsam_marginals(result):
    graph = result.factor_graph()
    values = graph.optimize()
    marginals = gtsam.Marginals(graph, values)
    T = result.posterior.horizon
    mean = np.stack([np.concatenate([values.at(X(t)), values.at(U(t))]) for t in range(T)])
    keys = [gtsam.KeyVector([X(t), U(t)]) for t in range(T)]
    cov = np.stack([marginals.jointMarginalCovariance(k).fullMatrix() for k in keys])
    return mean, cov, values.at(X(T)), marginals.marginalCovariance(X(T))


@pytest.mark.parametrize("name,iterations", [("linear", 3), ("pendulum", 5)])
def test_a_result_carries_the_gaussian_graph_of_its_last_estep(name, iterations):
    """GTSAM's optimize() and Marginals on result.factor_graph() reproduce result.posterior (1e-8)."""
    task = i2c.tasks.make(name, **({"horizon": 20} if name == "linear" else {"horizon": 40}))
    if name == "linear":  # a non-degenerate x_0 covariance: GTSAM's Marginals needs the x_0 prior invertible
        task = i2c.Task(task.dynamics, task.cost, i2c.Gaussian(task.x0.mean, 1e-2 * np.eye(2)), 20)
    result = i2c.I2C(task).fit(iterations=iterations)
    mean, cov, mean_T, cov_T = _gtsam_marginals(result)
    scale = max(1.0, np.abs(result.posterior.cov).max())
    np.testing.assert_allclose(mean, result.posterior.mean, atol=1e-8 * max(1.0, np.abs(mean).max()))
    np.testing.assert_allclose(cov, result.posterior.cov, atol=1e-8 * scale)
    np.testing.assert_allclose(mean_T, result.posterior.terminal.mean, atol=1e-8)
    np.testing.assert_allclose(cov_T, result.posterior.terminal.cov, atol=1e-8 * scale)
    # the graph is that of the prior actually used
    assert result.graph.control.policy is not None and result.graph.alpha == result.history.alpha[-1]


def test_action_limits_saturate_every_applied_action():
    """A user task with limits +-0.1 and dynamics that do not clip: the rollout and the E-step both
    apply clip(u) (the commanded u is what the cost sees)."""
    dyn = i2c.FunctionDynamics(lambda x, u: x + 0.1 * np.concatenate([x[:, 1:], u], axis=1), 2, 1)
    cost = i2c.QuadraticCost(np.array([1.0, 0.0, 0.0]), np.diag([10.0, 1.0, 1e-3]))
    limits = (np.array([-0.1]), np.array([0.1]))
    task = i2c.Task(dyn, cost, i2c.Gaussian(np.zeros(2), 1e-4 * np.eye(2)), 20, action_limits=limits)
    big = i2c.LinearGaussianPolicy.open_loop(np.array([-58.9]), np.eye(1), 20, 2)
    run = i2c.evaluate(task, big, rollouts=1, noise=False)
    steps = np.diff(run.states[0], axis=0)
    np.testing.assert_allclose(steps[:, 1], 0.1 * -0.1, atol=ROUND_OFF)  # x2 moves by dt * clip(u)
    np.testing.assert_allclose(run.actions[0], -58.9)
    graph = i2c.ControlGraph.from_task(task, big, 1.0)
    simulated = forward(graph, i2c.Cubature(), condition=False)  # every sigma point of u is beyond the limit
    np.testing.assert_allclose(np.diff(simulated.predicted_mean[:, 1]), 0.1 * -0.1, atol=ROUND_OFF)


def test_alpha_is_capped_where_the_targets_can_be_met_exactly():
    """x_0 = 0 at the target, nothing to do: the closed form would grow without bound."""
    dyn = i2c.LinearDynamics(np.eye(1), np.eye(1))
    cost = i2c.QuadraticCost(np.zeros(2), np.eye(2))
    task = i2c.Task(dyn, cost, i2c.Gaussian(np.zeros(1), 1e-300 * np.eye(1)), 3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = i2c.I2C(task, control_prior=i2c.Gaussian(np.zeros(1), 1e-6 * np.eye(1))).fit(iterations=40)
    assert np.all(result.history.alpha <= i2c.ALPHA_MAX) and result.alpha == i2c.ALPHA_MAX
    assert any("ALPHA_MAX" in str(w.message) for w in caught)


def test_a_graph_whose_families_reach_past_its_horizon_is_refused():
    """The step index is formed lazily; the families' steps are still checked against the horizon when the
    graph is built."""
    task = i2c.tasks.make("pendulum", horizon=30)
    graph = i2c.ControlGraph.from_task(task, task.settings.control_prior, 1.0)
    with pytest.raises(ValueError, match=r"the control family has steps outside 0..25: 0..29"):
        dataclasses.replace(graph, horizon=25)


def test_with_prior_checks_the_new_family_and_keeps_what_is_still_valid():
    """with_prior copies the graph without rebuilding or re-checking its other families; the new control
    family is checked against the horizon, and the step index is kept only when its steps are the same."""
    task = i2c.tasks.make("pendulum", horizon=30)
    graph = i2c.ControlGraph.from_task(task, task.settings.control_prior, 1.0)
    graph.at(3)  # forms the step index
    prior = i2c.LinearGaussianPolicy.open_loop(np.ones(1), np.eye(1), 30, 2)
    other = graph.with_prior(prior, 2.0)
    assert other.alpha == 2.0 and other.control.policy is prior and graph.control.policy is not prior
    assert other.costs == graph.costs and [f.kind for f in other.factors] == [f.kind for f in graph.factors]
    assert other.at(3) == graph.at(3)
    with pytest.raises(ValueError, match=r"the control family has steps outside 0..30: 0..31"):
        graph.with_prior(i2c.LinearGaussianPolicy.open_loop(np.ones(1), np.eye(1), 32, 2), 1.0)
    shorter = graph.with_prior(i2c.LinearGaussianPolicy.open_loop(np.ones(1), np.eye(1), 20, 2), 1.0)
    assert 1 not in shorter.at(25) and 1 in graph.at(25)

    @dataclasses.dataclass(frozen=True)
    class Extended(i2c.ControlGraph):
        pass

    extended = Extended(graph.factors, graph.alpha, graph.horizon, graph.dim_x, graph.dim_u)
    assert type(extended.with_prior(prior, 1.0)) is Extended
