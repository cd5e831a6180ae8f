"""Moment-matching backends: exactness on polynomials, accuracy against Monte Carlo and exact moments."""

from __future__ import annotations

import warnings
from math import prod

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.inference import resolve, statistical_linearization
from i2c_fg.inference.unscented import unscented_rule

from conftest import QUOTED, ROUND_OFF  # noqa: E402
from reference import (
    PAPER_EXAMPLE_ERRORS,
    monte_carlo_moments,
    paper_example_belief,
    paper_example_exact,
    paper_example_function,
    quadratic_function,
    quadratic_gaussian_moments,
    unscented_quadratic_cov,
    unscented_textbook,
)

#: Quadrature rules that are exact for a given polynomial reproduce its moments to round-off.
QUAD = ROUND_OFF


def _belief(d=2, seed=0):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((d, d))
    return rng.standard_normal(d), G @ G.T / d + 0.2 * np.eye(d)


def test_cubature_is_exact_for_polynomials_up_to_degree_3():
    m, P = _belief(3)

    def g(x):
        return np.stack([x[:, 0] ** 3, x[:, 0] * x[:, 1] * x[:, 2], x[:, 1] ** 2 * x[:, 2], 2 * x[:, 0] - x[:, 2]], 1)

    mean, cov, cross = i2c.Cubature().moments(g, m, P)
    # Isserlis: E[x_i x_j x_k] = m_i m_j m_k + m_i P_jk + m_j P_ik + m_k P_ij
    e3 = lambda i, j, k: m[i] * m[j] * m[k] + m[i] * P[j, k] + m[j] * P[i, k] + m[k] * P[i, j]  # noqa: E731
    np.testing.assert_allclose(mean, [e3(0, 0, 0), e3(0, 1, 2), e3(1, 1, 2), 2 * m[0] - m[2]], rtol=QUAD, atol=QUAD)
    # covariance of a linear map and cross-covariance of a quadratic are exact too
    a = np.array([2.0, 0.0, -1.0])
    assert cov[3, 3] == pytest.approx(a @ P @ a, rel=QUAD)
    _, _, cross_q = i2c.Cubature().moments(lambda x: (x[:, 0] * x[:, 1])[:, None], m, P)
    np.testing.assert_allclose(cross_q[:, 0], P[:, 0] * m[1] + P[:, 1] * m[0], rtol=1e-12, atol=QUAD)
    # degree 4 is not integrated exactly: the test can fail
    L = np.linalg.cholesky(P)
    white = lambda x: np.linalg.solve(L, (x - m).T)  # noqa: E731
    mean4, _, _ = i2c.Cubature().moments(lambda x: (white(x)[0] ** 2 * white(x)[1] ** 2)[:, None], m, P)
    assert abs(mean4[0] - 1.0) > 0.5  # E[xi_0^2 xi_1^2] = 1; the axis points give 0


def _double_factorial_moment(k: int) -> float:
    """E[xi^k] for xi ~ N(0, 1)."""
    return 0.0 if k % 2 else float(prod(range(k - 1, 0, -2)))


@pytest.mark.parametrize("p", [2, 3, 4])
def test_gauss_hermite_is_exact_up_to_degree_2p_minus_1_per_coordinate(p):
    m, P = _belief(2, seed=p)
    L = np.linalg.cholesky(P)
    for k1, k2 in [(2 * p - 1, 2 * p - 2), (2 * p - 2, 2 * p - 1), (2 * p - 2, 2 * p - 2)]:
        def g(x, k1=k1, k2=k2):
            xi = np.linalg.solve(L, (x - m).T).T     # whitened coordinates, where the grid is a product
            return (xi[:, 0] ** k1 * xi[:, 1] ** k2)[:, None]

        mean, _, _ = i2c.GaussHermite(p).moments(g, m, P)
        expected = _double_factorial_moment(k1) * _double_factorial_moment(k2)
        assert mean[0] == pytest.approx(expected, rel=1e-10, abs=1e-10)
    # degree 2p in one coordinate is beyond the rule
    mean, _, _ = i2c.GaussHermite(p).moments(lambda x: (np.linalg.solve(L, (x - m).T)[0] ** (2 * p))[:, None], m, P)
    assert abs(mean[0] - _double_factorial_moment(2 * p)) > 1e-3


def test_gauss_hermite_warns_above_its_point_budget():
    m, P = _belief(4)
    with pytest.warns(RuntimeWarning, match="evaluates 256 points"):
        i2c.GaussHermite(4, max_points=100).moments(lambda x: x, m, P)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        i2c.GaussHermite(4).moments(lambda x: x, m, P)


def _quadratic(n: int, dy: int, seed: int):
    """A random vector quadratic (A [dy, n, n] symmetric, b, c) and a belief N(m, P) with m far from 0."""
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((dy, n, n))
    m, P = _belief(n, seed)
    return 0.5 * (G + np.swapaxes(G, 1, 2)), rng.standard_normal((dy, n)), rng.standard_normal(dy), m + 1.0, P


@pytest.mark.parametrize("params", [(0.5, 2.0, 0.0), (1e-1, 2.0, 1.0), (1.2, 0.0, 3.0), (1.0, 2.0, 0.0)])
def test_unscented_uses_mean_weights_for_the_mean(params):
    """Against the textbook transform and the closed forms for a quadratic of a Gaussian.

    The mean of a quadratic is exact with the mean weights for any (alpha, beta, kappa); the
    covariance is the unscented closed form (reference.unscented_quadratic_cov), not the exact one.
    Using the covariance weights for the mean (the research code's bug) shifts it by
    (1 - alpha^2 + beta) g(m): measured 5.0 to 34 here, against agreement to 3e-14 relative
    (alpha = 0.1, kappa = 1, whose centre weight is -74, loses the most digits).
    """
    n, dy = 3, 2
    A, b, c, m, P = _quadratic(n, dy, seed=4)
    g = quadratic_function(A, b, c)
    mean, cov, cross = i2c.Unscented(*params).moments(g, m, P)
    for got, ref in zip((mean, cov, cross), unscented_textbook(g, m, P, *params)):
        np.testing.assert_allclose(got, ref, rtol=ROUND_OFF, atol=ROUND_OFF * np.abs(ref).max())
    exact_mean, exact_cov, exact_cross = quadratic_gaussian_moments(A, b, c, m, P)
    np.testing.assert_allclose(mean, exact_mean, rtol=ROUND_OFF)
    np.testing.assert_allclose(cross, exact_cross, rtol=ROUND_OFF, atol=ROUND_OFF * np.abs(exact_cross).max())
    np.testing.assert_allclose(cov, unscented_quadratic_cov(A, b, m, P, *params), rtol=ROUND_OFF,
                               atol=ROUND_OFF * np.abs(exact_cov).max())
    assert np.abs(cov - exact_cov).max() > 0.1 * np.abs(exact_cov).max()  # the UT covariance is not exact here
    # what the bug computes: the mean with the covariance weights
    xi, w_m, w_c = unscented_rule(n, *params)
    Y = g(m + xi @ np.linalg.cholesky(P).T)
    shift = np.abs(w_c @ Y - mean).max()
    assert shift == pytest.approx(abs(1.0 - params[0] ** 2 + params[1]) * np.abs(g(m[None])[0]).max(), rel=1e-12)
    assert shift > 0.1


@pytest.mark.parametrize("alpha", [0.3, 0.5, 1.0, 1.7])
def test_unscented_with_beta_2_is_exact_for_a_scalar_quadratic(alpha):
    """n = 1, kappa = 0, beta = 2: the unscented variance of a x^2 + b x equals the exact 2 a^2 P^2 + r^2 P."""
    A, b, c = np.array([[[1.3]]]), np.array([[-0.4]]), np.array([0.2])
    m, P = np.array([0.8]), np.array([[0.6]])
    mean, cov, cross = i2c.Unscented(alpha, 2.0, 0.0).moments(quadratic_function(A, b, c), m, P)
    for got, ref in zip((mean, cov, cross), quadratic_gaussian_moments(A, b, c, m, P)):
        np.testing.assert_allclose(got, ref, rtol=ROUND_OFF)


def test_unscented_default_equals_cubature():
    m, P = _belief(3, seed=9)

    def g(x):
        return np.stack([np.sin(x[:, 0]) * x[:, 1], np.cos(x[:, 2])], 1)

    for a, b in zip(i2c.Unscented().moments(g, m, P), i2c.Cubature().moments(g, m, P)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def test_linearize_finite_differences_equal_the_analytic_jacobian():
    m, P = _belief(2, seed=3)

    def g(x):
        return np.stack([np.sin(x[:, 0]) * x[:, 1], np.exp(0.3 * x[:, 1])], 1)

    def jac(x):
        x0, x1 = x[0]
        return np.array([[np.cos(x0) * x1, np.sin(x0)], [0.0, 0.3 * np.exp(0.3 * x1)]])

    fd = i2c.Linearize().moments(g, m, P)
    exact = i2c.Linearize().moments(g, m, P, jac)
    for a, b in zip(fd, exact):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)  # central differences, h ~ 1e-5
    J = jac(m[None])
    np.testing.assert_allclose(exact[1], J @ P @ J.T, rtol=1e-14)
    np.testing.assert_allclose(exact[0], g(m[None])[0], rtol=1e-14)


def test_finite_differences_use_one_batched_call():
    calls = []

    def g(x):
        calls.append(x.shape[0])
        return x**2

    i2c.Linearize().moments(g, np.ones(3), np.eye(3))
    assert calls == [7]  # the mean and 2d central-difference points
    calls.clear()
    i2c.Cubature().moments(g, np.ones(3), np.eye(3))
    assert calls == [6]  # 2d points, no centre


def test_monte_carlo_is_seeded_and_converges_like_one_over_sqrt_n():
    m, P = paper_example_belief()
    exact_mean = paper_example_exact(m, P)[0]
    a = i2c.MonteCarlo(500, seed=3).moments(paper_example_function, m, P)
    b = i2c.MonteCarlo(500, seed=3).moments(paper_example_function, m, P)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # root-mean-square error over seeds, for 100 and 10,000 samples: about a tenfold drop
    errors = {}
    for n in (100, 10_000):
        errs = [np.linalg.norm(i2c.MonteCarlo(n, seed=s).moments(paper_example_function, m, P)[0] - exact_mean)
                for s in range(40)]
        errors[n] = np.sqrt(np.mean(np.square(errs)))
    assert 5.0 < errors[100] / errors[10_000] < 20.0, errors


def test_paper_example_errors_against_the_exact_moments():
    """Gauss-Hermite(p) beats cubature, which beats linearisation, by the measured margins.

    Errors are Frobenius norms against paper_example_exact (itself checked against 2e6 samples
    below); the figures are reference.PAPER_EXAMPLE_ERRORS.
    """
    m, P = paper_example_belief()
    exact_mean, exact_cov, _ = paper_example_exact(m, P)
    backends = {"linearize": i2c.Linearize(), "cubature": i2c.Cubature(),
                **{f"gauss_hermite({p})": i2c.GaussHermite(p) for p in (3, 4, 5)}}
    for name, backend in backends.items():
        mean, cov, _ = backend.moments(paper_example_function, m, P)
        errors = (np.linalg.norm(mean - exact_mean), np.linalg.norm(cov - exact_cov))
        np.testing.assert_allclose(errors, PAPER_EXAMPLE_ERRORS[name], rtol=QUOTED, err_msg=name)


def test_exact_reference_against_monte_carlo():
    """The analytic reference is itself checked by sampling (different belief, 2e6 samples)."""
    m, P = np.array([0.3, -0.2]), np.array([[0.4, 0.1], [0.1, 0.2]])
    exact = paper_example_exact(m, P)
    mc = monte_carlo_moments(paper_example_function, m, P, samples=2_000_000, seed=1)
    for a, b in zip(exact, mc):
        np.testing.assert_allclose(a, b, atol=2.5e-3)


def test_statistical_linearisation_of_a_quadratic_is_steins_gradient_and_its_residual():
    """Gauss-Hermite(3) is exact for a quadratic's moments, so H = E[grad g] = (2 A m + b)^T
    (Stein's lemma) and Omega = Cov(y) - H P H^T = 2 tr(A P A P), the variance the slope misses."""
    A, b, c, m, P = _quadratic(3, 1, seed=6)
    H, offset, Omega = statistical_linearization(i2c.GaussHermite(3), quadratic_function(A, b, c), m, P, "test", 0)
    r = 2.0 * A[0] @ m + b[0]
    np.testing.assert_allclose(H[0], r, rtol=1e-10)  # P^-1 through a Cholesky solve costs a few digits
    assert offset[0] == pytest.approx(quadratic_gaussian_moments(A, b, c, m, P)[0][0] - r @ m, rel=1e-10)
    assert Omega[0, 0] == pytest.approx(2.0 * np.trace(A[0] @ P @ A[0] @ P), rel=1e-10)


def test_names_select_default_backends():
    assert isinstance(resolve("cubature"), i2c.Cubature)
    assert isinstance(resolve("gauss_hermite"), i2c.GaussHermite)
    with pytest.raises(ValueError, match="inference must be one of"):
        resolve("nope")
    with pytest.raises(ValueError, match="moments"):
        resolve(object())


def test_singular_belief_uses_an_exact_square_root():
    """A rank-deficient covariance still gives exact moments for affine maps (eigen-root, no jitter)."""
    P = np.diag([1.0, 0.0, 2.0])
    A = np.arange(6.0).reshape(2, 3)
    for backend in (i2c.Cubature(), i2c.GaussHermite(3), i2c.Unscented(0.5, 2.0, 0.0)):
        _, cov, cross = backend.moments(lambda x: x @ A.T, np.zeros(3), P)
        np.testing.assert_allclose(cov, A @ P @ A.T, atol=1e-12)
        np.testing.assert_allclose(cross, P @ A.T, atol=1e-12)


def test_gauss_hermite_degree_one_is_rejected():
    """One node per coordinate is the point m alone: zero covariance, a silently wrong E-step under noise."""
    with pytest.raises(ValueError, match="GaussHermite degree must be an integer >= 2, got 1"):
        i2c.GaussHermite(degree=1)
