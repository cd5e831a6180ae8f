"""The Gaussian filter of i2c_fg.estimation against an exact Kalman filter written here, its Joseph-form update,
and its input checks."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.estimation import KalmanFilter, check_sensor

#: Cubature moments of affine functions are exact: the two filters differ by round-off only.
EXACT = 1e-9


def exact_kalman(A, B, c, Q, C, d, R, m0, P0, actions, ys):
    """The textbook Kalman filter (update, then predict), covariance form: filtered means and covariances."""
    m, P = m0, P0
    means, covs = [], []
    for t, y in enumerate(ys):
        S = C @ P @ C.T + R
        G = np.linalg.solve(S, C @ P).T
        m = m + G @ (y - (C @ m + d))
        P = P - G @ S @ G.T
        means.append(m)
        covs.append(P)
        if t < len(actions):
            m = A @ m + B @ actions[t] + c
            P = A @ P @ A.T + Q
    return np.array(means), np.array(covs)


def linear_system(rng, dx=3, du=2, dy=2):
    A = np.eye(dx) + 0.1 * rng.standard_normal((dx, dx))
    B = rng.standard_normal((dx, du))
    c = rng.standard_normal(dx)
    L = rng.standard_normal((dx, dx))
    Q = 0.01 * L @ L.T + 1e-3 * np.eye(dx)
    C = rng.standard_normal((dy, dx))
    d = rng.standard_normal(dy)
    M = rng.standard_normal((dy, dy))
    R = 0.1 * M @ M.T + 0.05 * np.eye(dy)
    return A, B, c, Q, C, d, R


@pytest.mark.parametrize("backend", ["cubature", "unscented", "linearize"])
def test_filter_equals_exact_kalman_filter_on_a_linear_gaussian_system(backend):
    rng = np.random.default_rng(3)
    A, B, c, Q, C, d, R = linear_system(rng)
    dynamics = i2c.LinearDynamics(A, B, c=c, noise_cov=Q)
    sensor = i2c.MeasurementModel(lambda x: x @ C.T + d, 2, R)
    kf = KalmanFilter(dynamics, Q, sensor, 3, backend)
    T = 12
    actions, ys = rng.standard_normal((T - 1, 2)), rng.standard_normal((T, 2))
    m0, P0 = rng.standard_normal(3), 0.5 * np.eye(3)
    result = kf.run(i2c.Gaussian(m0, P0), actions, ys)
    means, covs = exact_kalman(A, B, c, Q, C, d, R, m0, P0, actions, ys)
    np.testing.assert_allclose(result.mean, means, rtol=0, atol=EXACT)
    np.testing.assert_allclose(result.cov, covs, rtol=0, atol=EXACT)


def test_joseph_update_stays_symmetric_positive_definite_where_the_standard_form_does_not():
    # a nearly exact measurement of a wide belief: P - G S G^T cancels to round-off and loses definiteness
    rng = np.random.default_rng(0)
    V = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    P = V @ np.diag([1e6, 1e3, 1.0, 1e-3]) @ V.T
    P = 0.5 * (P + P.T)
    C = rng.standard_normal((3, 4))
    R = 1e-12 * np.eye(3)
    S = C @ P @ C.T + R
    G = np.linalg.solve(S, C @ P).T
    standard = P - G @ S @ G.T
    assert np.min(np.linalg.eigvalsh(0.5 * (standard + standard.T))) < 0.0  # the failure the Joseph form avoids
    sensor = i2c.MeasurementModel(lambda x: x @ C.T, 3, R)
    kf = KalmanFilter(lambda x, u, t: x, np.zeros((4, 4)), sensor, 4)
    updated = kf.update(i2c.Gaussian(np.zeros(4), P), np.ones(3))
    assert np.array_equal(updated.cov, updated.cov.T)
    assert np.min(np.linalg.eigvalsh(updated.cov)) >= 0.0


def test_quadcopter_filter_tracks_the_true_state_within_its_own_uncertainty():
    task = i2c.tasks.make("quadcopter", noise="low")
    kf = KalmanFilter.from_task(task)
    rng = np.random.default_rng(1)
    x, belief = task.x0.mean.copy(), task.x0
    hover = np.full(2, i2c.tasks.quadcopter.PARAMS.hover_thrust)
    u = hover + np.array([0.3, -0.3])
    errors = []
    for t in range(30):
        y = task.measurement(x[None])[0] + 1e-3 * rng.standard_normal(8)
        belief = kf.update(belief, y)
        errors.append((x - belief.mean) @ np.linalg.solve(belief.cov, x - belief.mean))
        x = task.transition(x[None], u[None])[0] + np.sqrt(np.diag(i2c.tasks.quadcopter.PROCESS_NOISE)) * \
            rng.standard_normal(6)
        belief = kf.predict(belief, u, t)
    # normalised estimation error squared: chi-square with 6 dof on average (measured 5.03)
    assert 2.0 < np.mean(errors) < 12.0


class _Sensor:
    def __init__(self, g, dim_y, noise_cov):
        self.g, self.dim_y, self.noise_cov = g, dim_y, noise_cov


def test_bad_sensors_are_refused_before_any_work():
    calls = []

    def g(x):
        calls.append(x.shape)
        return x[:, :7]

    wrong_size = i2c.MeasurementModel(g, 8, 1e-6 * np.eye(8))
    with pytest.raises(ValueError, match=r"sensor g must return shape \[N, 8\]"):
        check_sensor(wrong_size, 6, np.zeros(6))
    with pytest.raises(ValueError, match="sensor noise_cov must be symmetric positive definite"):
        check_sensor(_Sensor(lambda x: x, 6, np.diag([1.0, 1, 1, 1, 1, -1e-3])), 6, np.zeros(6))
    with pytest.raises(ValueError, match="sensor noise_cov must have shape"):
        check_sensor(_Sensor(lambda x: x, 6, np.eye(5)), 6, np.zeros(6))
    assert calls == [(1, 6)]  # one probe, no filtering
