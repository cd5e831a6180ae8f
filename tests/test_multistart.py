"""Multi-start EM (I2C(task, starts=...)): one start is the ordinary fit bit for bit; B starts are B separate
fits, batched or not; the best is chosen by the final rollout cost; bad input is refused before any work;
a failing start is reported while the others go on."""

from __future__ import annotations

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg import multistart
from i2c_fg.tasks import pendulum

from conftest import ROUND_OFF  # noqa: E402

#: Short fits: every phase runs (EM, refine, polish) in well under a second per start.
FIT = {"iterations": 12, "refine": 3, "polish": 10}


def numpy_pendulum(horizon: int = 60, nan_above: float | None = None) -> i2c.Task:
    """The pendulum task with its dynamics and features as plain numpy callables (the user's case: the sweep
    steps in Python around them, so the starts' calls are stacked). nan_above: the cost features are NaN
    for rows with a commanded |u| above it (a start whose prior asks for such actions fails; the dynamics
    see the saturated action)."""
    base = pendulum.make(horizon)

    def f(x, u):
        torque = np.clip(u[:, 0], -pendulum.U_MAX, pendulum.U_MAX)
        acc = (1.5 * pendulum.G / pendulum.LENGTH * np.sin(x[:, 0]) - pendulum.DAMPING * x[:, 1]
               + 3.0 * torque / (pendulum.MASS * pendulum.LENGTH**2))
        v = x[:, 1] + pendulum.DT * acc
        return np.stack([x[:, 0] + pendulum.DT * v, v], axis=1)

    def h(x, u):
        z = np.stack([np.sin(x[:, 0]), np.cos(x[:, 0]), x[:, 1], u[:, 0]], axis=1)
        if nan_above is not None:
            z[np.abs(u[:, 0]) > nan_above] = np.nan
        return z

    def h_T(x):
        return np.stack([np.sin(x[:, 0]), np.cos(x[:, 0]), x[:, 1]], axis=1)

    cost = base.cost
    return i2c.Task(i2c.FunctionDynamics(f, 2, 1, noise_cov=base.dynamics.noise_cov),
                    i2c.QuadraticCost(cost.target, cost.weight, h=h, terminal_target=cost.terminal_target,
                                      terminal_weight=cost.terminal_weight, terminal_h=h_T),
                    base.x0, horizon, name="pendulum", settings=base.settings, action_limits=base.action_limits,
                    dt=base.dt)


def assert_same_fit(a: i2c.I2CResult, b: i2c.I2CResult, rtol: float = 0.0) -> None:
    """Every array of two results equal (rtol 0: bit for bit), wall times aside."""
    def same(x, y):
        if rtol == 0.0:
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * max(1.0, float(np.max(np.abs(y)))))

    for x, y in ((a.posterior.mean, b.posterior.mean), (a.posterior.cov, b.posterior.cov),
                 (a.posterior.terminal.mean, b.posterior.terminal.mean), (a.policy.K, b.policy.K),
                 (a.policy.k, b.policy.k), (a.policy.cov, b.policy.cov), (a.alpha, b.alpha)):
        same(x, y)
    assert a.history.iterations == b.history.iterations
    np.testing.assert_array_equal(a.history.phase, b.history.phase)
    for name in ("alpha", "cost", "log_likelihood", "rollout_cost"):
        same(getattr(a.history, name), getattr(b.history, name))


@pytest.mark.parametrize("make", [pendulum.make, numpy_pendulum], ids=["compiled-sweep", "numpy-model"])
@pytest.mark.parametrize("batched", [True, False], ids=["batched", "one-by-one"])
def test_one_start_is_the_ordinary_fit_bit_for_bit(make, batched):
    task = make(horizon=60)
    ordinary = i2c.I2C(task).fit(**FIT)
    single = i2c.I2C(task, starts=1, batched=batched).fit(**FIT)
    assert ordinary.starts is None and single.starts.count == 1 and single.starts.best == 0
    assert set(single.history.phase) == {"em", "refine", "polish"}  # every phase ran
    assert_same_fit(single, ordinary)
    assert single.starts.rollout_cost[0] == ordinary.history.rollout_cost[-1]


@pytest.mark.parametrize("make, batched, rtol", [
    (numpy_pendulum, True, ROUND_OFF), (numpy_pendulum, False, 0.0), (pendulum.make, True, 0.0)],
    ids=["numpy-model-batched", "numpy-model-one-by-one", "compiled-sweep"])
def test_starts_are_separate_fits_from_their_priors_and_the_best_is_kept(make, batched, rtol):
    """Each start equals the ordinary fit from its prior: to round-off where the starts' calls of f and h are
    stacked (a numpy model, batched), bit for bit where each start runs on its own (one by one, or a
    compiled model); the returned result is the start with the lowest final rollout cost."""
    task = make(horizon=60)
    result = i2c.I2C(task, starts=3, seed=4, batched=batched).fit(**FIT)
    starts = result.starts
    assert starts.count == 3 and starts.failed == ()
    np.testing.assert_array_equal(starts.priors[0].k, i2c.I2C(task).prior.k)  # start 0: the task's prior
    for b, prior in enumerate(starts.priors):
        alone = i2c.I2C(task, control_prior=prior).fit(**FIT)
        assert_same_fit(starts.results[b], alone, rtol=rtol)
        assert starts.rollout_cost[b] == starts.results[b].history.rollout_cost[-1]
    assert len(set(starts.rollout_cost)) == 3  # the starts went different ways
    assert starts.best == int(np.argmin(starts.rollout_cost))
    assert_same_fit(result, starts.results[starts.best])
    assert starts.time.shape == starts.active.shape and starts.active[0] == 3


def _with_stage_features(task: i2c.Task, h) -> i2c.Task:
    c = task.cost
    return i2c.Task(task.dynamics, i2c.QuadraticCost(c.target, c.weight, h=h, terminal_target=c.terminal_target,
                                                     terminal_weight=c.terminal_weight, terminal_h=c.terminal_h),
                    task.x0, task.horizon, settings=task.settings, action_limits=task.action_limits, dt=task.dt)


def test_batched_rounds_call_f_and_h_once_per_step_for_all_starts():
    """One iteration of 4 starts on a numpy model: the E-steps' and the rollouts' calls of f and h are
    stacked per step, and the posteriors' expected costs take one call of h on the 4 starts' smoothed points
    of every step."""
    calls = {"f": [], "h": []}
    task = numpy_pendulum(horizon=20)
    f, h = task.dynamics.f, task.cost.h

    def counting(name, g):
        return lambda x, u: calls[name].append(x.shape[0]) or g(x, u)

    task = _with_stage_features(task, counting("h", h))
    task = i2c.Task(i2c.FunctionDynamics(counting("f", f), 2, 1, noise_cov=task.dynamics.noise_cov), task.cost,
                    task.x0, task.horizon, settings=task.settings, action_limits=task.action_limits, dt=task.dt)
    for made in calls.values():  # (the task's own checks of its functions)
        made.clear()
    i2c.I2C(task, starts=4).fit(iterations=1, refine=0, polish=0)
    points, T = 2 * 3, task.horizon  # cubature on tau = [x; u]
    assert calls["f"].count(4 * points) == T  # the E-step: one call per step on the 4 starts' points
    assert calls["f"].count(4) == T  # the rollout monitor: one call per step on the 4 starts' states
    assert len(calls["f"]) == 2 * T  # and none per start
    assert calls["h"].count(4 * points) == T  # the sweep's
    assert calls["h"].count(4 * T * points) == 1  # the expected costs: one call for all steps and starts
    assert calls["h"].count(T * points) == 0  # none per start


def test_a_batch_whose_expected_costs_fail_for_one_graph_fails_that_graph_alone():
    """h non-finite at one graph's smoothed beliefs alone (from step 13 on; the sweeps' calls are fine): the
    stacked call of the expected costs fails, that graph's E-step says what its own says, at its own step,
    and the others' posteriors are what they are alone."""
    from i2c_fg.estep import estep, estep_batch
    from i2c_fg.graph import ControlGraph

    task = numpy_pendulum(horizon=20)
    h, points = task.cost.h, 2 * 3
    block = task.horizon * points  # one graph's rows in an expected costs' call
    armed = {"u_0": None}  # the failing graph's smoothed u_0, by which its rows are known

    def failing(x, u):
        z = h(x, u)
        if armed["u_0"] is not None and x.shape[0] % block == 0:  # one graph's expected costs, or stacked ones'
            for first in range(0, x.shape[0], block):
                if abs(u[first:first + points].mean() - armed["u_0"]) < 1e-6:
                    z[first + 13 * points:first + block] = np.nan
        return z

    task = _with_stage_features(task, failing)
    prior = i2c.I2C(task).prior
    base = ControlGraph.from_task(task, prior, 0.8)
    graphs = [base.with_prior(i2c.LinearGaussianPolicy(prior.K, prior.k + shift, prior.cov), 0.8)
              for shift in (0.0, 3.0, -3.0)]
    alone = [estep(g, i2c.Cubature())[0] for g in graphs]
    armed["u_0"] = alone[0].mean[0, -1]
    together = estep_batch(graphs, i2c.Cubature())
    with pytest.raises(i2c.NumericalError) as error:
        estep(graphs[0], i2c.Cubature())
    assert isinstance(together[0], i2c.NumericalError) and str(together[0]) == str(error.value)
    assert together[0].time_step == error.value.time_step == 13
    for answer, own in zip(together[1:], alone[1:]):
        np.testing.assert_array_equal(answer[0].expected_cost, own.expected_cost)
        np.testing.assert_array_equal(answer[0].mean, own.mean)


def test_ties_go_to_start_0_and_explicit_priors_are_starts_1_on():
    task = numpy_pendulum(horizon=30)
    prior = i2c.I2C(task).prior
    result = i2c.I2C(task, starts=[prior, prior]).fit(iterations=3, refine=0, polish=0)
    assert result.starts.count == 3 and result.starts.priors[0] is prior
    assert len(set(result.starts.rollout_cost)) == 1 and result.starts.best == 0


def test_perturbed_priors_are_seeded_draws_from_the_prior():
    """k^b_t = k_t + spread L_t eps^b_t; start b's draw does not depend on B; K and Sigma are kept."""
    task = pendulum.make()
    base = i2c.I2C(task).prior
    three = i2c.I2C(task, starts=3, seed=7).starts
    five = i2c.I2C(task, starts=5, seed=7, spread=0.1).starts
    L = np.linalg.cholesky(base.cov)
    for b in (1, 2):
        eps = np.linalg.solve(L, (three[b].k - base.k)[..., None])[..., 0]
        np.testing.assert_allclose(five[b].k - base.k, 0.1 * (three[b].k - base.k), rtol=1e-12, atol=1e-15)
        assert abs(eps.std() - 1.0) < 0.3 and abs(eps.mean()) < 0.3  # standard normal draws
        np.testing.assert_array_equal(three[b].cov, base.cov)
        np.testing.assert_array_equal(three[b].K, base.K)
    assert not np.array_equal(three[1].k, i2c.I2C(task, starts=3, seed=8).starts[1].k)
    rng = np.random.default_rng(7)
    np.testing.assert_array_equal(i2c.I2C(task, starts=3, seed=rng).starts[2].k, three[2].k)


@pytest.mark.parametrize("kwargs, message", [
    ({"starts": 0}, "starts must be an integer >= 1"),
    ({"starts": -2}, "starts must be an integer >= 1"),
    ({"starts": True}, "starts must be a positive integer B or a sequence"),
    ({"starts": 2.0}, "starts must be a positive integer B or a sequence"),
    ({"starts": "4"}, "starts must be a positive integer B or a sequence"),
    ({"starts": []}, "must not be empty"),
    ({"starts": [i2c.Gaussian(np.zeros(2), np.eye(2))]}, r"starts\[0\] \(the prior of start 1\): control_prior must"),
    ({"starts": ["prior"]}, r"starts\[0\].*must be a Gaussian or a LinearGaussianPolicy"),
    ({"starts": 3, "seed": -1}, "seed must be an integer >= 0 or a numpy.random.Generator"),
    ({"starts": 3, "seed": 1.5}, "seed must be an integer >= 0 or a numpy.random.Generator"),
    ({"starts": 3, "spread": 0.0}, "spread must be a finite number > 0"),
    ({"seed": 3}, "pass starts=B with them"),
    ({"starts": [i2c.Gaussian(np.zeros(1), np.eye(1))], "seed": 1}, "with a sequence of priors they are unused"),
    ({"starts": 2, "batched": 1}, "batched must be True or False"),
])
def test_bad_multistart_arguments_are_refused_before_any_work(kwargs, message):
    calls = []
    base = pendulum.make(horizon=10)
    task = i2c.Task(i2c.FunctionDynamics(lambda x, u: calls.append(1) or x, 2, 1), base.cost, base.x0, 10)
    calls.clear()  # the Task's own probe of f
    with pytest.raises(ValueError, match=message):
        i2c.I2C(task, **kwargs)
    assert not calls


def test_a_failing_start_is_reported_and_the_others_go_on(capsys):
    task = numpy_pendulum(horizon=30, nan_above=50.0)
    wild = i2c.Gaussian(np.array([400.0]), 0.5 * np.eye(1))  # every action far beyond |u| = 50: NaN costs
    result = i2c.I2C(task, starts=[wild, i2c.Gaussian(np.zeros(1), 0.5 * np.eye(1))]).fit(
        iterations=5, refine=0, polish=0, progress=True)
    starts = result.starts
    assert starts.failed == (1,) and starts.results[1] is None and starts.rollout_cost[1] == np.inf
    error = starts.errors[1]
    assert isinstance(error, i2c.NumericalError) and error.iteration == 1 and "non-finite" in str(error)
    assert starts.best in (0, 2) and starts.results[0].history.iterations == 5
    err = capsys.readouterr().err
    assert "start 1/3  failed: cost factor: function returned non-finite values" in err
    assert err.count("start 0/3  iter") == 5 and "start 1/3  failed at EM iteration 1" in err
    assert f"start {starts.best}/3  final rollout" in err and "(best)" in err


def test_when_every_start_fails_the_fit_raises():
    task = numpy_pendulum(horizon=30, nan_above=50.0)
    wild = i2c.Gaussian(np.array([400.0]), 0.5 * np.eye(1))
    with pytest.raises(i2c.NumericalError, match="every one of the 2 starts failed; start 0: cost factor") as info:
        i2c.I2C(task, control_prior=wild, starts=[wild]).fit(iterations=3, refine=0, polish=0)
    assert info.value.iteration == 1 and info.value.result is None


def test_the_starts_share_the_time_budget_and_early_stopping_is_per_start():
    task = numpy_pendulum()
    result = i2c.I2C(task, starts=3).fit(iterations=10_000, refine=0, polish=0, max_time=0.5)
    iterations = [r.history.iterations for r in result.starts.results]
    assert 1 <= min(iterations) and max(iterations) - min(iterations) <= 1  # lock step: the same clock
    stopped = i2c.I2C(i2c.tasks.make("linear", horizon=20), alpha=300.0, alpha_update="fixed", controller="feedback",
                      starts=2).fit(iterations=200, tol=1e-9)
    assert all(2 <= r.history.iterations < 200 for r in stopped.starts.results)


def test_covariance_control_runs_its_terminal_e_step_per_start():
    task = i2c.tasks.make("linear_covariance")
    ordinary = i2c.I2C(task).fit(iterations=5)
    result = i2c.I2C(task, starts=2).fit(iterations=5)
    # the affine model's rollouts of both starts are one batch: x @ F^T on 2 rows rounds differently from 1 row
    assert_same_fit(result.starts.results[0], ordinary, rtol=ROUND_OFF)
    assert result.starts.results[1].history.terminal_kl.shape == (5,)


def test_the_module_default_spread_is_used():
    task = pendulum.make()
    base = i2c.I2C(task).prior
    drawn = i2c.I2C(task, starts=2, seed=0).starts[1].k - base.k
    scaled = i2c.I2C(task, starts=2, seed=0, spread=multistart.SPREAD).starts[1].k - base.k
    np.testing.assert_array_equal(drawn, scaled)


def _answer_summary(request, answer):
    """A request's answer as numbers (and an exception as its type and message)."""
    def named(e):
        return (type(e).__name__, str(e))
    value, error = answer
    if error is not None:
        return ("error", *named(error))
    if isinstance(request, multistart.FusedRequest):
        first, cost = value
        return ("fused", named(first) if isinstance(first, Exception) else first[0].total_cost, cost)
    if isinstance(request, multistart.EStepRequest):
        return ("estep", value[0].total_cost)
    return ("rollout", value)


@pytest.mark.parametrize("backend", ["cubature", "linearize"])
def test_a_batched_round_answers_every_request_as_it_would_alone(backend, monkeypatch):
    """A round mixing fused requests (one whose E-step fails, one whose monitor overflows, one on another
    backward pass), a plain E-step and a plain rollout: the batched answers are each request's own (with
    cubature the sweeps run as one compiled call; linearised, they step in Python and the monitors that
    could not ride along are rolled out as one batch)."""
    from i2c_fg import kernels
    from i2c_fg.em import _rollout_cost
    from i2c_fg.graph import ControlGraph

    task = numpy_pendulum(horizon=30)
    rng = np.random.default_rng(0)

    def prior(K, k):
        return i2c.LinearGaussianPolicy(K, k, np.broadcast_to(0.3 * np.eye(1), (30, 1, 1)))

    good, other = (prior(0.3 * rng.standard_normal((30, 1, 2)), rng.standard_normal((30, 1))) for _ in range(2))
    failing = prior(np.full((30, 1, 2), 1e300), np.zeros((30, 1)))  # its sweep overflows at step 0
    overflowing = prior(np.zeros((30, 1, 2)), np.full((30, 1), 1e300))  # its commanded u^2 overflows the cost
    inference = i2c.Cubature() if backend == "cubature" else i2c.Linearize()
    base = ControlGraph.from_task(task, good, 0.8)  # the starts' graphs share every family but the prior

    def estep(policy, smoother="information"):
        return multistart.EStepRequest(base.with_prior(policy, 0.8), inference, smoother)

    def monitor(policy):
        return multistart.RolloutRequest(task, policy, _rollout_cost)

    requests = [multistart.FusedRequest(estep(good), monitor(other)), monitor(good),
                multistart.FusedRequest(estep(failing), monitor(good)), estep(other),
                multistart.FusedRequest(estep(other), monitor(overflowing)),
                multistart.FusedRequest(estep(good, "rts"), monitor(good))]
    alone = [_answer_summary(r, multistart._attempt(r.compute)) for r in requests]
    assert alone[2][0] == "fused" and alone[2][1][0] == "NumericalError"  # the failure is the E-step's
    assert alone[4][2] == np.inf
    widths = []
    sweep = kernels.run_forward_sweep
    monkeypatch.setattr(kernels, "run_forward_sweep", lambda *a, **k: widths.append(a[3].shape[0]) or sweep(*a, **k))
    together = [_answer_summary(r, a) for r, a in zip(requests, multistart.answer_round(requests, batched=True))]
    # with cubature the three fused requests on the information pass sweep as one call (the plain E-step,
    # with no rollout to ride, and the RTS one go on their own); linearised, nothing sweeps compiled
    assert sorted(widths) == ([1, 1, 3] if backend == "cubature" else [])
    for mine, own in zip(together, alone):
        assert mine[0] == own[0]
        for a, b in zip(mine[1:], own[1:]):
            if isinstance(a, tuple):
                assert a == b
            else:
                np.testing.assert_allclose(a, b, rtol=ROUND_OFF)


def test_the_starts_report_prints_short():
    """repr(result.starts) is a summary, not every start's whole result (it ran to ~600k characters)."""
    task = i2c.tasks.make("pendulum")
    starts = i2c.I2C(task, starts=3).fit(iterations=2, refine=0, polish=0).starts
    text = repr(starts)
    assert len(text) < 300 and text.startswith("Starts(count=3, best=") and "failed=()" in text


def test_when_every_start_fails_the_error_keeps_its_phase():
    """Every start failing in the refine phase: the error says so (it lost the phase and read as EM's)."""
    from test_em import _switch_after, _switched_task

    task, mode = _switched_task()
    with pytest.raises(i2c.NumericalError, match="every one of the 2 starts failed") as info:
        i2c.I2C(task, alpha_update="fixed", starts=2).fit(iterations=1, refine=3, polish=0,
                                                          callback=_switch_after(mode, 1, "nan"))
    assert info.value.phase == "refine" and "refine phase, iteration" in str(info.value)
