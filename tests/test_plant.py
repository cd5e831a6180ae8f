"""Model against plant: the closed form equals PyBullet, and the configured plant equals the model's integrator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.plant import PyBulletPlant, make_plant
from i2c_fg.tasks import cartpole, double_cartpole

#: Featherstone in PyBullet and our closed form differ by round-off only.
DYNAMICS_TOL = 1e-9
SYSTEMS = {"cartpole": cartpole.PARAMS, "double_cartpole": double_cartpole.PARAMS}


def _random_states(params, rng, n):
    k = params.poles + 1
    scale = np.r_[1.0, [np.pi] * (k - 1), 2.0, [6.0] * (k - 1)]
    return rng.uniform(-1, 1, (n, 2 * k)) * scale


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_closed_form_equals_pybullet_mass_matrix_and_inverse_dynamics(name):
    params = SYSTEMS[name]
    plant = PyBulletPlant(params)
    rng = np.random.default_rng(0)
    k = params.poles + 1
    S = np.tril(np.ones((k - 1, k - 1)))  # absolute pole angles = S @ relative ones
    J = np.block([[np.ones((1, 1)), np.zeros((1, k - 1))], [np.zeros((k - 1, 1)), S]])
    worst_M = worst_tau = 0.0
    for x, force in zip(_random_states(params, rng, 1000), rng.uniform(-40, 40, 1000)):
        # M_rel = J^T M_abs J (J maps relative to absolute velocities)
        M_abs = params.mass_matrix(x[None, :k])[0]
        worst_M = max(worst_M, np.abs(J.T @ M_abs @ J - plant.mass_matrix(x)).max())
        qdd_abs = params.accelerations(x[None, :k], x[None, k:], np.array([force]))[0]
        qdd_rel = np.linalg.solve(J, qdd_abs)
        tau = plant.inverse_dynamics(x, qdd_rel)
        worst_tau = max(worst_tau, np.abs(tau - np.r_[force, np.zeros(k - 1)]).max())
    plant.close()
    assert worst_M < DYNAMICS_TOL and worst_tau < DYNAMICS_TOL, (worst_M, worst_tau)


def _plant_vs_model(params, plant, steps=50, seed=1):
    rng = np.random.default_rng(seed)
    k = params.poles + 1
    x0 = np.r_[0.1, [np.pi - 0.3] * (k - 1), 0.2, [0.5] * (k - 1)]
    plant.reset(x0)
    x = x0[None]
    worst = 0.0
    for u in rng.uniform(-params.force_limit * 1.5, params.force_limit * 1.5, steps):
        x = params.step(x, np.array([[u]]))
        worst = max(worst, np.abs(plant.step(np.array([u])) - x[0]).max())
    return worst


@pytest.mark.parametrize("substeps", [1, 4])
@pytest.mark.parametrize("name", list(SYSTEMS))
def test_configured_plant_equals_semi_implicit_euler_at_its_substep(name, substeps):
    params = replace(SYSTEMS[name], substeps=substeps)
    plant = PyBulletPlant(params)
    assert _plant_vs_model(params, plant) < DYNAMICS_TOL
    plant.close()


@pytest.mark.parametrize("what", ["motors", "damping"])
def test_plant_left_with_pybullet_defaults_fails_the_comparison(what):
    params = SYSTEMS["double_cartpole"]
    plant = PyBulletPlant(params, motors_off=what != "motors", damping_off=what != "damping")
    assert _plant_vs_model(params, plant) > 1e-4
    plant.close()


def test_urdf_carries_the_physical_rod_inertia():
    params = double_cartpole.PARAMS
    urdf = params.urdf()
    J = 0.127 * 0.3365**2 / 12
    assert f'ixx="{J:.17g}"' in urdf and "collision" not in urdf
    np.testing.assert_allclose(params.inertia, [J, J])


def test_rk4_agrees_with_euler_as_the_step_shrinks():
    params = cartpole.PARAMS
    x = np.array([[0.0, 2.5, 0.1, -0.3]])
    u = np.array([[2.0]])
    fine = replace(params, substeps=64)
    ref = fine.step(x, u, "rk4")
    gaps = [np.abs(replace(params, substeps=n).step(x, u, "euler") - ref).max()
            for n in (1, 4, 16)]
    assert gaps[0] > gaps[1] > gaps[2]  # first order: about fourfold per fourfold refinement
    assert 2.5 < gaps[1] / gaps[2] < 6.0


def test_reset_based_plant_evaluation_is_order_independent():
    task = i2c.tasks.make("cartpole", horizon=60)
    policy = i2c.LinearGaussianPolicy.open_loop(np.full((60, 1), 0.5), np.eye(1), 60, 4)
    ordered = i2c.evaluate(task, policy, rollouts=4, seed=5, plant="pybullet")
    shuffled = i2c.evaluate(task, policy, seed=5, plant="pybullet", indices=[2, 0, 3, 1])
    np.testing.assert_array_equal(shuffled.costs, ordered.costs[[2, 0, 3, 1]])
    np.testing.assert_array_equal(shuffled.states, ordered.states[[2, 0, 3, 1]])
    # the plant and the model agree rollout by rollout (same noise, same equations)
    model = i2c.evaluate(task, policy, rollouts=4, seed=5, plant="model")
    np.testing.assert_allclose(model.states, ordered.states, atol=1e-9)


def test_plant_renders_headless():
    plant = make_plant(i2c.tasks.make("cartpole"))
    plant.reset(np.array([0.0, 0.3, 0.0, 0.0]))
    image = plant.render(160, 120)
    plant.close()
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8 and image.std() > 1.0


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_pybullet_model_backend_equals_the_closed_form(name):
    from i2c_fg.plant import PyBulletDynamics

    params = SYSTEMS[name]
    model = PyBulletDynamics(params)
    rng = np.random.default_rng(3)
    x = _random_states(params, rng, 200)
    u = rng.uniform(-12, 12, (200, 1))
    np.testing.assert_allclose(model(x, u), params.step(x, u), rtol=0, atol=DYNAMICS_TOL)
    # and it serves as the model of an E-step, giving the closed form's posterior
    task = i2c.tasks.make(name, horizon=15)
    alt = i2c.Task(i2c.FunctionDynamics(model, task.dim_x, 1, noise_cov=task.dynamics.noise_cov), task.cost,
                   task.x0, 15)
    prior = task.settings.control_prior
    from i2c_fg.estep import estep
    from i2c_fg.graph import ControlGraph

    a = estep(ControlGraph.from_task(task, prior, 1.0), i2c.Cubature())[0]
    b = estep(ControlGraph.from_task(alt, prior, 1.0), i2c.Cubature())[0]
    model.close()
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-9)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-9)
