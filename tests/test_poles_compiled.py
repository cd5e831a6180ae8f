"""The compiled pole-chain step (scalar 1- and 2-pole closed forms, the general loop for more poles)
against the numpy closed form ``PoleChainParams.accelerations`` integrated the same way in numpy."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from i2c_fg.tasks import cartpole, double_cartpole
from i2c_fg.tasks.poles import PoleChainParams, chain_step

#: Two float64 computations of the same closed form (numpy's matrices, angle differences and LU solve
#: against the compiled difference identities and LDL^T): they meet to 7e-15 absolute on the states
#: below (|x| up to ~10 after the step); 1e-13 leaves more than a digit of margin.
RTOL = ATOL = 1e-13

#: A chain of three poles exercises the general loop (one and two poles have scalar closed forms).
TRIPLE = PoleChainParams(cart_mass=0.5, pole_masses=(0.1, 0.2, 0.15), pole_lengths=(0.3, 0.4, 0.25),
                         gravity=9.81, gear=2.0, force_limit=5.0, dt=0.01, substeps=1)
SYSTEMS = {"cartpole": cartpole.PARAMS, "double_cartpole": double_cartpole.PARAMS, "triple": TRIPLE}


def numpy_step(params: PoleChainParams, x: np.ndarray, u: np.ndarray, integrator: str) -> np.ndarray:
    """PoleChainParams.step in numpy: ``accelerations`` (mass matrix, bias, np.linalg.solve) at dt / substeps."""
    k = params.poles + 1
    h = params.dt / params.substeps
    force = params.force(u)
    q, qd = x[:, :k].copy(), x[:, k:].copy()
    for _ in range(params.substeps):
        if integrator == "euler":
            qd = qd + h * params.accelerations(q, qd, force)
            q = q + h * qd
        else:
            a1 = params.accelerations(q, qd, force)
            q2, qd2 = q + 0.5 * h * qd, qd + 0.5 * h * a1
            a2 = params.accelerations(q2, qd2, force)
            q3, qd3 = q + 0.5 * h * qd2, qd + 0.5 * h * a2
            a3 = params.accelerations(q3, qd3, force)
            q4, qd4 = q + h * qd3, qd + h * a3
            a4 = params.accelerations(q4, qd4, force)
            q = q + h / 6 * (qd + 2 * qd2 + 2 * qd3 + qd4)
            qd = qd + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
    return np.concatenate([q, qd], axis=1)


def _states(params: PoleChainParams, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random states with pole angles up to |q| = 10 rad (several turns) and commands up to three times the
    force limit (so about two thirds are clipped), plus the limits and zero exactly."""
    rng = np.random.default_rng(seed)
    k = params.poles + 1
    scale = np.r_[1.0, [10.0] * (k - 1), 2.0, [8.0] * (k - 1)]
    x = rng.uniform(-1, 1, (n, 2 * k)) * scale
    x[:4, 1:k] = [[0.0], [np.pi], [-10.0], [10.0]]  # upright, hanging and the extremes
    u = rng.uniform(-3, 3, (n, 1)) * params.force_limit
    u[:3, 0] = [-params.force_limit, 0.0, params.force_limit]
    return x, u


@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("name", list(SYSTEMS))
def test_compiled_step_equals_the_numpy_closed_form(name, integrator, substeps):
    params = replace(SYSTEMS[name], substeps=substeps)
    x, u = _states(params, 2000)
    expected = numpy_step(params, x, u, integrator)
    assert np.abs(u).max() > 2 * params.force_limit  # clipped commands are in the batch
    np.testing.assert_allclose(params.step(x, u, integrator), expected, rtol=RTOL, atol=ATOL)
    # the E-step's closure with the parameters as constants is the same function
    np.testing.assert_array_equal(params.compiled_step(integrator)(x, u), params.step(x, u, integrator))


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("name", list(SYSTEMS))
def test_commands_beyond_the_limit_are_clipped(name, integrator):
    params = SYSTEMS[name]
    x, _ = _states(params, 50, seed=1)
    ones = np.ones((len(x), 1))
    for sign in (-1.0, 1.0):
        at_limit = params.step(x, sign * params.force_limit * ones, integrator)
        np.testing.assert_array_equal(params.step(x, sign * 3 * params.force_limit * ones, integrator), at_limit)
        np.testing.assert_array_equal(params.step(x, sign * np.inf * ones, integrator), at_limit)


def test_chain_step_is_pointwise_and_keeps_its_signature():
    """Each point depends on its own state and command only (the work space is reused across points), and
    chain_step takes the parameters explicitly."""
    params = double_cartpole.PARAMS
    x, u = _states(params, 30, seed=2)
    a, b = params._ab
    args = (a, b, params._total_mass, params.gravity, params.gear, params.force_limit, params.dt, 1, True)
    batch = chain_step(x, u, *args)
    single = np.concatenate([chain_step(x[i:i + 1], u[i:i + 1], *args) for i in range(len(x))])
    np.testing.assert_array_equal(batch, single)
    np.testing.assert_array_equal(chain_step(x[::-1].copy(), u[::-1].copy(), *args), batch[::-1])
    assert chain_step(x[:0], u[:0], *args).shape == (0, x.shape[1])
