"""Validation at the public boundary: one test per kind of bad input, each with a useful message."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c

A, B = np.eye(2), np.array([[0.0], [1.0]])


def _task(**changes):
    parts = dict(dynamics=i2c.LinearDynamics(A, B), cost=i2c.QuadraticCost(np.zeros(3), np.eye(3)),
                 x0=i2c.Gaussian(np.zeros(2), np.eye(2)), horizon=5)
    parts.update(changes)
    return i2c.Task(**parts)


def test_valid_task_builds():
    task = _task()
    assert (task.dim_x, task.dim_u, task.horizon) == (2, 1, 5)


@pytest.mark.parametrize("bad, match", [
    (lambda: i2c.Gaussian(np.zeros(2), np.eye(3)), r"Gaussian cov must have shape \[2, 2\].*got shape \[3, 3\]"),
    (lambda: i2c.Gaussian(np.zeros((2, 1)), np.eye(2)),
     r"Gaussian mean must be a 1-D array, got shape \[2, 1\]"),
    (lambda: i2c.LinearDynamics(np.ones((2, 3)), B), r"A must have shape \[dx, dx\].*got shape \[2, 3\]"),
    (lambda: i2c.LinearDynamics(A, np.ones((3, 1))), r"B must have shape \[2, du\].*got shape \[3, 1\]"),
    (lambda: i2c.LinearDynamics(A, B, c=np.ones(3)), r"c must have shape \[2\] or \[T, 2\], got shape \[3\]"),
    (lambda: i2c.QuadraticCost(np.zeros(3), np.eye(2)), r"weight must have shape \[3, 3\].*got shape \[2, 2\]"),
    (lambda: i2c.QuadraticCost(np.zeros(2), np.eye(2), terminal_target=np.zeros(2), terminal_weight=np.eye(3)),
     r"terminal_weight must have shape \[2, 2\]"),
    (lambda: _task(cost=i2c.QuadraticCost(np.zeros(4), np.eye(4))),
     r"dz = dx \+ du = 3 when h is None \(z = \[x; u\]\), got 4"),
    (lambda: _task(x0=i2c.Gaussian(np.zeros(3), np.eye(3))), r"x0 must have dimension 2.*got 3"),
    (lambda: _task(cost=i2c.QuadraticCost(np.zeros(3), np.eye(3), h=lambda x, u: x)),
     r"cost h must return shape \[1, 3\] for a batch of one, got shape \[1, 2\]"),
    (lambda: _task(dynamics=i2c.FunctionDynamics(lambda x, u: x[:, :1], 2, 1)),
     r"dynamics f must return shape \[1, 2\].*got shape \[1, 1\]"),
    (lambda: _task(dynamics=i2c.FunctionDynamics(lambda x, u: x, 2, 1,
                                                 jacobian=lambda x, u: np.zeros((x.shape[0], 2, 2)))),
     r"dynamics jacobian must return shape \[N, dx, dx \+ du\] = \[1, 2, 3\] for a batch of one, got shape "
     r"\[1, 2, 2\]"),
])
def test_shape_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        bad()


def test_time_varying_arrays_must_match_the_horizon():
    with pytest.raises(ValueError, match=r"the dynamics' time-varying arrays have 4 steps, expected horizon=5"):
        _task(dynamics=i2c.LinearDynamics(np.stack([A] * 4), B))
    with pytest.raises(ValueError, match=r"the cost's time-varying arrays have 4 steps, expected horizon=5"):
        _task(cost=i2c.QuadraticCost(np.zeros((4, 3)), np.eye(3)))
    with pytest.raises(ValueError, match=r"disagree on the horizon: leading axes \[3, 4\]"):
        i2c.LinearDynamics(np.stack([A] * 4), np.stack([B] * 3))


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_values(value):
    bad = np.eye(2)
    bad[1, 0] = value
    with pytest.raises(ValueError, match=r"A must be finite, got .* at index \(1, 0\)"):
        i2c.LinearDynamics(bad, B)
    with pytest.raises(ValueError, match="Gaussian mean must be finite"):
        i2c.Gaussian(np.array([0.0, value]), np.eye(2))
    with pytest.raises(ValueError, match="dynamics f returned non-finite values"):
        _task(dynamics=i2c.FunctionDynamics(lambda x, u: x + value, 2, 1))
    with pytest.raises(ValueError, match="dynamics jacobian returned non-finite values"):
        _task(dynamics=i2c.FunctionDynamics(lambda x, u: x, 2, 1, jacobian=lambda x, u: np.full((1, 2, 3), value)))


def test_symmetry():
    asym = np.array([[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match=r"Gaussian cov must be symmetric, got max \|M - M\^T\| = 0.5"):
        i2c.Gaussian(np.zeros(2), asym)
    with pytest.raises(ValueError, match="noise_cov must be symmetric"):
        i2c.LinearDynamics(A, B, noise_cov=asym)


def test_definiteness():
    indefinite = np.diag([1.0, -0.5])
    with pytest.raises(ValueError, match=r"weight must be symmetric positive semi-definite, got min eigenvalue -0.5"):
        i2c.QuadraticCost(np.zeros(2), indefinite)
    with pytest.raises(ValueError, match="Gaussian cov must be symmetric positive semi-definite"):
        i2c.Gaussian(np.zeros(2), indefinite)
    with pytest.raises(ValueError, match=r"x0 cov must be symmetric positive definite, got min eigenvalue 0"):
        _task(x0=i2c.Gaussian(np.zeros(2), np.diag([1.0, 0.0])))
    with pytest.raises(ValueError, match="cov must be symmetric positive definite"):
        i2c.LinearGaussianPolicy(np.zeros((5, 1, 2)), np.zeros((5, 1)), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="control_prior cov must be symmetric positive definite"):
        i2c.I2C(_task(), control_prior=i2c.Gaussian(np.zeros(1), np.zeros((1, 1))))


@pytest.mark.parametrize("horizon", [0, -3, 2.5, True])
def test_horizon(horizon):
    with pytest.raises(ValueError, match=r"horizon must be an integer >= 1"):
        _task(horizon=horizon)


def test_solver_arguments():
    task = _task()
    with pytest.raises(ValueError, match="alpha must be a finite number > 0, got -1"):
        i2c.I2C(task, alpha=-1)
    with pytest.raises(ValueError, match="alpha_update must be one of"):
        i2c.I2C(task, alpha_update="sometimes")
    with pytest.raises(ValueError, match="controller must be one of"):
        i2c.I2C(task, controller="psychic")
    with pytest.raises(ValueError, match="smoother must be one of"):
        i2c.I2C(task, smoother="kalman")
    with pytest.raises(ValueError, match="inference must be one of"):
        i2c.I2C(task, inference="magic")
    with pytest.raises(ValueError, match=r"control_prior must have dimension du = 1, got 2"):
        i2c.I2C(task, control_prior=i2c.Gaussian(np.zeros(2), np.eye(2)))
    with pytest.raises(ValueError, match="iterations must be an integer >= 1, got 0"):
        i2c.I2C(task).fit(iterations=0)
    with pytest.raises(ValueError, match="terminal_target and terminal_weight must be given together"):
        i2c.QuadraticCost(np.zeros(3), np.eye(3), terminal_target=np.zeros(2))


def test_values_are_immutable():
    g = i2c.Gaussian(np.zeros(2), np.eye(2))
    with pytest.raises(ValueError):
        g.mean[0] = 1.0
    with pytest.raises(AttributeError):
        g.mean = np.ones(2)


def test_trajectory_cost_has_no_half():
    task = _task(cost=i2c.QuadraticCost(np.zeros(3), 2.0 * np.eye(3), terminal_target=np.zeros(2),
                                        terminal_weight=np.eye(2)))
    x = np.ones((6, 2))
    u = np.ones((5, 1))
    costs = task.trajectory_cost(x, u)
    np.testing.assert_allclose(costs, [6.0] * 5 + [2.0])
    np.testing.assert_allclose(task.trajectory_cost(x[None].repeat(3, 0), u[None].repeat(3, 0)), [costs] * 3)
