"""The compiled E-step against a plain-numpy reference sweep written here (independent of i2c_fg.kernels)."""

from __future__ import annotations

import dataclasses
import math

import numba as nb
import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg import kernels
from i2c_fg.estep import _compiled_plan, _evaluate, _forward_steps, estep, forward, forward_batch
from i2c_fg.factors.cost import CostFactor
from i2c_fg.graph import ControlGraph
from i2c_fg.rollout import affine_rollouts, summed_costs
from i2c_fg.tasks import pendulum, poles

from conftest import to_graph  # noqa: E402
from reference import random_problem  # noqa: E402

#: Compiled and numpy sweeps do the same arithmetic in another order: they agree to round-off.
ROUND_OFF = 1e-12


def numpy_cubature_forward(graph: ControlGraph, f, h, h_T):
    """Reference forward filter of the standard graph with cubature, in numpy: the filtered means [T, d]
    and covariances, the predicted x_T and the innovations' log density (without the log normaliser)."""
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    d = dx + du
    ctrl, dyn = graph.control.affine, graph.dynamics
    stage, terminal = [c for c in graph.costs if not c.on_state][0], [c for c in graph.costs if c.on_state][0]
    low, high = dyn.limits

    def moments(g, m, P):
        n = m.shape[0]
        xi = np.sqrt(n) * np.vstack([np.eye(n), -np.eye(n)])
        X = m + xi @ np.linalg.cholesky(P).T
        Y = g(X)
        mu = Y.mean(0)
        return mu, (Y - mu).T @ (Y - mu) / (2 * n), (X - m).T @ (Y - mu) / (2 * n)

    def update(m, P, mom, y, R):
        mu_y, S_y, C = mom
        S = S_y + R
        G = np.linalg.solve(S, C.T).T
        v = y - mu_y
        ll = -0.5 * (v @ np.linalg.solve(S, v) + np.linalg.slogdet(2 * np.pi * S)[1])
        return m + G @ v, P - G @ S @ G.T, ll

    m, P = graph.initial.prior.mean, graph.initial.prior.cov
    means, covs, ll = np.empty((T, d)), np.empty((T, d, d)), 0.0
    for t in range(T):
        K, k, S = ctrl.H[t], ctrl.b[t], ctrl.Omega[t]
        m, P = np.r_[m, K @ m + k], np.block([[P, P @ K.T], [K @ P, K @ P @ K.T + S]])
        E = stage.measurement.E[t]
        m, P, l = update(m, P, moments(lambda v, E=E: h(v[:, :dx], v[:, dx:]) @ E.T, m, P),
                         stage.measurement.target[t], np.eye(E.shape[0]) / graph.alpha)
        ll += l
        means[t], covs[t] = m, P
        mu, S_y, _ = moments(lambda v: f(v[:, :dx], np.clip(v[:, dx:], low, high)), m, P)
        m, P = mu, S_y + dyn.noise_cov[t]
    E = terminal.measurement.E[0]
    m, P, l = update(m, P, moments(lambda v: h_T(v) @ E.T, m, P), terminal.measurement.target[0],
                     np.eye(E.shape[0]) / graph.alpha)
    return means, covs, m, P, ll + l


def random_pendulum_graph(seed: int):
    rng = np.random.default_rng(seed)
    task = pendulum.make(horizon=30, seed=seed)
    prior = i2c.LinearGaussianPolicy(0.3 * rng.standard_normal((30, 1, 2)), rng.standard_normal((30, 1)),
                                     np.broadcast_to(0.2 + rng.random() * np.eye(1), (30, 1, 1)))
    return ControlGraph.from_task(task, prior, alpha=0.5 + rng.random())


def detach(graph):
    """The same graph with its compiled model functions removed: the Python-stepped sweep."""
    for family in graph.factors:
        if family.compiled is not None:
            object.__setattr__(family, "compiled", None)
    return graph


@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_and_python_sweeps_equal_the_numpy_reference_on_a_nonlinear_task(seed):
    f, h, h_T = pendulum.dynamics, pendulum.features, pendulum.terminal_features  # the numpy reference's model
    python_graph = detach(random_pendulum_graph(seed))
    compiled_graph = random_pendulum_graph(seed)  # the built-in pendulum's f, h, h_T are numba functions
    assert _compiled_plan(compiled_graph, i2c.Cubature()) is not None
    assert _compiled_plan(python_graph, i2c.Cubature()) is None
    means, covs, m_T, P_T, ll = numpy_cubature_forward(python_graph, f, h, h_T)
    normaliser = sum(c.log_normalizer(python_graph.alpha) for c in python_graph.costs)
    for graph in (python_graph, compiled_graph):
        fwd = forward(graph, i2c.Cubature())
        np.testing.assert_allclose(fwd.filtered_mean, means, rtol=0, atol=ROUND_OFF)
        np.testing.assert_allclose(fwd.filtered_cov, covs, rtol=0, atol=ROUND_OFF)
        np.testing.assert_allclose(fwd.terminal_mean, m_T, rtol=0, atol=ROUND_OFF)
        np.testing.assert_allclose(fwd.terminal_cov, P_T, rtol=0, atol=ROUND_OFF)
        assert fwd.log_likelihood - normaliser == pytest.approx(ll, rel=ROUND_OFF)
    a, _ = estep(python_graph, i2c.Cubature())
    b, _ = estep(compiled_graph, i2c.Cubature())
    np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(a.cov, b.cov, rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(a.controller.K, b.controller.K, rtol=0, atol=1e-10)
    # the expected cost under the smoothed marginals: numpy quadrature against the compiled kernel
    np.testing.assert_allclose(b.expected_cost, a.expected_cost, rtol=ROUND_OFF, atol=0)
    assert math.isfinite(a.total_cost) and a.total_cost == pytest.approx(b.total_cost, rel=ROUND_OFF)


@pytest.mark.parametrize("dx,du", [(2, 1), (4, 2)])
def test_information_kernel_equals_the_numpy_rts_sweep_on_random_linear_tasks(dx, du):
    p = random_problem(np.random.default_rng(dx), dx, du, T=20, noise=0.05, feedback_prior=True)
    info, _ = estep(to_graph(p))
    rts, _ = estep(to_graph(p), smoother="rts")  # the covariance-form sweep in numpy
    np.testing.assert_allclose(info.mean, rts.mean, rtol=0, atol=1e-10)
    np.testing.assert_allclose(info.cov, rts.cov, rtol=0, atol=1e-10)


def test_small_dense_kernels_equal_lapack():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((7, 7))
    S = A @ A.T + 0.1 * np.eye(7)
    L, info = kernels.cholesky(S)
    assert info == 0
    np.testing.assert_allclose(L, np.linalg.cholesky(S), rtol=0, atol=1e-13)
    assert kernels.cholesky(-S)[1] == 1
    M = rng.standard_normal((12, 7))
    R = kernels.qr_r(M)
    np.testing.assert_allclose(np.abs(R), np.abs(np.linalg.qr(M, mode="r")), rtol=0, atol=1e-12)
    np.testing.assert_allclose(R.T @ R, M.T @ M, rtol=0, atol=1e-12)


def test_non_finite_dynamics_in_the_compiled_sweep_names_the_step():
    import numba as nb

    @nb.njit(cache=False)
    def blows_up(x, u):
        out = x.copy()
        if x.shape[0] > 0 and abs(x[0, 1]) >= 0.0:
            out[0, 0] = np.inf
        return out

    graph = random_pendulum_graph(0)
    object.__setattr__(graph.dynamics, "compiled", kernels.as_stage_function(blows_up))
    with pytest.raises(i2c.NumericalError, match="non-finite") as caught:
        forward(graph, i2c.Cubature())
    assert caught.value.time_step == 0


# ---- a user's numpy model functions, called back from the compiled sweep -----------------------------

def python_pendulum_graph(seed: int, f=None):
    """random_pendulum_graph with the model functions as plain Python callables (the user's case)."""
    task = pendulum.make(horizon=30, seed=seed)
    dyn = i2c.FunctionDynamics(f or (lambda x, u: pendulum.dynamics(x, u)), 2, 1,
                               noise_cov=task.dynamics.noise_cov)
    c = task.cost
    cost = i2c.QuadraticCost(c.target, c.weight, h=lambda x, u: pendulum.features(x, u),
                             terminal_target=c.terminal_target, terminal_weight=c.terminal_weight,
                             terminal_h=lambda x: pendulum.terminal_features(x))
    task = i2c.Task(dyn, cost, task.x0, task.horizon, action_limits=task.action_limits)
    rng = np.random.default_rng(seed)
    prior = i2c.LinearGaussianPolicy(0.3 * rng.standard_normal((30, 1, 2)), rng.standard_normal((30, 1)),
                                     np.broadcast_to(0.2 + rng.random() * np.eye(1), (30, 1, 1)))
    return ControlGraph.from_task(task, prior, alpha=0.5 + rng.random())


@pytest.mark.parametrize("seed", [0, 1])
def test_python_models_called_back_from_the_compiled_sweep_equal_the_python_stepped_sweep(seed):
    graph = python_pendulum_graph(seed)
    plan = _compiled_plan(graph, i2c.Cubature())
    assert plan is not None and plan.python is not None and plan.f is None  # the callback path
    called_back = forward(graph, i2c.Cubature())
    stepped = _evaluate(_forward_steps(graph, i2c.Cubature(), True))
    for name in ("filtered_mean", "filtered_cov", "predicted_mean", "predicted_cov", "terminal_mean",
                 "terminal_cov"):
        np.testing.assert_allclose(getattr(called_back, name), getattr(stepped, name), rtol=0, atol=ROUND_OFF)
    assert called_back.log_likelihood == pytest.approx(stepped.log_likelihood, rel=ROUND_OFF)


def test_a_failing_python_model_inside_the_compiled_sweep_raises_as_it_would_in_python():
    class Boom(RuntimeError):
        pass

    def raises(x, u):  # fine on the Task's probe (one state), failing on the sweep's points
        if x.shape[0] > 1:
            raise Boom("the user's f failed")
        return pendulum.dynamics(x, u)

    with pytest.raises(Boom, match="the user's f failed"):  # raised, not a crash of the process
        forward(python_pendulum_graph(0, raises), i2c.Cubature())

    def wrong_shape(x, u):
        return np.zeros((x.shape[0], 3 if x.shape[0] > 1 else 2))

    with pytest.raises(i2c.NumericalError, match=r"dynamics factor: function returned shape \[6, 3\]") as caught:
        forward(python_pendulum_graph(0, wrong_shape), i2c.Cubature())
    assert caught.value.time_step == 0

    calls = {"n": 0}

    def interrupted(x, u):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return pendulum.dynamics(x, u)

    with pytest.raises(KeyboardInterrupt):
        forward(python_pendulum_graph(0, interrupted), i2c.Cubature())
    # the block is left clean: the next sweep of the same thread works and equals the stepped one
    graph = python_pendulum_graph(1)
    np.testing.assert_allclose(forward(graph, i2c.Cubature()).filtered_mean,
                               _evaluate(_forward_steps(graph, i2c.Cubature(), True)).filtered_mean,
                               rtol=0, atol=ROUND_OFF)


def test_an_interrupt_at_any_point_of_a_called_back_sweep_comes_out_as_keyboard_interrupt():
    """A signal handler's exception can arrive at any bytecode of the Python call-back frame: it must come
    out of the compiled call as that exception (or the sweep finishes and is right), never crash the
    process or be lost into wrong numbers."""
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    def f(x, u):  # plain numpy (a numba function called from Python has its own interrupt handling)
        acc = 1.5 * 9.81 * np.sin(x[:, 0]) - 0.05 * x[:, 1] + 3.0 * np.clip(u[:, 0], -2.0, 2.0)
        v = x[:, 1] + 0.05 * acc
        return np.stack([x[:, 0] + 0.05 * v, v], axis=1)

    def h(x, u):
        return np.stack([np.sin(x[:, 0]), np.cos(x[:, 0]), x[:, 1], u[:, 0]], axis=1)

    task = pendulum.make(horizon=400)
    slow = python_pendulum_graph(0)  # a horizon-30 graph; a longer one below
    dyn = i2c.FunctionDynamics(f, 2, 1, noise_cov=task.dynamics.noise_cov)
    c = task.cost
    cost = i2c.QuadraticCost(c.target, c.weight, h=h, terminal_target=c.terminal_target,
                             terminal_weight=c.terminal_weight, terminal_h=lambda x: h(x, np.zeros((len(x), 1)))[:, :3])
    long_task = i2c.Task(dyn, cost, task.x0, task.horizon, action_limits=task.action_limits)
    graph = ControlGraph.from_task(long_task, i2c.I2C(long_task).prior, alpha=0.5)
    reference = forward(graph, i2c.Cubature()).filtered_mean
    previous = signal.signal(signal.SIGALRM, interrupt)
    outcomes = set()
    try:
        for delay in np.linspace(1e-4, 4e-3, 25):
            try:  # the outer handler: the alarm may also land after the sweep, before it is disarmed
                signal.setitimer(signal.ITIMER_REAL, delay)
                try:
                    result = forward(graph, i2c.Cubature()).filtered_mean
                    outcomes.add("finished")
                    np.testing.assert_array_equal(result, reference)
                finally:
                    signal.setitimer(signal.ITIMER_REAL, 0)
            except KeyboardInterrupt:
                outcomes.add("interrupted")
    finally:
        signal.signal(signal.SIGALRM, previous)
    assert "interrupted" in outcomes
    assert forward(slow, i2c.Cubature()).filtered_mean.shape == (30, 3)  # the block is left clean


def test_a_numba_model_of_the_wrong_shape_is_reported_not_read_past():
    import numba as nb

    @nb.njit(cache=False)
    def one_row(x, u):  # passes the Task's probe (a batch of one), wrong for the sweep's points
        return x[:1].copy()

    graph = random_pendulum_graph(0)
    object.__setattr__(graph.dynamics, "compiled", kernels.as_stage_function(one_row))
    with pytest.raises(i2c.NumericalError, match="dynamics factor: function returned an array of the wrong shape") \
            as caught:
        forward(graph, i2c.Cubature())
    assert caught.value.time_step == 0
    task = pendulum.make(horizon=20)
    dyn = i2c.FunctionDynamics(one_row, 2, 1, noise_cov=task.dynamics.noise_cov)
    task = i2c.Task(dyn, task.cost, task.x0, task.horizon, action_limits=task.action_limits)
    with pytest.raises(ValueError, match="dynamics f\\(x, u\\) returned an array of the wrong shape at time step 0"):
        affine_rollouts(task, np.zeros((20, 1)), np.zeros((20, 1, 2)), alphas=np.ones(3))


def test_affine_rollouts_check_the_controller_against_the_task():
    task = pendulum.make(horizon=20)
    with pytest.raises(ValueError, match=r"K must have shape \[20, 1, 2\]"):
        affine_rollouts(task, np.zeros((20, 1)), np.zeros((12, 1, 2)))
    with pytest.raises(ValueError, match="horizon"):
        i2c.converge.rollout_cost(task, i2c.LinearGaussianPolicy.open_loop(np.zeros(1), np.eye(1), 12, 2))


def pendulum_task(python: bool, f=None):
    """The pendulum (T = 30) with its numba model functions, or (python) plain Python callables around them."""
    task = pendulum.make(horizon=30)
    if not python:
        return task
    dyn = i2c.FunctionDynamics(f or (lambda x, u: pendulum.dynamics(x, u)), 2, 1, noise_cov=task.dynamics.noise_cov)
    c = task.cost
    cost = i2c.QuadraticCost(c.target, c.weight, h=lambda x, u: pendulum.features(x, u),
                             terminal_target=c.terminal_target, terminal_weight=c.terminal_weight,
                             terminal_h=lambda x: pendulum.terminal_features(x))
    return i2c.Task(dyn, cost, task.x0, task.horizon, action_limits=task.action_limits)


@pytest.mark.parametrize("python", [False, True])
def test_a_rollout_riding_along_the_compiled_sweep_equals_the_rollout_on_its_own(python):
    task = pendulum_task(python)
    rng = np.random.default_rng(3)
    graph = ControlGraph.from_task(task, i2c.I2C(task).prior, alpha=0.7)
    K, k = 3.0 * rng.standard_normal((30, 1, 2)), 2.0 * rng.standard_normal((30, 1))  # beyond the limits at times
    riding = forward(graph, i2c.Cubature(), rollout=(task.x0.mean, K, k))
    alone = forward(graph, i2c.Cubature())
    assert alone.rollout is None
    for name in ("filtered_mean", "filtered_cov", "predicted_mean", "predicted_cov", "terminal_mean",
                 "terminal_cov", "cross", "log_likelihood"):  # the sweep itself is unchanged, bit for bit
        np.testing.assert_array_equal(getattr(riding, name), getattr(alone, name))
    x, u, cost = affine_rollouts(task, k, K)
    assert np.abs(u).max() > pendulum.U_MAX  # the commanded actions were clipped on their way into f
    np.testing.assert_allclose(riding.rollout[0], x[0], rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(riding.rollout[1], u[0], rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(summed_costs(task, *(a[None] for a in riding.rollout)), cost, rtol=ROUND_OFF)
    np.testing.assert_allclose(cost, task.trajectory_cost(x[0], u[0]).sum(), rtol=ROUND_OFF)


def test_a_rollout_that_overflows_leaves_the_sweep_alone():
    task = pendulum_task(True)
    graph = ControlGraph.from_task(task, i2c.I2C(task).prior, alpha=0.7)
    K = np.zeros((30, 1, 2))
    with np.errstate(over="ignore", invalid="ignore"):  # from x_0 = 1e308 the rollout overflows within steps
        riding = forward(graph, i2c.Cubature(), rollout=(np.full(2, 1e308), K, np.zeros((30, 1))))
    np.testing.assert_array_equal(riding.filtered_cov, forward(graph, i2c.Cubature()).filtered_cov)
    finite = np.isfinite(riding.rollout[0]).all(axis=1)
    first = int(np.argmin(finite))
    assert 0 < first < 30 and np.isnan(riding.rollout[0][first + 1:]).all()  # no rows after the overflow
    with pytest.raises(ValueError, match=r"rollout must be \(x0 \[2\], K \[30, 1, 2\]"):
        forward(graph, i2c.Cubature(), rollout=(task.x0.mean, K[:3], np.zeros((30, 1))))


def _batch_graphs(task, seeds):
    """Graphs of one task that differ in the control prior and alpha (a multi-start's round)."""
    base = ControlGraph.from_task(task, i2c.I2C(task).prior, alpha=0.5)
    graphs = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        T = task.horizon
        prior = i2c.LinearGaussianPolicy(0.3 * rng.standard_normal((T, 1, 2)), rng.standard_normal((T, 1)),
                                         np.broadcast_to((0.2 + rng.random()) * np.eye(1), (T, 1, 1)))
        graphs.append(base.with_prior(prior, 0.5 + rng.random()))
    return graphs


@pytest.mark.parametrize("python", [False, True])
def test_graphs_swept_side_by_side_equal_their_own_sweeps(python):
    """B graphs in one compiled sweep (one call of f per step on all their points) give each graph's own
    sweep, with each graph's rollout riding along."""
    task = pendulum_task(python)
    graphs = _batch_graphs(task, [0, 1, 2])
    rng = np.random.default_rng(9)
    rollouts = [(task.x0.mean, rng.standard_normal((30, 1, 2)), rng.standard_normal((30, 1))) for _ in graphs]
    together = forward_batch(graphs, i2c.Cubature(), rollouts)
    for graph, rollout, fwd in zip(graphs, rollouts, together):
        alone = forward(graph, i2c.Cubature(), rollout=rollout)
        for name in ("filtered_mean", "filtered_cov", "predicted_cov", "terminal_cov", "log_likelihood"):
            np.testing.assert_allclose(getattr(fwd, name), getattr(alone, name), rtol=0, atol=ROUND_OFF)
        np.testing.assert_allclose(fwd.rollout[0], alone.rollout[0], rtol=0, atol=ROUND_OFF)


def test_a_start_that_fails_mid_sweep_drops_out_and_the_others_rows_stay_theirs():
    """The first of three starts overflows at a later step (its rows come back NaN): the starts after it,
    whose rows in the stacked calls shift when it drops out, still equal their own sweeps and rollouts."""
    base = pendulum.make(horizon=30)

    def f(x, u):  # a double integrator whose velocity above 3 is not defined
        y = np.stack([x[:, 0] + 0.05 * x[:, 1], x[:, 1] + 0.05 * u[:, 0]], axis=1)
        y[np.abs(y[:, 1]) > 3.0] = np.nan
        return y

    task = i2c.Task(i2c.FunctionDynamics(f, 2, 1, noise_cov=base.dynamics.noise_cov), base.cost, base.x0, 30)
    graphs = _batch_graphs(task, [0, 1, 2])
    pushed = graphs[0].control.policy
    graphs[0] = graphs[0].with_prior(i2c.LinearGaussianPolicy(pushed.K * 0, pushed.k * 0 + 10.0, pushed.cov),
                                     graphs[0].alpha)
    rng = np.random.default_rng(4)
    rollouts = [(task.x0.mean, 0.1 * rng.standard_normal((30, 1, 2)), 0.1 * rng.standard_normal((30, 1)))
                for _ in graphs]
    failed, *fine = forward_batch(graphs, i2c.Cubature(), rollouts)
    assert isinstance(failed, i2c.NumericalError) and 3 <= failed.time_step < 30
    for graph, rollout, fwd in zip(graphs[1:], rollouts[1:], fine):
        alone = forward(graph, i2c.Cubature(), rollout=rollout)
        np.testing.assert_array_equal(fwd.filtered_cov, alone.filtered_cov)
        np.testing.assert_array_equal(fwd.rollout[0], alone.rollout[0])


def test_a_start_that_fails_drops_out_of_the_batch_and_a_raising_call_is_retried_alone():
    base = pendulum.make(horizon=30)

    def task_with(f):
        dyn = i2c.FunctionDynamics(f, 2, 1, noise_cov=base.dynamics.noise_cov)
        return i2c.Task(dyn, base.cost, base.x0, base.horizon)  # no action limits: f sees the prior's actions

    def nan_for_large_u(x, u):
        y = pendulum.dynamics(x, np.clip(u, -2.0, 2.0))
        y[np.abs(u[:, 0]) > 100.0] = np.nan
        return y

    def raises_for_large_u(x, u):
        if np.abs(u).max() > 100.0:
            raise ArithmeticError("u out of range")
        return pendulum.dynamics(x, np.clip(u, -2.0, 2.0))

    for f, failure in ((nan_for_large_u, i2c.NumericalError), (raises_for_large_u, ArithmeticError)):
        graphs = _batch_graphs(task_with(f), [0, 1])
        huge = graphs[1].control.policy
        graphs[1] = graphs[1].with_prior(i2c.LinearGaussianPolicy(huge.K, huge.k + 1e3, huge.cov), graphs[1].alpha)
        fine, failed = forward_batch(graphs, i2c.Cubature())
        assert isinstance(failed, failure)
        np.testing.assert_array_equal(fine.filtered_cov, forward(graphs[0], i2c.Cubature()).filtered_cov)


@pytest.mark.parametrize("n", [kernels.BLAS_POINTS - 1, kernels.BLAS_POINTS])
def test_point_kernels_on_either_side_of_the_blas_size_equal_numpy(n):
    """Below BLAS_POINTS the point products are loops, from it on BLAS: both equal the plain formulas."""
    rng = np.random.default_rng(n)
    d, dy = 5, 4
    A = rng.standard_normal((d, d))
    L = np.linalg.cholesky(A @ A.T + np.eye(d))
    m, xi = rng.standard_normal(d), rng.standard_normal((n, d))
    w = rng.random(n)
    w /= w.sum()
    X = np.empty((n, d))
    kernels.points_into(m, L, xi, X, True)
    np.testing.assert_allclose(X, m + xi @ L.T, rtol=0, atol=ROUND_OFF)
    Z, E = rng.standard_normal((n, 6)), rng.standard_normal((dy, 6))
    Y = np.empty((n, dy))
    kernels.times_transpose_into(Z, 0, E, Y)
    np.testing.assert_allclose(Y, Z @ E.T, rtol=0, atol=ROUND_OFF)
    mu, S, C, finite = kernels.weighted_moments(L, xi, Y, w, w)
    e = Y - w @ Y
    np.testing.assert_allclose(mu, w @ Y, rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(S, (w[:, None] * e).T @ e, rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(C, (w[:, None] * (X - m)).T @ e, rtol=0, atol=ROUND_OFF)
    assert finite and np.array_equal(S, S.T)
    E = i2c.gaussian.whitener(np.diag(rng.uniform(0.5, 2.0, 6))).E  # sparse: one nonzero per row
    Y6 = np.empty((n, 6))
    kernels.times_transpose_into(Z, 0, E, Y6)
    np.testing.assert_allclose(Y6, Z @ E.T, rtol=0, atol=ROUND_OFF)
    E[0, np.flatnonzero(E[0] == 0.0)[0]] = 0.4  # two nonzeros in a row, none in another
    E[1] = 0.0
    kernels.times_transpose_into(Z, 0, E, Y6)
    np.testing.assert_allclose(Y6, Z @ E.T, rtol=0, atol=ROUND_OFF)
    Y[n // 2, 1] = np.nan
    assert not kernels.weighted_moments(L, xi, Y, w, w)[3]
    Y[n // 2, 1] = np.inf  # a non-finite image of a point of weight zero is still found
    w[n // 2] = 0.0
    assert not kernels.weighted_moments(L, xi, Y, w, w)[3]


@pytest.mark.parametrize("backend", ["cubature", "unscented"])
def test_a_numpy_costs_expected_costs_equal_the_plain_formula_for_one_graph_and_for_several(backend):
    """CostFactor.expected_cost of a numpy h (compiled points and moments around one call of h): equal to
    E||y* - E h||^2 summed over the rule's points in numpy, for one graph's marginals and for B graphs'
    stacked ([B, T, ...]: one call of h); a marginal that is not positive definite takes eigen-roots; a
    non-finite feature names its step."""
    rng = np.random.default_rng(3)
    T, dx, du = 7, 2, 1
    d = dx + du
    weight = np.diag(rng.uniform(0.5, 2.0, 4))
    weight[0, 1] = weight[1, 0] = 0.3  # a dense whitener

    def features(x, u):
        return np.stack([np.sin(x[:, 0]), np.cos(x[:, 0]) * x[:, 1], x[:, 1], u[:, 0]], axis=1)

    cost = i2c.QuadraticCost(rng.standard_normal(4), weight, h=features)
    family = CostFactor.stage(cost, T, dx, du)
    inference = i2c.inference.resolve(backend)
    xi, w_m, w_c = inference.rule(d)
    E, target = family.measurement.E, family.measurement.target

    def plain(mean, cov):
        out = []
        for t, (m, P) in enumerate(zip(mean, cov)):
            X = m + xi @ np.linalg.cholesky(P).T
            Y = family.h(X) @ E[t].T
            mu = w_m @ Y
            out.append((target[t] - mu) @ (target[t] - mu) + w_c @ np.sum((Y - mu) ** 2, axis=1))
        return np.array(out)

    calls = []
    h = family.h
    family = dataclasses.replace(family, h=lambda v: calls.append(v.shape[0]) or h(v))
    A = rng.standard_normal((3, T, d, d))
    mean, cov = rng.standard_normal((3, T, d)), A @ np.swapaxes(A, 2, 3) + 0.1 * np.eye(d)
    one = family.expected_cost(mean[0], cov[0], inference)
    np.testing.assert_allclose(one, plain(mean[0], cov[0]), rtol=ROUND_OFF, atol=0)
    calls.clear()
    stacked = family.expected_cost(mean, cov, inference)
    assert calls == [3 * T * xi.shape[0]]
    for b in range(3):
        np.testing.assert_allclose(stacked[b], plain(mean[b], cov[b]), rtol=ROUND_OFF, atol=0)
    flat = cov[0].copy()
    flat[2] = np.outer(mean[0, 2], mean[0, 2])  # rank one: no Cholesky factor, an eigen-root
    v, U = np.linalg.eigh(flat[2])
    root = U * np.sqrt(np.clip(v, 0.0, None))
    semi = family.expected_cost(mean[0], flat, inference)
    X = mean[0, 2] + xi @ root.T
    Y = h(X) @ E[2].T
    mu = w_m @ Y
    np.testing.assert_allclose(semi[2], (target[2] - mu) @ (target[2] - mu) + w_c @ np.sum((Y - mu) ** 2, axis=1),
                               rtol=1e-10)
    np.testing.assert_allclose(np.delete(semi, 2), np.delete(one, 2), rtol=ROUND_OFF, atol=0)
    bad = dataclasses.replace(family, h=lambda v: np.where(np.arange(len(v))[:, None] >= 4 * xi.shape[0], np.nan,
                                                           h(v)))
    with pytest.raises(i2c.NumericalError, match="cost factor: function returned non-finite values at the "
                                                 "smoothed belief") as error:
        bad.expected_cost(mean[0], cov[0], inference)
    assert error.value.time_step == 4
    with pytest.raises(i2c.NumericalError) as error:  # the eigen-root path says the same
        bad.expected_cost(mean[0], flat, inference)
    assert error.value.time_step == 4 and "cost factor" in str(error.value)
    some_flat = cov.copy()
    some_flat[1] = flat  # one graph's marginal is not positive definite: each graph on its own
    mixed = family.expected_cost(mean, some_flat, inference)
    for b in range(3):
        np.testing.assert_array_equal(mixed[b], family.expected_cost(mean[b], some_flat[b], inference))
    for wrong in ((mean[0, :-1], cov[0, :-1]), (mean[0], cov[0, :-1]), (mean[0], cov[0, :, :2])):
        with pytest.raises(ValueError, match="expected costs need marginals"):
            family.expected_cost(*wrong, inference)
    terminal = CostFactor.terminal(i2c.QuadraticCost(np.zeros(4), np.eye(4), h=features, terminal_target=np.zeros(2),
                                                     terminal_weight=np.eye(2), terminal_h=lambda x: x * np.nan),
                                   T, dx)
    with pytest.raises(i2c.NumericalError, match="terminal cost factor") as error:
        terminal.expected_cost(mean[0, :1, :dx], cov[0, :1, :dx, :dx], inference)
    assert error.value.time_step == T


def test_cost_rows_of_a_sparse_whitener_are_the_dense_product_bit_for_bit():
    """times_transpose_into applies a sparse E (a diagonal weight's whitener: one nonzero per row) entry by
    entry: bit for bit the dense product's sums (here summed in Python in the dense order), and with a
    non-finite feature the dense product's NaN spreading (inf x 0) even through E's zero entries."""
    rng = np.random.default_rng(7)
    n, k = 14, 9
    Z = rng.standard_normal((n + 3, k))
    E = i2c.gaussian.whitener(np.diag(rng.uniform(0.1, 2.0, k))).E
    E[2, np.flatnonzero(E[2] == 0.0)[0]] = 0.3  # two nonzeros in a row
    assert np.count_nonzero(E) <= E.size // 2

    def dense(first):
        out = np.empty((n, k))
        for i in range(n):
            for p in range(k):
                acc = 0.0
                for q in range(k):
                    acc += float(Z[first + i, q]) * float(E[p, q])
                out[i, p] = acc
        return out

    for first in (0, 3):
        Y = np.empty((n, k))
        kernels.times_transpose_into(Z, first, E, Y)
        assert np.array_equal(Y, dense(first))
    Z[4, 0] = np.inf
    kernels.times_transpose_into(Z, 0, E, Y)
    assert np.array_equal(Y, dense(0), equal_nan=True)
    assert np.isnan(Y[4]).sum() == k - np.count_nonzero(E[:, 0]) and np.isfinite(np.delete(Y, 4, axis=0)).all()


@pytest.mark.parametrize("backend", [i2c.Cubature(), i2c.Unscented(), i2c.GaussHermite(degree=3)])
def test_sparse_unit_points_give_the_dense_formulas(backend):
    """The point kernels skip the unit points' zero coordinates (a cubature point has one non-zero): the
    points, the moments and the statistical linearisation from root coordinates (H = G^T L^-1, Omega = S -
    G^T G) equal the dense formulas (H = C^T P^-1, Omega = S - H C) for sparse and dense rules alike."""
    rng = np.random.default_rng(3)
    d, dy = 5, 4
    A = rng.standard_normal((d, d))
    P = A @ A.T + 0.1 * np.eye(d)
    L = np.linalg.cholesky(P)
    m = rng.standard_normal(d)
    xi, w_m, w_c = kernels.contiguous(*backend.rule(d))
    X = np.empty(xi.shape)
    kernels.points_into(m, L, xi, X, True)
    np.testing.assert_allclose(X, m + xi @ L.T, rtol=0, atol=ROUND_OFF)
    Y = np.ascontiguousarray(np.sin(X[:, :dy]) + X[:, 1:dy + 1] ** 2)
    mu_ref = w_m @ Y
    e = Y - mu_ref
    C_ref = (w_c[:, None] * (X - m)).T @ e
    S_ref = (w_c[:, None] * e).T @ e
    mu, S, G = np.empty(dy), np.empty((dy, dy)), np.empty((d, dy))
    assert kernels.weighted_moments_into(xi, Y, 0, w_m, w_c, mu, S, G, np.empty(dy))
    np.testing.assert_allclose(L @ G, C_ref, rtol=0, atol=ROUND_OFF)
    H, b, Omega = np.empty((dy, d)), np.empty(dy), np.empty((dy, dy))
    kernels.linear_form_into(L, m, mu, S, G, H, b, Omega)
    H_ref = np.linalg.solve(P, C_ref).T
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(b, mu_ref - H_ref @ m, rtol=0, atol=1e-11)
    np.testing.assert_allclose(Omega, S_ref - H_ref @ C_ref, rtol=0, atol=1e-11)
    assert np.array_equal(Omega, Omega.T)


@pytest.mark.parametrize("python", [False, True])
def test_a_belief_the_compiled_sweep_cannot_factor_is_handed_to_the_python_stepped_sweep(python):
    """A prior gain of 1e300 makes the first belief over [x; u] non-finite: the compiled sweep's Cholesky
    fails and the Python-stepped sweep (eigen-roots) takes over, for numba and numpy models alike, and names
    the cause (the cost's features are non-finite at the points), as it did before the compiled sweep."""
    task = pendulum_task(python)
    prior = i2c.LinearGaussianPolicy(np.full((30, 1, 2), 1e300), np.zeros((30, 1)),
                                     np.broadcast_to(0.3 * np.eye(1), (30, 1, 1)))
    graph = ControlGraph.from_task(task, prior, alpha=0.8)
    with pytest.raises(i2c.NumericalError, match=r"cost factor: function returned non-finite values") as caught:
        forward(graph, i2c.Cubature())
    assert caught.value.time_step == 0
    with pytest.raises(i2c.NumericalError, match=r"cost factor: function returned non-finite values"):
        _evaluate(_forward_steps(graph, i2c.Cubature(), True))


@nb.njit(cache=True)
def _raises_for_large_u(x, u):
    if np.abs(u).max() > 100.0:
        raise ValueError("u out of range")
    return pendulum.dynamics(x, u)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # numba reports what it swallowed
def test_a_numba_model_that_raises_for_one_start_fails_that_start_only():
    """A numba function that raises inside the stacked call cannot say for which rows: the batch is swept
    again graph by graph, so only the start whose points raised fails."""
    base = pendulum.make(horizon=30)
    task = i2c.Task(i2c.FunctionDynamics(_raises_for_large_u, 2, 1, noise_cov=base.dynamics.noise_cov), base.cost,
                    base.x0, 30)
    graphs = _batch_graphs(task, [0, 1, 2])
    huge = graphs[2].control.policy
    graphs[2] = graphs[2].with_prior(i2c.LinearGaussianPolicy(huge.K, huge.k + 1e3, huge.cov), graphs[2].alpha)
    *fine, failed = forward_batch(graphs, i2c.Cubature())
    assert isinstance(failed, i2c.NumericalError) and "wrong shape (or raised inside numba)" in str(failed)
    for graph, fwd in zip(graphs, fine):
        np.testing.assert_array_equal(fwd.filtered_cov, forward(graph, i2c.Cubature()).filtered_cov)


def test_a_model_function_of_the_wrong_signature_is_refused_before_the_compiled_call():
    """The compiled kernels receive a model function as its address and cannot check its signature: the
    wrappers do (a stage f(x, u) called as h(x) would read garbage)."""
    stage = kernels.as_stage_function(poles.chain_features)
    rng = np.random.default_rng(0)
    mean, cov = rng.standard_normal((2, 2)), np.stack([np.eye(2)] * 2)
    xi, w_m, w_c = (np.ascontiguousarray(a) for a in i2c.Cubature().rule(2))
    E, target = np.ones((2, 1, 3)), np.zeros((2, 1))
    with pytest.raises(TypeError, match=r"expected a compiled h\(x\)"):
        kernels.expected_costs(stage, True, 2, E, target, mean, cov, xi, w_m, w_c)
    with pytest.raises(TypeError, match=r"expected a compiled f\(x, u\)"):
        kernels.expected_costs(poles.chain_features, False, 1, E, target, mean, cov, xi, w_m, w_c)


def _posterior_fields(post):
    return (post.mean, post.cov, post.terminal.mean, post.terminal.cov, post.expected_cost, post.controller.K,
            post.controller.k, post.controller.cov)


@pytest.mark.parametrize("python", [False, True])
def test_the_backward_pass_in_the_compiled_sweep_equals_the_information_smoother_bit_for_bit(python):
    """The E-step's backward pass and expected costs, run in the sweep's compiled call (``fwd._smoothed``),
    are the information smoother's and the posterior's own (the same kernels on the same arrays), alone and
    for B starts side by side; with a Python h the expected costs are left to the posterior's batched path."""
    from i2c_fg.estep import Forward, _posterior, estep_batch, information_smoother

    task = pendulum_task(python)
    graphs = _batch_graphs(task, [0, 1, 2])
    for graph, (post, fwd) in zip(graphs, [*estep_batch(graphs, i2c.Cubature())[:2], estep(graphs[2], i2c.Cubature())]):
        assert fwd._smoothed is not None and isinstance(fwd, Forward) and len(fwd) == 12  # fused
        assert len(fwd._smoothed[-1]) == (0 if python else 2)  # the cost families whose expected costs are in
        generic = _posterior(graph, i2c.Cubature(), information_smoother(graph, fwd.linearization), fwd.log_likelihood)
        for ours, theirs in zip(_posterior_fields(post), _posterior_fields(generic)):
            np.testing.assert_array_equal(ours, theirs)
        assert post.log_likelihood == generic.log_likelihood and post.cost_rank == generic.cost_rank
    assert not hasattr(forward(graphs[0], i2c.Cubature()), "_smoothed")  # the public forward sweep runs none


def test_a_backward_pass_the_compiled_sweep_cannot_finish_is_left_to_the_smoother_which_says_why():
    """x_0's whitened prior broken (NaN): the sweep's backward pass gives non-finite marginals, gives up,
    and the information smoother runs and raises its own error."""
    from i2c_fg.estep import information_smoother

    graph = _batch_graphs(pendulum_task(False), [0])[0]
    W0, w0 = graph.initial.whitened
    graph.initial.__dict__["whitened"] = (np.full_like(W0, np.nan), w0)  # its cached property, broken
    with pytest.raises(i2c.NumericalError, match="non-finite values in the smoothed") as fused:
        estep(graph, i2c.Cubature())
    with pytest.raises(i2c.NumericalError) as generic:
        information_smoother(graph, forward(graph, i2c.Cubature()).linearization)
    assert str(fused.value) == str(generic.value)


def test_the_sweeps_finiteness_check_names_the_first_row():
    """The compiled sweep's check of its messages (status 10-12, the Python sweep's check before it hands
    them on): the first row with a non-finite entry, a row whose sum overflows is finite."""
    a = np.zeros((5, 3))
    assert kernels._first_nonfinite(a) == -1
    a[1] = [1e308, 1e308, 1e308]  # its sum overflows; every entry is finite
    assert kernels._first_nonfinite(a) == -1
    a[3, 2], a[4, 0] = np.nan, np.inf
    assert kernels._first_nonfinite(a) == 3


def test_the_compiled_plan_is_formed_once_per_graph_and_backend():
    """EM's graphs (with_prior) find the plan their first graph formed; another backend forms its own."""
    graph = _batch_graphs(pendulum_task(False), [0])[0]
    cubature, unscented = i2c.Cubature(), i2c.Unscented()
    plan = _compiled_plan(graph, cubature)
    following = graph.with_prior(graph.control.policy, 2.0)
    assert _compiled_plan(following, cubature) is plan
    assert _compiled_plan(following, unscented) is not plan and _compiled_plan(following, cubature) is not None
