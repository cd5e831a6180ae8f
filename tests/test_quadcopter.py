"""The planar quadcopter: closed form against PyBullet and closed-form motions, Jacobians against finite
differences, the corrected sensor against hand values and PyBullet's kinematics, reference and task."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.plant import QuadcopterPlant, make_plant
from i2c_fg.tasks import quadcopter as quad

#: PyBullet's Featherstone step and the closed form differ by round-off only.
PLANT_TOL = 1e-9
#: Central differences with step 1e-6 on O(1)-O(10) functions: truncation ~1e-12, round-off ~1e-10.
FD_TOL = 1e-7
FD_STEP = 1e-6
#: Closed-form motions evaluated in float64 over 100 steps.
EXACT_TOL = 1e-12

P = quad.PARAMS


def _random_states(rng, n):
    return np.c_[rng.uniform(0, 20, n), rng.uniform(0, 13, n), rng.uniform(-7, 7, n),
                 rng.uniform(-3, 3, (n, 2)), rng.uniform(-8, 8, n)]


def _central_differences(f, z, step=FD_STEP):
    """d f / d z for one point z [d] by central differences: [dy, d]."""
    cols = []
    for i in range(z.shape[0]):
        e = np.zeros_like(z)
        e[i] = step
        cols.append((f(z + e) - f(z - e)) / (2 * step))
    return np.stack(cols, axis=1)


def test_parameters_match_the_box2d_body():
    assert P.mass == 2.1333 and P.arm == 0.8 and P.dt == 0.1 and P.thrust_limits == (0.0, 30.0)
    assert P.inertia == pytest.approx(2.1333 * (1.6**2 + 0.2667**2) / 12, rel=1e-15)
    # the quoted 0.4678 is the density-5 mass 5 * 1.6 * 0.2667 = 2.1336; with m = 2.1333 it is 0.46775
    assert P.inertia == pytest.approx(0.4678, abs=1e-4)
    assert P.hover_thrust == pytest.approx(10.464, abs=1e-3)


def test_plant_mass_matrix_is_diag_m_m_I():
    plant = QuadcopterPlant(P)
    rng = np.random.default_rng(0)
    worst = max(np.abs(plant.mass_matrix(x) - np.diag([P.mass, P.mass, P.inertia])).max()
                for x in _random_states(rng, 50))
    plant.close()
    assert worst < PLANT_TOL, worst


def test_plant_equals_model_over_100_steps_with_saturated_thrusts():
    task = i2c.tasks.make("quadcopter")
    plant = make_plant(task)
    rng = np.random.default_rng(1)
    thrusts = rng.uniform(-5.0, 35.0, (100, 2))  # about a quarter of them outside [0, 30]
    assert np.mean((thrusts < 0) | (thrusts > 30)) > 0.15
    x0 = np.array([5.0, 6.0, 0.3, 0.5, -0.2, 1.0])
    plant.reset(x0)
    x, worst = x0[None], 0.0
    for u in thrusts:
        x = P.step(x, u[None])
        worst = max(worst, np.abs(plant.step(u) - x[0]).max())
    plant.close()
    assert worst < PLANT_TOL, worst


def test_dynamics_jacobian_equals_central_differences():
    rng = np.random.default_rng(2)
    x = _random_states(rng, 40)
    u = rng.uniform(0.5, 29.5, (40, 2))
    u[::4] = [-3.0, 12.0]   # left saturated low
    u[1::4] = [7.0, 41.0]   # right saturated high
    J = P.jacobian(x, u)
    assert J.shape == (40, 6, 8)
    worst = 0.0
    for n in range(40):
        fd = _central_differences(lambda z: P.step(z[None, :6], z[None, 6:])[0], np.r_[x[n], u[n]])
        worst = max(worst, np.abs(J[n] - fd).max())
    assert worst < FD_TOL, worst
    np.testing.assert_array_equal(J[::4, :, 6], 0.0)
    np.testing.assert_array_equal(J[1::4, :, 7], 0.0)
    # the task hands the same Jacobian to the inference
    task = i2c.tasks.make("quadcopter")
    np.testing.assert_array_equal(task.dynamics.jacobian(x, u), J)


def test_hover_thrust_keeps_the_body_level():
    x = quad.X0[None]
    hover = np.full((1, 2), P.hover_thrust)
    task = i2c.tasks.make("quadcopter")
    for t in range(100):
        x = task.transition(x, hover, t)
    np.testing.assert_allclose(x[0], quad.X0, rtol=0, atol=EXACT_TOL)


def test_differential_thrust_spins_up_as_the_damped_geometric_series():
    # constant torque l 2d: omega_k = a (1 - r^k) / (1 - r), r = 1 / (1 + c dt), a = r dt l 2d / I;
    # psi_k = dt sum_{j<=k} omega_j
    d, steps = 0.5, 100
    u = np.array([[P.hover_thrust - d, P.hover_thrust + d]])
    r = 1.0 / (1.0 + P.angular_damping * P.dt)
    a = r * P.dt * P.arm * 2 * d / P.inertia
    k = np.arange(1, steps + 1)
    omega = a * (1 - r**k) / (1 - r)
    psi = P.dt * np.cumsum(omega)
    x, got = np.zeros((1, 6)), []
    for _ in range(steps):
        x = P.step(x, u)
        got.append(x[0, [2, 5]])
    got = np.array(got)
    np.testing.assert_allclose(got[:, 1], omega, rtol=0, atol=EXACT_TOL)
    np.testing.assert_allclose(got[:, 0], psi, rtol=0, atol=1e-10)
    assert omega[-1] == pytest.approx(a / (1 - r), rel=1e-2)  # near the terminal rate a / (1 - r)


def test_zero_thrust_falls_freely():
    # semi-implicit Euler: v_k = -g dt k, p_k = p_0 - g dt^2 k (k + 1) / 2
    x = quad.X0[None]
    for _ in range(30):
        x = P.step(x, np.array([[-1.0, 0.0]]))
    k = 30
    expected = quad.X0 + np.array([0, -P.gravity * P.dt**2 * k * (k + 1) / 2, 0, 0, -P.gravity * P.dt * k, 0])
    np.testing.assert_allclose(x[0], expected, rtol=0, atol=EXACT_TOL)


def test_measurement_of_a_known_pose_by_hand():
    # psi = pi/2: e = (0, 1), n = (-1, 0); p = (5, 6), v = (0.3, -0.1), omega = 2, l = 0.8
    x = np.array([[5.0, 6.0, np.pi / 2, 0.3, -0.1, 2.0]])
    y = quad.measurement(x)[0]
    expected = [5.0, 5.2, 5.0, 6.8,      # left end p - l e, right end p + l e
                1.9, -0.1, -1.3, -0.1]   # v - l omega n, v + l omega n
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-14)
    # the original's precedence slip read the right end velocity as (v_x + l) - omega sin psi, (v_y + l) + omega cos
    slip = [0.3 + 0.8 - 2.0 * 1.0, -0.1 + 0.8 + 2.0 * 0.0]
    assert np.abs(y[6:] - slip).min() > 0.3


def test_end_velocities_are_the_time_derivatives_of_the_end_positions():
    rng = np.random.default_rng(3)
    for x in _random_states(rng, 20):
        rate = np.r_[x[3:6], 0, 0, 0]  # d/dt [p, psi] = [v, omega] with v, omega held
        def positions(s, x=x, rate=rate):
            return quad.measurement((x + s[0] * rate)[None])[0, :4]
        np.testing.assert_allclose(_central_differences(positions, np.zeros(1))[:, 0], quad.measurement(x[None])[0, 4:],
                                   rtol=0, atol=FD_TOL)


def test_measurement_equals_pybullet_kinematics_and_its_jacobian_central_differences():
    plant = QuadcopterPlant(P)
    rng = np.random.default_rng(4)
    xs = _random_states(rng, 30)
    worst = 0.0
    for x in xs:
        plant.reset(x)
        worst = max(worst, np.abs(plant.ends() - quad.measurement(x[None])[0]).max())
    plant.close()
    assert worst < PLANT_TOL, worst
    J = quad.measurement_jacobian(xs)
    assert J.shape == (30, 8, 6)
    fd = np.stack([_central_differences(lambda z: quad.measurement(z[None])[0], x) for x in xs])
    np.testing.assert_allclose(J, fd, rtol=0, atol=FD_TOL)


def test_noise_levels():
    low, high = quad.MEASUREMENT_NOISE["low"], quad.MEASUREMENT_NOISE["high"]
    np.testing.assert_array_equal(low, 1e-6 * np.eye(8))
    np.testing.assert_array_equal(np.diag(high), [1e-6, 1e-6, 5e-5, 5e-5, 1, 1, 1, 1])
    task = i2c.tasks.make("quadcopter", noise="high")
    np.testing.assert_array_equal(task.measurement.noise_cov, high)
    np.testing.assert_array_equal(task.dynamics.noise(3)[2], np.diag([1e-6] * 3 + [1e-4] * 3))


def test_reference_shape_and_flip():
    ref = quad.reference()
    assert ref.shape == (100, 8)
    np.testing.assert_array_equal(ref[:50, 2], 0.0)
    np.testing.assert_array_equal(ref[50:, 2], 2 * np.pi)
    np.testing.assert_array_equal(ref[:, 3:], 0.0)
    np.testing.assert_allclose(ref[[0, -1], :2], [[5, 20 / 3], [15, 20 / 3]], atol=1e-14)
    # five points: s = 0, 1/4, 1/2, 3/4, 1
    small = quad.reference(5)
    np.testing.assert_allclose(small[:, 0], [5, 7.5, 10, 12.5, 15], atol=1e-14)
    np.testing.assert_allclose(small[:, 1], [20 / 3, 10, 20 / 3, 10 / 3, 20 / 3], atol=1e-14)
    np.testing.assert_array_equal(small[:, 2], [0, 0, 2 * np.pi, 2 * np.pi, 2 * np.pi])


def test_task_targets_weights_and_start():
    task = i2c.tasks.make("quadcopter")
    ref = quad.reference()
    z, Theta = task.cost.targets(100)
    np.testing.assert_array_equal(z, ref)
    np.testing.assert_array_equal(np.diag(Theta[0]), [1e3, 1e3, 1e3, 1, 1, 1, 1e-3, 1e-3])
    np.testing.assert_allclose(task.cost.terminal_target, [15, 20 / 3, 2 * np.pi, 0, 0, 0], atol=1e-14)
    np.testing.assert_array_equal(np.diag(task.cost.terminal_weight), [1, 1, 1, 1e-3, 1e-3, 1e-3])
    np.testing.assert_array_equal(task.x0.mean, [5, 20 / 3, 0, 0, 0, 0])
    np.testing.assert_array_equal(task.x0.cov, 1e-5 * np.eye(6))
    assert task.dt == 0.1 and task.dim_x == 6 and task.dim_u == 2 and task.horizon == 100
    np.testing.assert_array_equal(task.action_limits[1], [30, 30])
    prior = task.settings.control_prior
    np.testing.assert_allclose(prior.k, P.hover_thrust)
    np.testing.assert_allclose(prior.cov, 0.01 * np.eye(2)[None].repeat(100, 0))
    # a shorter task is the first MPC window: terminal target ref[T]
    short = i2c.tasks.make("quadcopter", horizon=10)
    np.testing.assert_array_equal(short.cost.terminal_target, ref[10, :6])
    # success of the end state
    assert task.success(ref[-1, :6]) and not task.success(np.r_[15, 20 / 3, 0, 0, 0, 0])


def test_evaluation_cost_and_episode_success():
    ref = quad.reference()
    states = np.vstack([ref[:, :6], ref[-1:, :6]])  # [101, 6]
    actions = np.zeros((100, 2))
    assert quad.evaluation_cost(states, actions) == 0.0
    shifted = states + np.array([0.1, 0, 0, 0, 0.2, 0])
    assert quad.evaluation_cost(shifted, actions + 10.0) == pytest.approx(100 * (0.01 + 1e-3 * 0.04 + 2e-4), rel=1e-12)
    batch = quad.evaluation_cost(np.stack([states, shifted]), np.stack([actions, actions]))
    np.testing.assert_allclose(batch, [0.0, 100 * (0.01 + 4e-5)], rtol=1e-12)
    assert quad.episode_success(states)
    assert not quad.episode_success(states * np.array([1, 1, 0, 1, 1, 1]))          # no flip
    assert not quad.episode_success(states + np.array([0, 1.2, 0, 0, 0, 0]))        # off the path
    assert not quad.episode_success(states * np.array([1, 1, 2, 1, 1, 1]))          # two turns
    assert quad.episode_success(states + np.array([0, 0.9, 0.25, 0, 0, 0]))         # within both tolerances
    # leaving the original world fails even on the path: a reference along its left wall
    wall = ref - np.array([4.8, 0, 0, 0, 0, 0, 0, 0])
    assert not quad.episode_success(states - np.array([5.5, 0, 0, 0, 0, 0]), wall)
    assert quad.episode_success(states - np.array([4.8, 0, 0, 0, 0, 0]), wall)
    # hovering in place for the whole episode neither flips nor tracks
    hover = np.tile(quad.X0, (101, 1))
    assert not quad.episode_success(hover)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="noise"):
        i2c.tasks.make("quadcopter", noise="medium")
    with pytest.raises(ValueError, match="horizon"):
        i2c.tasks.make("quadcopter", horizon=0)
    with pytest.raises(ValueError, match="params"):
        quad.make(params=object())
    with pytest.raises(ValueError, match="N"):
        quad.reference(1)
    with pytest.raises(ValueError, match="mass"):
        replace(P, mass=-1.0)
    with pytest.raises(ValueError, match="thrust_limits"):
        replace(P, thrust_limits=(30.0, 0.0))
    with pytest.raises(ValueError, match="actions"):
        quad.evaluation_cost(np.zeros((101, 6)), np.zeros((100, 3)))
    with pytest.raises(ValueError, match="states"):
        quad.episode_success(np.zeros((10, 5)))
    with pytest.raises(ValueError, match="params"):
        make_plant(i2c.tasks.make("pendulum"))


def test_plant_renders_headless_and_hovers():
    task = i2c.tasks.make("quadcopter")
    plant = make_plant(task)
    plant.reset(quad.X0)
    for _ in range(20):
        x = plant.step(np.full(2, P.hover_thrust))
    image = plant.render(160, 120)
    plant.close()
    np.testing.assert_allclose(x, quad.X0, rtol=0, atol=PLANT_TOL)
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8 and image.std() > 1.0


def test_model_and_pybullet_rollouts_agree_through_evaluate_with_noise():
    task = i2c.tasks.make("quadcopter", horizon=30)
    policy = i2c.LinearGaussianPolicy.open_loop(np.full((30, 2), P.hover_thrust) + [-0.3, 0.4], 0.01 * np.eye(2),
                                                30, 6)
    model = i2c.evaluate(task, policy, rollouts=3, seed=7, plant="model")
    sim = make_plant(task)
    # the same loop evaluate runs on a plant: step, disturb, reset to the disturbed state
    states = np.empty_like(model.states)
    for n in range(3):
        states[n, 0] = model.states[n, 0]
        for t in range(30):
            sim.reset(states[n, t])
            eta = model.states[n, t + 1] - task.transition(model.states[n, t][None], model.actions[n, t][None])[0]
            states[n, t + 1] = sim.step(model.actions[n, t]) + eta
    sim.close()
    np.testing.assert_allclose(states, model.states, rtol=0, atol=PLANT_TOL)


def test_i2c_plans_the_flip_from_the_hover_prior():
    task = i2c.tasks.make("quadcopter")
    result = i2c.I2C(task, inference="cubature", alpha=1.0, alpha_update="closed_form", controller="expert",
                     control_prior=quad.control_prior(100)).fit(iterations=100)
    run = i2c.evaluate(task, result.policy, rollouts=1, seed=0, noise=False)
    x, u = run.states[0], task.saturate(run.actions[0])
    assert abs(x[-1, 2] - 2 * np.pi) < quad.ANGLE_TOL and task.success(x[-1])
    hovering = quad.evaluation_cost(np.tile(quad.X0, (101, 1)), np.full((100, 2), P.hover_thrust))
    assert hovering > 1500 and quad.evaluation_cost(x, u) < 60  # measured 47.2 after 100 iterations


def test_the_compiled_dynamics_are_the_closed_form_and_the_task_sweeps_compiled():
    from i2c_fg.estep import _compiled_plan

    rng = np.random.default_rng(3)
    x = 3.0 * rng.standard_normal((500, 6))
    u = rng.uniform(-5.0, 35.0, (500, 2))  # beyond both thrust limits too
    # the same arithmetic; numba's and numpy's sin / cos may differ in the last bit on some CPUs (SVML)
    np.testing.assert_allclose(P.compiled_step()(x, u), P.step(x, u), rtol=1e-14, atol=1e-14)
    task = quad.make(horizon=10)
    solver = i2c.I2C(task)
    assert _compiled_plan(solver.graph, solver.backend) is not None
