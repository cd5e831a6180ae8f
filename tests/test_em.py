"""EM: alpha strategies, control-prior updates, likelihood monotonicity, failure reporting."""

from __future__ import annotations

import time

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.estep import estep

from conftest import to_graph, to_prior, to_task  # noqa: E402
from reference import dense_covariance, random_problem  # noqa: E402


def test_closed_form_alpha_on_a_two_step_problem():
    """alpha = (T dz + dzT) / (sum_t E[C_t] + E[C_T]), expectations from the dense posterior."""
    p = random_problem(np.random.default_rng(2), 1, 1, T=2, noise=0.3, alpha=0.4)
    post, _ = estep(to_graph(p))
    costs = dense_covariance(p).expected_costs()
    assert i2c.closed_form_alpha(post) == pytest.approx((2 * 2 + 1) / sum(costs), rel=1e-12)


def test_ratio_limited_alpha_respects_its_bounds():
    p = random_problem(np.random.default_rng(4), 2, 1, T=5, noise=0.1, alpha=0.4)
    post, _ = estep(to_graph(p))
    free = i2c.closed_form_alpha(post)
    for alpha in (1e-3, free, 1e3):
        for lower, upper in ((0.99, 1.01), (0.5, 2.0), (1.0, 1.0)):
            new = i2c.RatioLimitedAlpha(lower, upper).update(alpha, post)
            assert lower * alpha * (1 - 1e-15) <= new <= upper * alpha * (1 + 1e-15)
            assert new == pytest.approx(np.clip(free, lower * alpha, upper * alpha), rel=1e-14)
    with pytest.raises(ValueError, match="lower <= 1 <= upper"):
        i2c.RatioLimitedAlpha(1.1, 2.0)


@pytest.mark.parametrize("noise", [None, 0.05], ids=["deterministic", "noisy"])
def test_em_on_alpha_alone_never_decreases_the_exact_marginal_likelihood(noise):
    p = random_problem(np.random.default_rng(8), 3, 1, T=10, noise=noise, alpha=0.01)
    task = to_task(p)
    result = i2c.I2C(task, alpha=0.01, alpha_update="closed_form", controller="prior",
                     control_prior=to_prior(p)).fit(iterations=15)
    lml = result.history.log_likelihood
    assert np.all(np.diff(lml) >= -1e-9 * np.abs(lml[:-1])), np.diff(lml)
    assert lml[-1] > lml[0] + 1.0  # it moved: alpha started far from its optimum
    # and each recorded value is the exact log p(z* | alpha) of the dense reference
    for alpha, value in zip(result.history.alpha[[0, 5, -1]], lml[[0, 5, -1]]):
        p.alpha = alpha
        assert value == pytest.approx(dense_covariance(p).log_likelihood, rel=1e-10)


def test_fixed_alpha_stays_and_calibrated_alpha_is_set_from_the_prior_once():
    task = i2c.tasks.make("linear", horizon=20)
    prior = i2c.Gaussian(np.zeros(1), 4.0 * np.eye(1))
    fixed = i2c.I2C(task, alpha=0.3, alpha_update="fixed", control_prior=prior).fit(iterations=4)
    np.testing.assert_array_equal(fixed.history.alpha, 0.3)
    calibrated = i2c.I2C(task, alpha=0.3, alpha_update="calibrated", control_prior=prior).fit(iterations=4)
    alphas = calibrated.history.alpha
    np.testing.assert_array_equal(alphas, alphas[0])
    # the calibration is the closed form on the simulated prior: cost dims over the prior's expected cost
    from i2c_fg.estep import prior_marginals
    from i2c_fg.graph import ControlGraph

    graph = ControlGraph.from_task(task, i2c.LinearGaussianPolicy.open_loop(np.zeros(1), 4.0 * np.eye(1), 20, 2), 1.0)
    simulated = prior_marginals(graph)
    assert alphas[0] == pytest.approx(i2c.closed_form_alpha(simulated), rel=1e-12)
    # and calibration from a given posterior
    given = estep(graph)[0]
    calib = i2c.I2C(task, alpha_update=i2c.CalibratedAlpha(given), control_prior=prior).fit(iterations=2)
    assert calib.history.alpha[0] == pytest.approx(i2c.closed_form_alpha(given), rel=1e-12)


def test_open_loop_controller_uses_the_posterior_u_marginal():
    task = i2c.tasks.make("linear", horizon=15)
    solver = i2c.I2C(task, alpha=1.0, alpha_update="fixed", controller="open_loop",
                     control_prior=i2c.Gaussian(np.zeros(1), np.eye(1)))
    result = solver.fit(iterations=1)
    np.testing.assert_array_equal(result.prior.K, 0.0)
    np.testing.assert_allclose(result.prior.k, result.posterior.action_mean)
    np.testing.assert_allclose(result.prior.cov, result.posterior.action_cov)


def test_history_and_early_stopping():
    task = i2c.tasks.make("linear", horizon=20)
    result = i2c.I2C(task, alpha=300.0, alpha_update="fixed", controller="feedback").fit(iterations=200, tol=1e-9)
    h = result.history
    assert 2 <= h.iterations < 200
    assert h.alpha.shape == h.cost.shape == h.log_likelihood.shape == h.time.shape == (h.iterations,)
    assert np.all(h.time > 0) and set(h.phase) == {"em"}
    # tol is on the noise-free rollout cost of the posterior controller: the last change is below it
    assert abs(h.rollout_cost[-1] - h.rollout_cost[-2]) <= 1e-9 * h.rollout_cost[-2]
    # the recorded rollout cost is what the policy achieves: an independent rollout, never below LQR's
    x = [task.x0.mean]
    for t in range(task.horizon):
        x.append(task.dynamics.A @ x[-1] + task.dynamics.B @ result.policy(t, x[-1]) + task.dynamics.c)
    u = np.stack([result.policy(t, x[t]) for t in range(task.horizon)])
    assert h.rollout_cost[-1] == pytest.approx(task.trajectory_cost(np.array(x), u).sum(), rel=1e-12)
    lqr = i2c.task_lqr(task)
    x_lqr, u_lqr = lqr.rollout(task.x0.mean)
    assert h.rollout_cost[-1] >= task.trajectory_cost(x_lqr, u_lqr).sum() * (1 - 1e-12)


def test_progress_prints_one_line_per_iteration(capsys):
    i2c.I2C(i2c.tasks.make("linear", horizon=10)).fit(iterations=3, progress=True)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and lines[-1].startswith("iter    3/3")


def _exploding_task(bad_iteration_calls: int):
    """A nonlinear task whose dynamics return NaN from a given call on."""
    calls = {"n": 0}

    def f(x, u):
        calls["n"] += 1
        out = x + 0.1 * np.concatenate([x[:, 1:], u], axis=1)
        if calls["n"] > bad_iteration_calls:
            out[:] = np.nan
        return out

    dyn = i2c.FunctionDynamics(f, 2, 1, noise_cov=1e-4 * np.eye(2))
    cost = i2c.QuadraticCost(np.zeros(3), np.eye(3))
    return i2c.Task(dyn, cost, i2c.Gaussian(np.ones(2), 1e-2 * np.eye(2)), horizon=10), calls


def test_non_finite_dynamics_are_reported_with_iteration_and_time_step_and_best_result_kept():
    # the Task probe is call 1; each iteration's E-step then makes 10 calls (the rollout of the previous
    # iteration's controller rides along them, one more row): fail in the third iteration's E-step, at step 3
    task, calls = _exploding_task(bad_iteration_calls=1 + 2 * 10 + 3)
    solver = i2c.I2C(task, inference="cubature", alpha=1.0, alpha_update="fixed")
    with pytest.raises(i2c.NumericalError) as info:
        solver.fit(iterations=5)
    error = info.value
    # iterations count from 1, as the progress lines do
    assert error.iteration == 3 and error.time_step == 3
    assert "dynamics factor" in str(error) and "non-finite" in str(error)
    assert "EM iteration 3" in str(error) and "time step 3" in str(error)
    # the best iterate by log p(z* | alpha) is kept (fixed alpha: EM does not decrease it, so the last)
    assert error.result is not None and error.result.history.iterations == 2
    assert error.result.posterior.log_likelihood == error.result.history.log_likelihood.max()


def _switched_task():
    """A nonlinear task whose dynamics switch, when told, to returning NaN or raising the user's own error."""
    mode = {"now": None}

    def f(x, u):
        if mode["now"] == "raise":
            raise KeyError("the user's model failed")
        out = x + 0.1 * np.concatenate([x[:, 1:], np.sin(u)], axis=1)
        if mode["now"] == "nan":
            out[:] = np.nan
        return out

    dyn = i2c.FunctionDynamics(f, 2, 1, noise_cov=1e-4 * np.eye(2))
    cost = i2c.QuadraticCost(np.zeros(3), np.eye(3))
    return i2c.Task(dyn, cost, i2c.Gaussian(np.ones(2), 1e-2 * np.eye(2)), horizon=10), mode


def _switch_after(mode: dict, iteration: int, to: str):
    def callback(i, posterior, alpha):
        if i == iteration:
            mode["now"] = to
    return callback


def test_a_failure_in_the_polish_names_the_dynamics_the_phase_and_the_time_step_and_keeps_the_best_result():
    task, mode = _switched_task()
    solver = i2c.I2C(task, alpha_update="fixed")
    with pytest.raises(i2c.NumericalError) as info:
        solver.fit(iterations=3, refine=0, polish=5, callback=_switch_after(mode, 3, "nan"))
    error = info.value
    # f(x_0, u_0) on the rollout of the EM controller is the first non-finite value: time step 0
    assert (error.phase, error.iteration, error.time_step) == ("polish", 4, 0)
    assert str(error) == ("the dynamics f returned non-finite values on the rollout of the controller to polish "
                          "(polish phase, iteration 4, time step 0)")
    assert error.result is not None and error.result.history.iterations == 3


def test_a_failure_in_the_refine_phase_names_it():
    task, mode = _switched_task()
    # iteration 3's E-step ran with iteration 2's (before the switch); iteration 4's is the first to fail
    with pytest.raises(i2c.NumericalError, match=r"\(refine phase, iteration 4, time step 0\)") as info:
        i2c.I2C(task, alpha_update="fixed").fit(iterations=1, refine=3, polish=0,
                                                callback=_switch_after(mode, 2, "nan"))
    assert info.value.phase == "refine" and info.value.result is not None


@pytest.mark.parametrize("phases, switch, where", [
    ({"iterations": 4, "refine": 0, "polish": 0}, 2, "EM iteration 3"),
    ({"iterations": 1, "refine": 3, "polish": 0}, 1, "refine phase, iteration 2"),
    ({"iterations": 3, "refine": 0, "polish": 5}, 3, "polish phase, iteration 4"),
])
def test_an_error_the_users_function_raises_keeps_its_type_with_a_note_naming_phase_and_iteration(phases, switch,
                                                                                                  where):
    task, mode = _switched_task()
    with pytest.raises(KeyError, match="the user's model failed") as info:
        i2c.I2C(task, alpha_update="fixed").fit(callback=_switch_after(mode, switch, "raise"), **phases)
    *inside, located = info.value.__notes__
    assert located == f"(raised in I2C.fit, {where})"
    # raised inside the compiled sweep (EM, refine), its callback names the function and the time step first;
    # the polish rolls out in Python
    assert inside == ([] if "polish" in where else ["(raised by f(x, u) at time step 0)"])


def test_lost_definiteness_is_reported():
    """A hugely unstable system overflows the covariance recursion: detected, not propagated."""
    dyn = i2c.LinearDynamics(np.array([[1e90]]), np.array([[1.0]]))
    cost = i2c.QuadraticCost(np.zeros(2), np.eye(2) * 1e-300)
    task = i2c.Task(dyn, cost, i2c.Gaussian(np.ones(1), np.eye(1)), horizon=6)
    with pytest.raises(i2c.NumericalError) as info:
        i2c.I2C(task, alpha_update="fixed").fit(iterations=2)
    # P_1 ~ 1e180, P_2 overflows
    assert info.value.iteration == 1 and info.value.time_step == 2
    assert "non-finite" in str(info.value)


@pytest.mark.parametrize("task", [None, "linear", {"horizon": 3}])
def test_the_task_argument_must_be_a_task(task):
    with pytest.raises(ValueError, match="task must be an i2c_fg.Task"):
        i2c.I2C(task)


def test_linear_task_with_noise_recommends_a_plan_that_predicts_the_rollouts():
    """With process noise the linear task plans certainty-equivalent: the planned cost is what the policy
    achieves (within the noise's own spread), where the stochastic plan at alpha = 300 is risk seeking."""
    task = i2c.tasks.make("linear", noise_cov=1e-4 * np.eye(2))
    result = i2c.I2C(task).fit()
    median = np.median(i2c.evaluate(task, result.policy, rollouts=50, seed=0).costs)
    assert result.posterior.total_cost == pytest.approx(median, rel=0.05)
    with pytest.warns(RuntimeWarning, match="risk"):
        i2c.I2C(task, stochastic=True).fit()


@pytest.mark.parametrize("refine", [0, 2])
def test_each_iteration_calls_f_once_per_step_and_records_its_own_controllers_rollout_cost(refine):
    """The monitor rides along the next iteration's sweep: T calls of f per iteration (the last controller
    rolled out on its own), and every recorded rollout cost is that of the iteration's own controller."""
    from i2c_fg.converge import rollout_cost
    from i2c_fg.tasks import pendulum

    base = pendulum.make(horizon=40)
    calls = {"n": 0}

    def f(x, u):
        calls["n"] += 1
        return pendulum.dynamics(x, u)

    dyn = i2c.FunctionDynamics(f, 2, 1, noise_cov=base.dynamics.noise_cov)
    task = i2c.Task(dyn, base.cost, base.x0, base.horizon, action_limits=base.action_limits)
    policies = []
    solver = i2c.I2C(task, inference="cubature")
    calls["n"] = 0
    result = solver.fit(iterations=6, refine=refine, polish=0,
                        callback=lambda i, posterior, alpha: policies.append(posterior.policy()))
    n = result.history.iterations
    assert n == 6 + refine and calls["n"] == (n + 1) * task.horizon
    independent = [rollout_cost(base, policy) for policy in policies]  # the numba model, rolled out on its own
    np.testing.assert_allclose(result.history.rollout_cost, independent, rtol=1e-12)


def test_a_fit_cut_off_by_max_time_blames_the_cut_when_its_plan_and_rollout_disagree():
    """The double cart-pole's fourth iteration plans 92.4 against a rollout that overflows (inf): a fit cut off
    there has a plan unlike its rollout because it stopped, not because its posterior is risk seeking."""
    task = i2c.tasks.make("double_cartpole")
    i2c.I2C(task).fit(iterations=1, polish=0)  # compiled before the clock matters

    def stall(i, posterior, alpha):
        if i == 4:
            time.sleep(1.5)

    with pytest.warns(RuntimeWarning, match="differ by more than") as caught:
        result = i2c.I2C(task).fit(max_time=1.0, callback=stall)
    assert result.history.iterations == 4
    message = str(caught[0].message)
    assert "max_time cut the fit off after 4 iterations, before the plan settled" in message
    assert "risk seeking" not in message


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the plan and the diverging rollout disagree
def test_the_polish_is_skipped_when_the_rollout_it_would_start_from_diverges():
    """Four EM iterations on the double cart-pole leave a controller whose rollout diverges: the polish has
    nothing to start from, so the fit returns EM's result (it used to fail in the polish)."""
    result = i2c.I2C(i2c.tasks.make("double_cartpole")).fit(iterations=4, refine=0)
    assert np.isinf(result.history.rollout_cost[-1]) and result.polish is None
    assert list(result.history.phase) == ["em"] * 4
