"""Receding-horizon i2c: window bookkeeping against the quadcopter's own window rule and a fresh plan, the first
action against a whole-task plan by the EM solver, the original code's quirks, the flip, the cart-pole example (its
window's plan against box-DDP's optimum, the swing-up through the push), and bad input."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.baselines import ilqr
from i2c_fg.em import closed_form_alpha
from i2c_fg.estep import prior_marginals
from i2c_fg.graph import ControlGraph
from i2c_fg.mpc import DISTURBANCES, MPC
from i2c_fg.tasks import quadcopter

#: Equal computations in a different order (the MPC's window graph against I2C's task graph).
ROUND_OFF = 1e-9


def cost_families(graph: ControlGraph):
    stage = next(f for f in graph.costs if not f.on_state)
    terminal = next(f for f in graph.costs if f.on_state)
    return stage, terminal


def whitened(targets: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """E z* for the weight's whitener, E^T E = weight (written here from the eigendecomposition)."""
    lam, V = np.linalg.eigh(weight)
    keep = lam > 1e-10 * lam.max()
    E = np.sqrt(lam[keep])[:, None] * V[:, keep].T
    return targets @ E.T


@pytest.fixture(scope="module")
def shifted():
    """A quadcopter MPC (closed-form calibration) started and shifted 47 times: windows 47..56 cross the flip."""
    task = quadcopter.make(noise="low")
    mpc = MPC(task, controller="feedback", observation="full", calibration="closed_form", warm_start=2)
    window = mpc.start(task.x0)
    calibrated = window.alpha
    for _ in range(47):
        plan = mpc.plan(window, task.x0)
        window = mpc.shift(plan.window)
    return task, mpc, window, calibrated


def test_after_shifts_every_cell_has_the_alpha_target_and_terminal_flag_of_a_fresh_plan(shifted):
    task, mpc, window, calibrated = shifted
    H, start = mpc.window, window.start
    assert start == 47
    graph = mpc.graph(window, task.x0)
    fresh = ControlGraph.from_task(mpc.window_task(start, task.x0), mpc.fresh(start, calibrated).prior, calibrated)
    stage, terminal = cost_families(graph)
    fresh_stage, fresh_terminal = cost_families(fresh)
    # targets: the quadcopter's own window rule (written by its task, not by the MPC)
    z, x_end = quadcopter.window_targets(start, H)
    np.testing.assert_array_equal(stage.measurement.target, whitened(z, np.asarray(task.cost.weight)))
    np.testing.assert_array_equal(stage.measurement.target, fresh_stage.measurement.target)
    # the terminal factor is on the window's last state, with the reference's moving target
    assert tuple(terminal.steps) == (H,) and tuple(stage.steps) == tuple(range(H))
    np.testing.assert_array_equal(terminal.measurement.target[0], whitened(x_end[None], quadcopter.Q_TERMINAL)[0])
    assert x_end[2] == 2 * np.pi and not np.allclose(x_end, np.r_[15.0, 20 / 3, 0, 0, 0, 0])  # flip, not the goal
    # one alpha, the calibrated one, for every cell including the one appended last (not the initial alpha)
    assert graph.alpha == fresh.alpha == calibrated != mpc.alpha
    for t in stage.steps:
        np.testing.assert_array_equal(stage.noise(t, graph.alpha), fresh_stage.noise(t, fresh.alpha))
    # the appended cell's prior is the task's control prior at start + H - 1
    prior = mpc.control_prior
    np.testing.assert_array_equal(window.prior.k[-1], prior.k[start + H - 1])
    np.testing.assert_array_equal(window.prior.cov[-1], prior.cov[start + H - 1])
    np.testing.assert_array_equal(window.prior.K[-1], 0.0)


def test_windows_past_the_task_end_clamp_to_its_last_targets(shifted):
    task, mpc, _, calibrated = shifted
    stage, terminal = cost_families(mpc.graph(mpc.fresh(95, calibrated), task.x0))
    z, x_end = quadcopter.window_targets(95, mpc.window)
    np.testing.assert_array_equal(stage.measurement.target, whitened(z, np.asarray(task.cost.weight)))
    np.testing.assert_array_equal(terminal.measurement.target[0], whitened(x_end[None], quadcopter.Q_TERMINAL)[0])


@pytest.mark.parametrize("controller", ["feedback", "open_loop"])
def test_window_equal_to_the_task_gives_the_first_action_of_the_whole_plan(controller):
    task = quadcopter.make(horizon=10)
    W, n = 4, 2
    # the posterior covariance: EM's own prior update ("task", the default, resets it to Sigma_u on purpose)
    mpc = MPC(task, controller=controller, window=10, sweeps=n, warm_start=W, observation="full",
              calibration="closed_form", prior_covariance="posterior")
    action = mpc.plan(mpc.start(task.x0), task.x0).action
    # the same schedule by the EM solver on the whole task: calibrate, W iterations, recalibrate, n iterations
    first = i2c.I2C(task, alpha_update=i2c.CalibratedAlpha(), controller=controller).fit(iterations=W, refine=0)
    alpha = closed_form_alpha(prior_marginals(first.graph.with_prior(first.prior, first.alpha),
                                              i2c.inference.resolve("cubature")))
    second = i2c.I2C(task, alpha=alpha, alpha_update="fixed", control_prior=first.prior,
                     controller=controller).fit(iterations=n, refine=0)
    expected = task.saturate(second.policy(0, task.x0.mean[None]))[0]
    np.testing.assert_allclose(action, expected, rtol=0, atol=ROUND_OFF)


def test_open_loop_calibration_propagates_a_consistent_joint():
    # quirk (vii): the open-loop prior's simulated joint of tau_t has Cov(x, u) = 0 and is PSD at every step
    task = quadcopter.make(horizon=10)
    mpc = MPC(task, controller="open_loop", observation="full", calibration="closed_form", warm_start=3)
    window = mpc.start(task.x0)
    marginals = prior_marginals(mpc.graph(window, task.x0), mpc.inference)
    np.testing.assert_array_equal(marginals.cov[:, :6, 6:], 0.0)
    assert np.min(np.linalg.eigvalsh(marginals.cov)) > 0.0
    assert window.alpha == pytest.approx(closed_form_alpha(marginals), rel=ROUND_OFF)


def test_applied_action_is_the_conditional_mean_at_the_belief_not_the_smoothed_action():
    task = quadcopter.make(noise="high")
    wide = i2c.Gaussian(task.x0.mean + np.r_[0.3, -0.2, 0.1, 0, 0, 0], 0.05 * np.eye(6))
    conditional = MPC(task, observation="full", state_cov=wide.cov, warm_start=3)
    smoothed = MPC(task, observation="full", state_cov=wide.cov, warm_start=3, applied="smoothed")
    window = conditional.start(wide)
    plan = conditional.plan(window, wide)
    K, k = plan.posterior.policy().K[0], plan.posterior.policy().k[0]
    np.testing.assert_allclose(plan.action, task.saturate((K @ wide.mean + k)[None])[0], rtol=0, atol=1e-12)
    other = smoothed.plan(window, wide).action
    # with P_t this wide the cost moves the smoothed x_0 and the two actions part (measured 0.4 N)
    assert np.abs(other - plan.action).max() > 0.05


def test_fully_observed_and_partially_observed_episodes_run_and_share_the_process_noise():
    task = quadcopter.make(noise="low")
    full = MPC(task, observation="full").run(seed=4, steps=5)
    partial = MPC(task).run(seed=4, steps=5)
    assert full.states.shape == (6, 6) and full.measurements is None and np.isfinite(full.cost) and full.success is None
    assert partial.measurements.shape == (5, 8)
    # the filter's belief is close to the truth with the low-noise sensor (1e-3 m)
    assert np.abs(partial.belief_mean - partial.states[:5]).max() < 5e-3


def test_low_noise_i2c_feedback_completes_the_flip_on_five_of_five_seeds():
    task = quadcopter.make(noise="low")
    mpc = MPC(task, controller="feedback")
    episodes = [mpc.run(seed) for seed in range(5)]
    assert all(e.success for e in episodes), [e.cost for e in episodes]
    # the paper's Box2D plant scored 39.98 / 41.03 (10th / 90th); ours (no walls or caps) measured 24.31 - 24.50
    assert max(e.cost for e in episodes) < 30.0


def test_cartpole_swing_up_window_follows_its_optimum_with_the_task_prior_covariance():
    # the cart-pole's defaults: a window that holds the swing-up (400 steps) and the task's Sigma_u kept by the
    # prior update. With the posterior's covariance the warm-started plan froze at 118,921 (1.56 x the window's
    # optimum, W = 30) and the PyBullet episode never swung up; with window 100 the plan stayed at u = 0.
    task = i2c.tasks.make("cartpole")
    mpc = MPC(task, observation="full", warm_start=30)
    assert (mpc.window, mpc.sweeps, mpc.prior_covariance) == (400, 1, "task")
    window = mpc.start(task.x0)
    plan = mpc.plan(window, task.x0)
    window_task = mpc.window_task(0, task.x0)
    actions = mpc.rollout_actions(plan.posterior.policy(), task.x0.mean)
    x = [task.x0.mean[None]]
    for u in actions:
        x.append(window_task.transition(x[-1], u[None]))
    planned = window_task.trajectory_cost(np.concatenate(x), actions).sum()
    optimum = ilqr(window_task, iterations=300, initial_actions=actions).cost  # box-DDP from the plan
    # measured 81,437 against 76,457 (1.065)
    assert planned < 1.10 * optimum, (planned, optimum)
    np.testing.assert_array_equal(plan.window.prior.cov, mpc.control_prior.cov[:400])


def test_cartpole_mpc_swings_up_and_catches_the_push():
    # the example of ``i2c-fg mpc cartpole`` on the model plant (the PyBullet plant's episode costs the same to 12
    # digits): process noise, a 0.5 rad/s push after step 300, success = upright over the last 100 states.
    # Measured 76,784 (the whole-task plan's noise-free rollout: 76,617); with the former defaults (window 100,
    # the posterior's covariance) 198,578: it never left the bottom.
    task = i2c.tasks.make("cartpole")
    episode = MPC(task, observation="full").run(seed=0, disturbance=DISTURBANCES["cartpole"])
    assert episode.success, episode.cost
    assert episode.states[301, 3] - episode.states[300, 3] > 0.4  # the push arrived while the pole was up
    assert np.cos(episode.states[300, 1]) > 0.9
    assert episode.cost < 80_000.0


def test_bad_input_is_refused_before_any_work():
    task = quadcopter.make(noise="low")
    calls = []

    def g(x):
        calls.append(1)
        return np.zeros((x.shape[0], 7))

    wrong = i2c.MeasurementModel(g, 8, 1e-6 * np.eye(8))
    with pytest.raises(ValueError, match=r"sensor g must return shape \[N, 8\]"):
        MPC(task, sensor=wrong)
    assert calls == [1]

    class NotPD:
        g, dim_y, noise_cov = staticmethod(lambda x: x[:, :2]), 2, np.array([[1.0, 2.0], [2.0, 1.0]])

    with pytest.raises(ValueError, match="sensor noise_cov must be symmetric positive definite"):
        MPC(task, sensor=NotPD())
    with pytest.raises(ValueError, match="window must be at most the task's horizon 100, got 101"):
        MPC(task, window=101)
    with pytest.raises(ValueError, match="sweeps must be an integer >= 1, got 0"):
        MPC(task, sweeps=0)
    with pytest.raises(ValueError, match="method must be one of i2c, ilqr"):
        MPC(task, method="cem")
    with pytest.raises(ValueError, match="prior_covariance must be one of posterior, task"):
        MPC(task, prior_covariance="fixed")
    with pytest.raises(ValueError, match="no measurement model"):
        MPC(i2c.tasks.make("cartpole"), window=10, sweeps=1, warm_start=1)


def test_a_user_task_must_give_the_window_sweeps_and_warm_start_as_the_docstring_says():
    task, _, _ = _failing_pendulum(after_step=-1, from_call=1)
    assert "must be given for any other task" in " ".join(MPC.__doc__.split())
    for missing in ("window", "sweeps", "warm_start"):
        given = {"window": 10, "sweeps": 1, "warm_start": 2}
        del given[missing]
        with pytest.raises(ValueError, match=f"{missing} must be given for task 'task' \\(no MPC defaults for it\\)"):
            MPC(task, observation="full", **given)


@pytest.mark.parametrize("argv, message", [
    (["pendulum"], "task must be one of cartpole, quadcopter, got 'pendulum'"),
    (["quadcopter", "--seeds", "0"], "--seeds must be an integer >= 1, got 0"),
    (["quadcopter", "--method", "cem"], "--method must be one of i2c, ilqr, got 'cem'"),
    (["quadcopter", "--noise", "medium"], "--noise must be one of low, high, got 'medium'"),
    (["quadcopter", "--bogus"], "unrecognized arguments: --bogus"),
    (["cartpole", "--noise", "high"], "--noise is the quadcopter's sensor noise; cartpole is fully observed"),
    (["quadcopter", "--out", "/proc/i2c_fg_mpc"], "--out /proc/i2c_fg_mpc is not writable: cannot create files in "
                                                  "/proc"),  # /proc: even root cannot create files there
])
def test_command_line_rejects_bad_arguments_with_one_line(argv, message, capsys):
    from i2c_fg.mpc import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_command_line_writes_its_directory_as_a_whole_and_refuses_a_used_one_without_force(tmp_path, capsys):
    from i2c_fg.mpc import main

    out = tmp_path / "run"
    argv = ["quadcopter", "--seeds", "1", "--plant", "model", "--out", str(out)]
    assert main(argv) == 0
    written = ["episode.gif", "episode.png", "pose.png", "summary.json"]
    assert sorted(p.name for p in out.iterdir()) == written
    assert f"wrote {', '.join(written)} to {out}" in capsys.readouterr().out
    (out / "mine.txt").write_text("the user's")
    assert main(argv) == 2  # before any work: no episode line
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--out {out} is not empty; use --force" in err
    assert (out / "mine.txt").read_text() == "the user's"
    assert main([*argv, "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging directory left behind


def _failing_pendulum(after_step: int, from_call: int):
    """A fully observed pendulum (numpy model) whose f returns NaN from its ``from_call``-th call after the
    episode's control step ``after_step`` (the disturbance hook marks the step), and the MPC keywords for it."""
    calls = {"since": None}
    dt = 0.05

    def f(x, u):
        omega = x[:, 1] + dt * (9.81 * np.sin(x[:, 0]) + u[:, 0] - 0.1 * x[:, 1])
        y = np.stack([x[:, 0] + dt * omega, omega], axis=1)
        if calls["since"] is not None:
            calls["since"] += 1
            if calls["since"] >= from_call:
                y[:] = np.nan
        return y

    def mark(t):
        if t == after_step:
            calls["since"] = 0
        return np.zeros(2)

    dynamics = i2c.FunctionDynamics(f, 2, 1, noise_cov=1e-6 * np.eye(2))
    cost = i2c.QuadraticCost(np.zeros(3), np.diag([10.0, 1.0, 0.1]))
    task = i2c.Task(dynamics, cost, i2c.Gaussian(np.array([0.5, 0.0]), 1e-6 * np.eye(2)), 30, dt=dt,
                    settings=i2c.Settings(control_prior=i2c.Gaussian(np.zeros(1), np.eye(1))))
    return task, mark, calls


@pytest.mark.parametrize("method, message", [
    ("i2c", "dynamics factor: function returned non-finite values"),
    ("ilqr", "the dynamics f returned non-finite values on the rollout of the window's controller"),
])
def test_a_failure_in_an_episode_names_its_control_step_and_the_step_in_the_window(method, message):
    # after step 4's transition f is called by the plan of control step 5: once by the window task's probe of f,
    # then once per window step (the E-step's forward sweep, or iLQR's warm-start rollout): its 5th call is
    # window step 3
    task, mark, _ = _failing_pendulum(after_step=4, from_call=5)
    mpc = MPC(task, method=method, window=10, sweeps=1, warm_start=2, observation="full")
    with pytest.raises(i2c.NumericalError) as info:
        mpc.run(seed=0, noise=False, disturbance=mark)
    assert (info.value.control_step, info.value.time_step) == (5, 3)
    assert str(info.value) == f"{message} (MPC control step 5, window step 3)"


def test_a_failure_in_the_warm_start_says_so():
    task, _, calls = _failing_pendulum(after_step=-1, from_call=2)
    calls["since"] = 0  # NaN from the first call after the window task's probe
    with pytest.raises(i2c.NumericalError, match=r"\(MPC control step 0, warm start, window step 0\)$"):
        MPC(task, window=10, sweeps=1, warm_start=2, observation="full").run(seed=0)


def test_a_failure_in_control_step_0s_own_plan_is_not_the_warm_starts():
    """iLQR-MPC without warm-start iterations (its start computes nothing): the first plan's failure is
    control step 0's, not the warm start's."""
    task, _, calls = _failing_pendulum(after_step=-1, from_call=2)
    calls["since"] = 0  # NaN from the first call after the window task's probe
    with pytest.raises(i2c.NumericalError, match=r"\(MPC control step 0, window step 0\)$"):
        MPC(task, method="ilqr", window=10, sweeps=1, warm_start=0, observation="full").run(seed=0)


@pytest.mark.parametrize("method", ["i2c", "ilqr"])
def test_a_model_the_windows_task_refuses_names_the_control_step(method):
    """f non-finite at the belief itself (the window task's probe refuses it): a NumericalError at the control
    step, where it was a bare ValueError."""
    task, mark, _ = _failing_pendulum(after_step=4, from_call=1)
    mpc = MPC(task, method=method, window=10, sweeps=1, warm_start=2, observation="full")
    with pytest.raises(i2c.NumericalError, match=r"non-finite values at the initial state.*\(MPC control step 5\)$"):
        mpc.run(seed=0, noise=False, disturbance=mark)
