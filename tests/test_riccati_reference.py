"""The risk-sensitive branch of solve_lqr against an independently derived recursion.

The library regularises the value before each backup, P~ = (I + alpha P Sigma)^-1 P. The reference
(tests/reference.py) instead integrates exp(-alpha V / 2) against the noise in information form,
P~ = P - alpha P (Sigma^-1 + alpha P)^-1 P, and backs up homogeneous quadratic forms over
(x, u, 1). The reference's Gaussian integral is itself checked by Gauss-Hermite quadrature first.
(The risk-neutral branch against SciPy's DARE is tests/test_lqr.py's dlqr test.)
"""

from __future__ import annotations

from itertools import product

import numpy as np
import pytest
from numpy.polynomial.hermite_e import hermegauss

import i2c_fg as i2c

from conftest import RECURSION  # noqa: E402
from reference import (
    gaussian_log_expectation,
    random_problem,
    random_spd,
    risk_sensitive_lqr_homogeneous,
)

#: 60-node Gauss-Hermite per coordinate integrates exp(-alpha V / 2) (an entire function of the
#: noise, with a Gaussian factor no sharper than the weight's) to round-off: measured 7e-16 here.
QUADRATURE = 1e-11


@pytest.mark.parametrize("n,alpha", [(1, 0.7), (2, 2.0)])
def test_information_form_integral_matches_quadrature(n, alpha):
    """-(2/alpha) log E[exp(-alpha V(mu + eta) / 2)] by tensor Gauss-Hermite, at a few means."""
    rng = np.random.default_rng(n)
    P, Sigma = random_spd(rng, n, 0.8), random_spd(rng, n, 0.3)
    p, s = rng.standard_normal(n), 0.4
    S = np.block([[P, -p[:, None]], [-p[None, :], np.array([[s]])]])
    S_tilde = gaussian_log_expectation(S, Sigma, alpha)
    nodes, weights = hermegauss(60)
    weights = weights / weights.sum()
    xi = np.array(list(product(nodes, repeat=n)))
    w = np.prod(np.array(list(product(weights, repeat=n))), axis=1)
    eta = xi @ np.linalg.cholesky(Sigma).T
    for mu in rng.standard_normal((4, n)):
        x = mu + eta
        V = np.einsum("ni,ij,nj->n", x, P, x) - 2 * x @ p + s
        numeric = -2.0 / alpha * np.log(w @ np.exp(-0.5 * alpha * V))
        closed = np.r_[mu, 1.0] @ S_tilde @ np.r_[mu, 1.0]
        assert closed == pytest.approx(numeric, abs=QUADRATURE * max(1.0, abs(numeric)))
    # the noise lowers the value (risk seeking): P~ < P in the Loewner order
    assert np.linalg.eigvalsh(P - S_tilde[:n, :n]).min() > 1e-3


def _lqr_arrays(problem):
    F = np.concatenate([problem.A, problem.B], axis=2)
    w = np.einsum("tij,tj->ti", problem.W, problem.z)
    return F, problem.c, problem.W, w, problem.WT, problem.WT @ problem.zT


@pytest.mark.parametrize("dx,du,alpha,seed", [(2, 1, 0.5, 0), (3, 2, 1.5, 1), (4, 2, 5.0, 2), (3, 1, 1.0, 3)])
def test_risk_sensitive_riccati_equals_the_homogeneous_information_recursion(dx, du, alpha, seed):
    problem = random_problem(np.random.default_rng(seed), dx, du, T=15, noise=0.3)
    F, c, W, w, W_T, w_T = _lqr_arrays(problem)
    sol = i2c.solve_lqr(F, c, W, w, W_T, w_T, alpha=alpha, noise_cov=problem.N)
    K, k, P, p = risk_sensitive_lqr_homogeneous(F, c, W, w, W_T, w_T, alpha, problem.N)
    for name, got, ref in (("K", sol.K, K), ("k", sol.k, k), ("P", sol.P, P), ("p", sol.p, p)):
        scale = max(1.0, np.abs(ref).max())
        np.testing.assert_allclose(got, ref, rtol=0, atol=RECURSION * scale, err_msg=name)
    # the noise matters on these problems: the risk-neutral gains are far from both
    neutral = i2c.solve_lqr(F, c, W, w, W_T, w_T)
    assert np.abs(neutral.K - K).max() > 1e-2


def test_singular_terminal_weight_and_one_shared_noise_covariance():
    """W_T = 0 (no terminal cost) and a single [dx, dx] noise covariance broadcast over time."""
    problem = random_problem(np.random.default_rng(7), 3, 1, T=10, noise=0.5)
    F, c, W, w, _, _ = _lqr_arrays(problem)
    Sigma = random_spd(np.random.default_rng(8), 3, 0.5)
    zero = np.zeros((3, 3))
    sol = i2c.solve_lqr(F, c, W, w, zero, np.zeros(3), alpha=2.0, noise_cov=Sigma)
    K, k, P, p = risk_sensitive_lqr_homogeneous(F, c, W, w, zero, np.zeros(3), 2.0, np.broadcast_to(Sigma, (10, 3, 3)))
    for got, ref in ((sol.K, K), (sol.k, k), (sol.P, P), (sol.p, p)):
        np.testing.assert_allclose(got, ref, rtol=0, atol=RECURSION * max(1.0, np.abs(ref).max()))
