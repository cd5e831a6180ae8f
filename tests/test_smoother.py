"""The exact E-step against dense joint-Gaussian solves and GTSAM."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import U, X

from i2c_fg.estep import Linearization, estep, forward, information_smoother
from i2c_fg.gaussian import LinearGaussian, NumericalError

from conftest import to_graph  # noqa: E402
from reference import dense_covariance, dense_precision, random_problem  # noqa: E402

#: The recursions and the dense solves differ only by round-off on these well-conditioned problems.
EXACT = 1e-9

CASES = [(dx, du, noise, fb) for dx in (2, 4, 6) for du in (1, 2) for noise in (None, 0.05) for fb in (False, True)]


def _ids(case):
    dx, du, noise, fb = case
    return f"dx{dx}-du{du}-{'noisy' if noise else 'deterministic'}-{'feedback' if fb else 'openloop'}"


@pytest.mark.parametrize("case", CASES, ids=_ids)
def test_rts_equals_dense_posterior(case):
    dx, du, noise, fb = case
    rng = np.random.default_rng(1000 * dx + 10 * du + (noise is not None) + 2 * fb)
    p = random_problem(rng, dx, du, T=12, noise=noise, feedback_prior=fb, alpha=0.7)
    post, _ = estep(to_graph(p), smoother="rts")
    refs = [dense_covariance(p)] + ([dense_precision(p)] if noise else [])
    for ref in refs:
        np.testing.assert_allclose(post.mean, ref.mean, rtol=0, atol=EXACT)
        np.testing.assert_allclose(post.cov, ref.cov, rtol=0, atol=EXACT)
        np.testing.assert_allclose(post.terminal.mean, ref.terminal[0], rtol=0, atol=EXACT)
        np.testing.assert_allclose(post.terminal.cov, ref.terminal[1], rtol=0, atol=EXACT)
    # the innovations give the exact log marginal likelihood of the pseudo-measurements
    assert post.log_likelihood == pytest.approx(refs[0].log_likelihood, rel=1e-10, abs=1e-9)


def test_precision_and_covariance_references_agree():
    """The two dense references are independent of each other: check them against each other."""
    p = random_problem(np.random.default_rng(7), 3, 2, T=8, noise=0.1, feedback_prior=True)
    a, b = dense_precision(p), dense_covariance(p)
    np.testing.assert_allclose(a.v_mean, b.v_mean, atol=1e-10)
    np.testing.assert_allclose(a.v_cov, b.v_cov, atol=1e-10)


def test_expected_cost_matches_dense():
    p = random_problem(np.random.default_rng(3), 4, 2, T=10, noise=0.05)
    post, _ = estep(to_graph(p))
    np.testing.assert_allclose(post.expected_cost, dense_covariance(p).expected_costs(), rtol=1e-10)


@pytest.mark.parametrize("noise", [None, 0.05], ids=["deterministic", "noisy"])
@pytest.mark.parametrize("dx,du", [(2, 1), (4, 2), (6, 2)])
def test_rts_equals_gtsam_backward_pass_and_gtsam_solvers(dx, du, noise):
    rng = np.random.default_rng(50 + dx + du)
    p = random_problem(rng, dx, du, T=15, noise=noise, feedback_prior=True)
    graph = to_graph(p)
    rts, _ = estep(graph, smoother="rts")
    gt, _ = estep(graph, smoother="gtsam")
    np.testing.assert_allclose(gt.mean, rts.mean, rtol=0, atol=EXACT)
    np.testing.assert_allclose(gt.cov, rts.cov, rtol=0, atol=EXACT)
    np.testing.assert_allclose(gt.terminal.cov, rts.terminal.cov, rtol=0, atol=EXACT)
    np.testing.assert_allclose(gt.expected_cost, rts.expected_cost, rtol=1e-10)

    # GTSAM's own solvers on the exported graph
    factor_graph = graph.gaussian_factor_graph()
    solution = factor_graph.optimize()
    marginals = gtsam.Marginals(factor_graph, solution)
    for t in range(p.T):
        mean_t = np.concatenate([solution.at(X(t)), solution.at(U(t))])
        np.testing.assert_allclose(rts.mean[t], mean_t, rtol=0, atol=EXACT)
        joint = marginals.jointMarginalCovariance(gtsam.KeyVector([X(t), U(t)]))
        cov_t = np.block([[joint.at(X(t), X(t)), joint.at(X(t), U(t))],
                          [joint.at(U(t), X(t)), joint.at(U(t), U(t))]])
        np.testing.assert_allclose(rts.cov[t], cov_t, rtol=0, atol=EXACT)
    np.testing.assert_allclose(rts.terminal.mean, solution.at(X(p.T)), atol=EXACT)


def test_gtsam_elimination_gives_the_posterior_controller():
    """Eliminating u_t before x_t leaves R u + S x = d, so K = -R^-1 S and k = R^-1 d."""
    p = random_problem(np.random.default_rng(11), 3, 2, T=10, noise=0.02)
    graph = to_graph(p)
    post, _ = estep(graph)
    policy = post.policy()
    bayes_net = graph.gaussian_factor_graph().eliminateSequential(graph.ordering())
    for i in range(bayes_net.size()):
        c = bayes_net.at(i)
        keys = list(c.keys())
        if gtsam.Symbol(keys[0]).chr() != ord("u"):
            continue
        t = gtsam.Symbol(keys[0]).index()
        assert keys[1:] == [X(t)]
        K = -np.linalg.solve(c.R(), c.S())
        k = np.linalg.solve(c.R(), c.d())
        np.testing.assert_allclose(K, policy.K[t], atol=1e-9)
        np.testing.assert_allclose(k, policy.k[t], atol=1e-9)


def test_singular_weights_are_whitened_not_inverted():
    """A semi-definite Theta (no weight on some components) is exact too: compare with the precision form."""
    rng = np.random.default_rng(5)
    p = random_problem(rng, 3, 1, T=6, noise=0.1)
    for t in range(p.T):
        p.W[t][:, 0] = 0.0
        p.W[t][0, :] = 0.0  # x_0-component unweighted
    post, _ = estep(to_graph(p))
    ref = dense_precision(p)
    np.testing.assert_allclose(post.mean, ref.mean, atol=EXACT)
    np.testing.assert_allclose(post.cov, ref.cov, atol=EXACT)
    assert post.cost_rank == p.T * 3 + 3


def test_time_varying_rank_of_the_weights_gives_the_exact_posterior_and_likelihood():
    """Steps whose weights have different ranks (zero-padded whitening rows) keep the exact
    posterior and log p(z*) of the weighted components."""
    rng = np.random.default_rng(8)
    p = random_problem(rng, 3, 2, T=7, noise=None, alpha=0.6)
    diag = rng.uniform(0.5, 2.0, (p.T, 5))
    for t, zeros in enumerate([[], [0], [1, 3], [], [0, 2, 4], [4], []]):
        diag[t, zeros] = 0.0
    p.W = np.stack([np.diag(d) for d in diag])
    post, _ = estep(to_graph(p))
    ref = dense_covariance(p)
    np.testing.assert_allclose(post.mean, ref.mean, atol=EXACT)
    np.testing.assert_allclose(post.cov, ref.cov, atol=EXACT)
    assert post.log_likelihood == pytest.approx(ref.log_likelihood, rel=1e-10)
    assert post.cost_rank == int((diag > 0).sum()) + 3


def test_a_measurement_covariance_that_loses_definiteness_is_named_with_its_time_step():
    """The information pass whitens each measurement family by chol(Omega_t + R_t); a step where that is not
    positive definite is reported as that family's at that time step, not as a wrong posterior."""
    graph = to_graph(random_problem(np.random.default_rng(7), 3, 2, T=12, noise=0.01))
    fwd = forward(graph)
    lin = Linearization(fwd.linearization)
    i = next(i for i, f in enumerate(graph.factors) if f.is_cost and len(f.steps) > 1)
    H, b, Omega = lin[i]
    Omega = Omega.copy()
    Omega[5] -= 1e3 * np.eye(Omega.shape[-1])  # Omega_5 + I / alpha indefinite
    lin[i] = LinearGaussian(H, b, Omega)
    with pytest.raises(NumericalError, match="cost factor covariance lost positive definiteness") as caught:
        information_smoother(graph, lin)
    assert caught.value.time_step == graph.factors[i].steps[5]


def test_a_family_whose_steps_are_a_list_gives_the_same_posterior():
    """Families may hold their steps as any sequence (the built-in ones use a range or a tuple)."""
    graph = to_graph(random_problem(np.random.default_rng(8), 3, 2, T=10, noise=0.01))
    listed = dataclasses.replace(graph, factors=tuple(
        dataclasses.replace(f, steps=list(f.steps)) if f.is_cost else f for f in graph.factors))
    assert any(isinstance(f.steps, list) for f in listed.factors)
    ours, theirs = estep(listed)[0], estep(graph)[0]
    np.testing.assert_array_equal(ours.mean, theirs.mean)
    np.testing.assert_array_equal(ours.cov, theirs.cov)
    np.testing.assert_array_equal(ours.expected_cost, theirs.expected_cost)
