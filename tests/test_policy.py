"""The time-varying linear Gaussian policy."""

from __future__ import annotations

import numpy as np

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
