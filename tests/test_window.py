"""State estimation in the same graph: a window of past sensor factors and applied actions, then the plan.

The forward sweep over the past steps is the Kalman filter, so its message into the current state X(L) is
the state estimate; the backward pass eliminates the future from the end to X(L) without touching the past,
so the plan's controller equals that of an i2c plan started from the estimate. Future cost factors do bias
the *smoothed* past states (they are the posterior of the whole control problem); the estimate carried to the
next control step is the filter's message, which never sees them.
"""

from __future__ import annotations

import numpy as np

import i2c_fg as i2c
from i2c_fg.estep import estep, forward
from i2c_fg.estimation import KalmanFilter
from i2c_fg.factors import SensorFactor
from i2c_fg.graph import ControlGraph

#: The window's plan against a separate plan from the filter's estimate, and the filter against a Kalman
#: filter written here: the same algebra in other orders (measured ~1e-13); the past actions' prior variance
#: (KNOWN, "known" actions) enters at 1e-12 relative.
TOL = 1e-9
KNOWN = 1e-14


def _window(seed: int = 0, L: int = 6, H: int = 8):
    rng = np.random.default_rng(seed)
    A = np.array([[1.0, 0.1], [-0.2, 0.95]])
    B = np.array([[0.0], [0.1]])
    Q = np.diag([1e-3, 4e-3])
    C = np.array([[1.0, 0.5]])
    R = np.array([[0.05]])
    m0, P0 = np.array([1.0, -0.5]), 0.2 * np.eye(2)
    applied = rng.standard_normal((L, 1))
    x = m0 + np.linalg.cholesky(P0) @ rng.standard_normal(2)
    readings = []
    for t in range(L):
        readings.append(C @ x + np.sqrt(R[0, 0]) * rng.standard_normal(1))
        x = A @ x + B @ applied[t] + np.linalg.cholesky(Q) @ rng.standard_normal(2)
    return A, B, Q, C, R, m0, P0, applied, np.array(readings), L, H


def _cost(L: int, H: int):
    W = np.diag([5.0, 1.0, 0.3])
    weights = np.stack([np.zeros((3, 3))] * L + [W] * H)
    return i2c.QuadraticCost(np.zeros(3), weights, terminal_target=np.zeros(2), terminal_weight=2.0 * np.eye(2))


def test_the_windows_forward_message_is_the_kalman_filter_and_its_plan_is_the_plan_from_that_estimate():
    A, B, Q, C, R, m0, P0, applied, readings, L, H = _window()
    T, alpha, Sigma_u = L + H, 0.8, 3.0
    window = i2c.Task(i2c.LinearDynamics(A, B, noise_cov=Q), _cost(L, H), i2c.Gaussian(m0, P0), T)
    k = np.vstack([applied, np.zeros((H, 1))])
    cov = np.concatenate([np.full(L, KNOWN), np.full(H, Sigma_u)])[:, None, None]
    prior = i2c.LinearGaussianPolicy(np.zeros((T, 1, 2)), k, cov)
    graph = ControlGraph.from_task(window, prior, alpha).with_factor(SensorFactor.linear(C, R, range(L), readings))
    # the filter: the forward message into X(L) = the Kalman filter's prediction from y_0 .. y_{L-1}
    fwd = forward(graph)
    m, P = m0.copy(), P0.copy()
    for t in range(L):
        S = C @ P @ C.T + R
        G = P @ C.T @ np.linalg.inv(S)
        m, P = m + G @ (readings[t] - C @ m), P - G @ S @ G.T
        m, P = A @ m + B @ applied[t], A @ P @ A.T + Q + KNOWN * B @ B.T
    np.testing.assert_allclose(fwd.predicted_mean[L], m, rtol=0, atol=TOL)
    np.testing.assert_allclose(fwd.predicted_cov[L], P, rtol=0, atol=TOL)
    # the plan: the window's controller and smoothed future = an i2c plan over the future from N(m, P)
    posterior, _ = estep(graph)
    future = i2c.Task(window.dynamics, _cost(0, H), i2c.Gaussian(m, 0.5 * (P + P.T)), H)
    plan_prior = i2c.LinearGaussianPolicy.open_loop(np.zeros(1), Sigma_u * np.eye(1), H, 2)
    plan, _ = estep(ControlGraph.from_task(future, plan_prior, alpha))
    np.testing.assert_allclose(posterior.policy().K[L:], plan.policy().K, rtol=0, atol=TOL)
    np.testing.assert_allclose(posterior.policy().k[L:], plan.policy().k, rtol=0, atol=TOL)
    np.testing.assert_allclose(posterior.mean[L:], plan.mean, rtol=0, atol=TOL)
    np.testing.assert_allclose(posterior.cov[L:], plan.cov, rtol=0, atol=TOL)
    # and the future costs do move the smoothed past (why the estimate carried on is the filter's message)
    assert np.abs(posterior.mean[L - 1, :2] - fwd.filtered_mean[L - 1, :2]).max() > 1e-3


def test_a_nonlinear_sensor_in_the_window_is_moment_matched_like_any_factor():
    """The quadcopter's end-point sensor at past steps: the forward message equals a cubature Kalman filter
    run with the same moments (one linear sensor's exactness above, the backend's moments here)."""
    quad = i2c.tasks.make("quadcopter", horizon=6)
    targets, weights = quad.cost.targets(6)
    weights = np.concatenate([np.zeros((3, 8, 8)), weights[3:]])  # the past steps carry no cost
    cost = i2c.QuadraticCost(targets, weights, terminal_target=quad.cost.terminal_target,
                             terminal_weight=quad.cost.terminal_weight)
    task = i2c.Task(quad.dynamics, cost, quad.x0, 6, action_limits=quad.action_limits, measurement=quad.measurement,
                    settings=quad.settings)
    rng = np.random.default_rng(1)
    x = np.array([task.x0.mean])
    readings = []
    hover = task.settings.control_prior.k
    for t in range(3):
        readings.append(task.measurement(x)[0] + 1e-3 * rng.standard_normal(8))
        x = task.transition(x, hover[t][None], t)
    sensor = SensorFactor.from_sensor(task.measurement, range(3), np.array(readings))
    prior = i2c.LinearGaussianPolicy(np.zeros((6, 2, 6)), hover, KNOWN * np.ones((6, 1, 1)) * np.eye(2))
    graph = ControlGraph.from_task(task, prior, 1.0).with_factor(sensor)
    fwd = forward(graph, i2c.Cubature())
    ckf = KalmanFilter.from_task(task, backend=i2c.Cubature())
    belief = task.x0
    for t in range(3):
        belief = ckf.update(belief, readings[t])
        belief = ckf.predict(belief, hover[t], t)
    np.testing.assert_allclose(fwd.predicted_mean[3], belief.mean, atol=1e-6)
    np.testing.assert_allclose(fwd.predicted_cov[3], belief.cov, atol=1e-8)
