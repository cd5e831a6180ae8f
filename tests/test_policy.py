"""The time-varying linear Gaussian policy."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c


def _policy():
    rng = np.random.default_rng(0)
    K = rng.standard_normal((4, 2, 3))
    k = rng.standard_normal((4, 2))
    cov = np.stack([np.array([[1.0, 0.3], [0.3, 0.5]])] * 4)
    return i2c.LinearGaussianPolicy(K, k, cov)


def test_mean_action_single_and_batched():
    pi = _policy()
    x = np.random.default_rng(1).standard_normal((7, 3))
    batched = pi(2, x)
    assert batched.shape == (7, 2)
    np.testing.assert_allclose(batched[3], pi(2, x[3]))
    np.testing.assert_allclose(pi(2, x[3]), pi.K[2] @ x[3] + pi.k[2])


def test_sampling_is_seeded_and_has_the_policy_covariance():
    pi = _policy()
    x = np.zeros((200_000, 3))
    a = pi(1, x, rng=np.random.default_rng(5))
    b = pi(1, x, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    # 2e5 samples: the sample covariance is within ~4/sqrt(N) relative of the truth
    np.testing.assert_allclose(np.cov(a.T), pi.cov[1], atol=0.01)
    np.testing.assert_allclose(a.mean(0), pi.k[1], atol=0.01)


def test_from_joint_is_the_gaussian_conditional():
    rng = np.random.default_rng(3)
    G = rng.standard_normal((5, 5))
    S = G @ G.T + np.eye(5)
    m = rng.standard_normal(5)
    pi = i2c.LinearGaussianPolicy.from_joint(m[None], S[None], dim_x=3)
    K = S[3:, :3] @ np.linalg.inv(S[:3, :3])
    np.testing.assert_allclose(pi.K[0], K, atol=1e-12)
    np.testing.assert_allclose(pi.k[0], m[3:] - K @ m[:3], atol=1e-12)
    np.testing.assert_allclose(pi.cov[0], S[3:, 3:] - K @ S[:3, 3:], atol=1e-12)


def _arrays():
    pi = _policy()
    return pi.K.copy(), pi.k.copy(), pi.cov.copy()


def test_the_internal_constructors_equal_the_public_ones_and_raise_their_errors():
    """The library builds its own results (posterior controllers, priors, the terminal marginal) through
    ``_of``: one compiled check instead of the public validation, the same object, and on bad values the
    public constructor's own error."""
    K, k, cov = _arrays()
    fast, checked = i2c.LinearGaussianPolicy._of(K, k, cov), i2c.LinearGaussianPolicy(*_arrays())
    for name in ("K", "k", "cov"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(checked, name))
        assert not getattr(fast, name).flags.writeable
    for kind in ("nan", "asymmetric", "indefinite"):
        K, k, cov = _arrays()
        if kind == "nan":
            k[0, 1] = np.nan
        elif kind == "asymmetric":
            cov[2, 0, 1] += 0.1
        else:
            cov[3] = np.array([[1.0, 2.0], [2.0, 1.0]])
        with pytest.raises(ValueError) as fast_error:
            i2c.LinearGaussianPolicy._of(K, k, cov)
        with pytest.raises(ValueError) as public_error:
            i2c.LinearGaussianPolicy(K, k, cov)
        assert str(fast_error.value) == str(public_error.value)
    mean, P = np.array([1.0, 2.0]), np.array([[2.0, 0.5], [0.5, 1.0]])
    g = i2c.Gaussian._of(mean.copy(), P.copy())
    np.testing.assert_array_equal(g.cov, i2c.Gaussian(mean, P).cov)
    singular = np.array([[1.0, 1.0], [1.0, 1.0]])  # semi-definite: the public constructor accepts it
    np.testing.assert_array_equal(i2c.Gaussian._of(mean.copy(), singular.copy()).cov, singular)
    with pytest.raises(ValueError, match="must be symmetric positive semi-definite"):
        i2c.Gaussian._of(mean.copy(), -np.eye(2))
    pi = _policy()
    state_cov = np.stack([np.eye(3) * (1.0 + t) for t in range(4)])
    expert = i2c.ExpertPolicy._of(pi, pi, np.zeros((4, 3)), state_cov.copy())
    public = i2c.ExpertPolicy(pi, pi, np.zeros((4, 3)), state_cov)
    np.testing.assert_array_equal(expert._whiten, public._whiten)
    x = np.random.default_rng(2).standard_normal((5, 3))
    np.testing.assert_array_equal(expert(1, x), public(1, x))
    state_cov[1] = -np.eye(3)
    with pytest.raises(ValueError, match="state_cov must be symmetric positive definite"):
        i2c.ExpertPolicy._of(pi, pi, np.zeros((4, 3)), state_cov)
