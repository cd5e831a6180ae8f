"""The nonlinear i2c factor graph on GTSAM against independent references.

- ``graph.error`` is -log of the i2c joint density up to a constant: differences of the error at
  random Values equal differences of a numpy/scipy evaluation of the density written here.
- Every CustomFactor's whitened Jacobian equals central differences of its whitened error.
- Levenberg-Marquardt on the linear task returns the exact posterior mean (MAP = mean for a
  Gaussian), against the E-step and against a dense solve of the joint precision written here
  (deterministic dynamics as equality constraints of a KKT system).

Measured (linear task, T = 60, x_0 cov 1e-12 I, prior N(0, 100), alpha = 1, LM defaults and a
backwards-in-time ordering): max |LM - dense| over all x_t, u_t = 8.5e-10 with deterministic
(Constrained) dynamics, with process noise 1e-2 I, and with noise singular along one rotated
direction; the E-step agrees with the dense solve to 1.3e-12. A tiny isotropic sigma instead of
Constrained gives 1.3e-1 (sigma 1e-3) and 1.3e-3 (1e-4), the ~sigma^2 error of a relaxed problem,
and from sigma 1e-5 down GTSAM's elimination reports an indeterminate system. With GTSAM's default
COLAMD ordering the deterministic case reaches only 2.3e-8 (at u_0, |u_0| = 73). The 8.5e-10 left
with the time ordering is LM's initial damping (lambda 1e-5): LM stops once the error stops
decreasing in float64 (lambdaInitial 1e-9 gives 1e-12).
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import U, X
from scipy.stats import multivariate_normal

import i2c_fg as i2c
from i2c_fg.estep import estep
from i2c_fg.factors import DynamicsFactor
from i2c_fg.graph import ControlGraph
from i2c_fg.nonlinear_graph import nonlinear_factor_graph
from i2c_fg.tasks import pendulum

#: Differences of the error against the density: only round-off of sums of ~1e4-sized terms.
ERROR_RTOL = 1e-9
#: Factor Jacobians against central differences (step 1e-6 here, 1e-5 inside the library).
JACOBIAN_RTOL = 1e-6
#: LM's optimum against the exact posterior mean; measured 8.5e-10 on |mean| up to 73 (module docstring).
MAP_ATOL = 1e-8
#: The E-step against the dense solve (two exact solvers, round-off only).
EXACT_ATOL = 1e-10


# --- independent references -------------------------------------------------------------------------


def neg_log_joint(task: i2c.Task, prior: i2c.LinearGaussianPolicy, alpha: float, states: np.ndarray,
                  actions: np.ndarray, dynamics: bool = True) -> float:
    """-log p(x_0) - sum log p(u|x) - sum log p(x'|x,u) - sum log p(z*|tau, alpha), up to a constant.

    The cost likelihood is N(z*; h, (alpha Theta)^-1), whose log is -alpha C / 2 + const (also for a
    semi-definite Theta); dynamics=False leaves out the transition densities (deterministic dynamics).
    """
    T = task.horizon
    total = -multivariate_normal.logpdf(states[0], task.x0.mean, task.x0.cov)
    z, Theta = task.cost.targets(T)
    noise = task.dynamics.noise(T)
    for t in range(T):
        x, u = states[t], actions[t]
        total -= multivariate_normal.logpdf(u, prior.K[t] @ x + prior.k[t], prior.cov[t])
        if dynamics:
            mean_next = task.transition(x[None], u[None], t)[0]
            total -= multivariate_normal.logpdf(states[t + 1], mean_next, noise[t])
        h = np.concatenate([x, u]) if task.cost.h is None else task.cost.h(x[None], u[None])[0]
        e = z[t] - h
        total += 0.5 * alpha * e @ Theta[t] @ e
    if task.cost.has_terminal:
        xT = states[T]
        h = xT if task.cost.terminal_h is None else task.cost.terminal_h(xT[None])[0]
        e = task.cost.terminal_target - h
        total += 0.5 * alpha * e @ task.cost.terminal_weight @ e
    return float(total)


def dense_map(task: i2c.Task, prior: i2c.LinearGaussianPolicy, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean of v = [x_0, u_0, x_1, ..., x_T] for an affine task, by one dense solve.

    Every Gaussian factor ||J v - e||^2_W adds J^T W J to the joint precision and J^T W e to the
    information vector; the directions V_0 of a singular Sigma_eta (all of them when deterministic)
    are the constraints V_0^T (J v - e) = 0 of a KKT system instead. Returns tau means [T, dx+du] and x_T [dx].
    """
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    d = dx + du
    n = T * d + dx
    x_at = lambda t: slice(t * d, t * d + dx)
    u_at = lambda t: slice(t * d + dx, (t + 1) * d)
    Lam, eta, constraints, values = np.zeros((n, n)), np.zeros(n), [], []

    def rows(blocks: list[tuple[slice, np.ndarray]], m: int) -> np.ndarray:
        J = np.zeros((m, n))
        for where, A in blocks:
            J[:, where] += A
        return J

    def add(blocks, e, W):
        J = rows(blocks, e.shape[0])
        Lam[:] += J.T @ W @ J
        eta[:] += J.T @ W @ e

    add([(x_at(0), np.eye(dx))], task.x0.mean, np.linalg.inv(task.x0.cov))
    z, Theta = task.cost.targets(T)
    F, c = task.dynamics.affine(T)
    noise = task.dynamics.noise(T)
    for t in range(T):
        add([(u_at(t), np.eye(du)), (x_at(t), -prior.K[t])], prior.k[t], np.linalg.inv(prior.cov[t]))
        add([(slice(t * d, (t + 1) * d), np.eye(d))], z[t], alpha * Theta[t])
        J = rows([(x_at(t + 1), np.eye(dx)), (x_at(t), -F[t][:, :dx]), (u_at(t), -F[t][:, dx:])], dx)
        lam, V = np.linalg.eigh(noise[t])
        zero = lam <= 1e-14 * max(1.0, lam[-1])  # exactly known directions of x_{t+1} - F tau_t - c_t
        constraints.append(V[:, zero].T @ J)
        values.append(V[:, zero].T @ c[t])
        Lam[:] += J.T @ (V[:, ~zero] / lam[~zero]) @ V[:, ~zero].T @ J
        eta[:] += J.T @ (V[:, ~zero] / lam[~zero]) @ V[:, ~zero].T @ c[t]
    add([(x_at(T), np.eye(dx))], task.cost.terminal_target, alpha * task.cost.terminal_weight)
    C, b = np.vstack(constraints), np.concatenate(values)
    if C.shape[0]:
        kkt = np.block([[Lam, C.T], [C, np.zeros((C.shape[0], C.shape[0]))]])
        v = np.linalg.solve(kkt, np.concatenate([eta, b]))[:n]
    else:
        v = np.linalg.solve(Lam, eta)
    return v[: T * d].reshape(T, d), v[T * d:]


def pendulum_jacobian(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """d f / d[x; u] of the pendulum's semi-implicit Euler step for u inside the limits: [N, 2, 3]."""
    dt, a = pendulum.DT, 1.5 * pendulum.G / pendulum.LENGTH
    b, gain = pendulum.DAMPING, 3.0 / (pendulum.MASS * pendulum.LENGTH**2)
    N = x.shape[0]
    J = np.zeros((N, 2, 3))
    J[:, 1, 0] = dt * a * np.cos(x[:, 0])          # thetadot' = thetadot + dt (a sin th - b thetadot + gain u)
    J[:, 1, 1] = 1.0 - dt * b
    J[:, 1, 2] = dt * gain
    J[:, 0, 0] = 1.0 + dt * J[:, 1, 0]              # theta' = theta + dt thetadot'
    J[:, 0, 1] = dt * J[:, 1, 1]
    J[:, 0, 2] = dt * J[:, 1, 2]
    return J


# --- helpers ------------------------------------------------------------------------------------------


def open_loop(task: i2c.Task, mean: float, var: float, rng: np.random.Generator | None = None):
    T, du = task.horizon, task.dim_u
    mu = np.full((T, du), mean) if rng is None else mean + 0.3 * rng.standard_normal((T, du))
    return i2c.LinearGaussianPolicy.open_loop(mu, var * np.eye(du), T, task.dim_x)


def feedback(task: i2c.Task, rng: np.random.Generator) -> i2c.LinearGaussianPolicy:
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    cov = np.stack([np.eye(du) * (0.5 + rng.random()) for _ in range(T)])
    return i2c.LinearGaussianPolicy(0.1 * rng.standard_normal((T, du, dx)), rng.standard_normal((T, du)), cov)


def rollout(task: i2c.Task, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
    states = [x0]
    for t, u in enumerate(actions):
        states.append(task.transition(states[-1][None], u[None], t)[0])
    return np.stack(states)


def to_values(states: np.ndarray, actions: np.ndarray) -> gtsam.Values:
    values = gtsam.Values()
    for t, x in enumerate(states):
        values.insert(X(t), x)
    for t, u in enumerate(actions):
        values.insert(U(t), u)
    return values


def trajectory(values: gtsam.Values, T: int) -> tuple[np.ndarray, np.ndarray]:
    return (np.stack([np.concatenate([values.atVector(X(t)), values.atVector(U(t))]) for t in range(T)]),
            values.atVector(X(T)))


def near_rollout(task, rng, spread_x, spread_u, u_scale=1.0):
    """Random (states, actions): a rollout of random actions from a random x_0, then perturbed."""
    T = task.horizon
    actions = u_scale * rng.standard_normal((T, task.dim_u))
    x0 = task.x0.mean + 0.1 * rng.standard_normal(task.dim_x)
    states = rollout(task, x0, actions)
    return (states + spread_x * rng.standard_normal(states.shape),
            actions + spread_u * rng.standard_normal(actions.shape))


def time_ordering(T: int) -> gtsam.Ordering:
    """x_T, u_{T-1}, x_{T-1}, ..., u_0, x_0."""
    ordering = gtsam.Ordering()
    ordering.push_back(X(T))
    for t in reversed(range(T)):
        ordering.push_back(U(t))
        ordering.push_back(X(t))
    return ordering


def assert_error_is_neg_log_joint(task, prior, alpha, samples, dynamics=True, stochastic=True):
    graph, _ = nonlinear_factor_graph(task, prior, alpha, stochastic=stochastic)
    errors = np.array([graph.error(to_values(*s)) for s in samples])
    densities = np.array([neg_log_joint(task, prior, alpha, *s, dynamics=dynamics) for s in samples])
    np.testing.assert_allclose(errors[1:] - errors[0], densities[1:] - densities[0], rtol=ERROR_RTOL)
    assert np.ptp(errors) > 1.0  # the samples differ enough for the comparison to mean something


# --- graph.error is the negative log joint ---------------------------------------------------------------


def test_error_is_neg_log_joint_pendulum():
    task = i2c.tasks.make("pendulum", horizon=40)
    rng = np.random.default_rng(0)
    prior = feedback(task, rng)
    samples = [near_rollout(task, rng, 0.01, 0.3) for _ in range(5)]
    assert_error_is_neg_log_joint(task, prior, 0.37, samples)


def test_error_is_neg_log_joint_linear_with_noise_and_semidefinite_weight():
    task = i2c.tasks.make("linear", horizon=25, noise_cov=np.array([[0.02, 0.005], [0.005, 0.01]]), x0_cov=0.1)
    rng = np.random.default_rng(1)
    prior = feedback(task, rng)
    samples = [near_rollout(task, rng, 0.2, 0.5) for _ in range(5)]
    assert_error_is_neg_log_joint(task, prior, 1.7, samples)
    # a rank-2 weight (no cost on x_2, rotated): the cost factor keeps rank(Theta) rows
    V = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    Theta = V @ np.diag([4.0, 0.0, 1.5]) @ V.T
    semidefinite = dataclasses.replace(task, cost=i2c.QuadraticCost(
        task.cost.target, 0.5 * (Theta + Theta.T), terminal_target=task.cost.terminal_target,
        terminal_weight=np.diag([3.0, 0.0])))
    graph, _ = nonlinear_factor_graph(semidefinite, prior, 1.7)
    assert graph.at(3).dim() == 2 and graph.at(graph.size() - 1).dim() == 1
    assert_error_is_neg_log_joint(semidefinite, prior, 1.7, samples)


@pytest.mark.parametrize("name", ["linear", "pendulum"])
def test_error_on_deterministic_dynamics_is_the_rest_of_the_density(name):
    """Sigma_eta = 0 (deterministic, or stochastic=False): on trajectories that satisfy the dynamics the
    hard constraints add nothing, and the error is the density of the remaining factors."""
    task = i2c.tasks.make(name, horizon=30)
    rng = np.random.default_rng(2)
    prior = feedback(task, rng)
    samples = [near_rollout(task, rng, 0.0, 0.0) for _ in range(5)]
    assert_error_is_neg_log_joint(task, prior, 0.8, samples, dynamics=False, stochastic=False)


# --- Jacobians of every factor ---------------------------------------------------------------------------


def assert_jacobians_match(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> int:
    """Every CustomFactor's linearisation against central differences of its whitened error."""
    checked = 0
    for i in range(graph.size()):
        factor = graph.at(i)
        if not isinstance(factor, gtsam.CustomFactor):
            continue
        A, b = factor.linearize(values).jacobian()
        np.testing.assert_allclose(b, -factor.whitenedError(values), rtol=1e-12, atol=1e-12)
        numerical = []
        for key in factor.keys():
            v = values.atVector(key)
            columns = []
            for j in range(v.shape[0]):
                step = 1e-6 * max(1.0, abs(v[j]))
                shifted = []
                for sign in (1.0, -1.0):
                    perturbed = gtsam.Values(values)
                    w = v.copy()
                    w[j] += sign * step
                    perturbed.update(key, w)
                    shifted.append(factor.whitenedError(perturbed))
                columns.append((shifted[0] - shifted[1]) / (2.0 * step))
            numerical.append(np.stack(columns, axis=1))
        numerical = np.hstack(numerical)
        scale = np.max(np.abs(numerical))
        assert scale > 0
        assert np.max(np.abs(A - numerical)) <= JACOBIAN_RTOL * scale, f"factor {i}"
        checked += 1
    return checked


def with_model_jacobian(task: i2c.Task) -> i2c.Task:
    dyn = task.dynamics
    return dataclasses.replace(task, dynamics=i2c.FunctionDynamics(dyn.f, dyn.dim_x, dyn.dim_u, dyn.noise_cov,
                                                                   jacobian=pendulum_jacobian))


@pytest.mark.parametrize("name", ["pendulum", "pendulum with model jacobian", "cartpole", "linear"])
def test_custom_factor_jacobians(name):
    task = i2c.tasks.make(name.split()[0], horizon=8)
    if name.endswith("jacobian"):
        task = with_model_jacobian(task)
    rng = np.random.default_rng(3)
    prior = feedback(task, rng)
    graph, _ = nonlinear_factor_graph(task, prior, 0.5)
    for _ in range(2):  # actions within the limits (away from the kink of the clip)
        values = to_values(*near_rollout(task, rng, 0.05, 0.1, u_scale=0.5))
        n = assert_jacobians_match(graph, values)
    assert n == graph.size() - 1  # all but the built-in PriorFactorVector on X(0)
    # stochastic=False: the same factors with constrained dynamics
    assert assert_jacobians_match(nonlinear_factor_graph(task, prior, 0.5, stochastic=False)[0], values) == n


@pytest.mark.parametrize("kind", ["central differences", "model jacobian", "affine"])
def test_saturated_action_has_no_authority(kind):
    """Beyond a limit the applied action is the limit, so d f / d u = 0 there (chain rule through the clip)."""
    if kind == "affine":
        task = dataclasses.replace(i2c.tasks.make("linear", horizon=3),
                                   action_limits=(np.array([-1.0]), np.array([1.0])))
    else:
        task = i2c.tasks.make("pendulum", horizon=3)
        task = with_model_jacobian(task) if kind == "model jacobian" else task
    graph, values = nonlinear_factor_graph(task, open_loop(task, 0.0, 1.0), 1.0)
    limit = task.action_limits[1][0]
    dynamics = graph.at(2)
    for u, authority in ((0.5 * limit, True), (1.5 * limit, False), (-3.0 * limit, False)):
        values.update(U(0), np.array([u]))
        A, _ = dynamics.linearize(values).jacobian()
        Bu = A[:, task.dim_x: task.dim_x + 1]  # columns of U(0)
        assert (np.max(np.abs(Bu)) > 1e-3) == authority
    if kind == "model jacobian":  # inside the limits: the whitened model Jacobian itself
        values.update(U(0), np.array([0.3]))
        A, _ = dynamics.linearize(values).jacobian()
        L = np.linalg.cholesky(task.dynamics.noise(3)[0])
        F = pendulum_jacobian(values.atVector(X(0))[None], np.array([[0.3]]))[0]
        np.testing.assert_allclose(A[:, :3], -np.linalg.solve(L, F), rtol=1e-12)


# --- Levenberg-Marquardt finds the exact posterior mean on the linear task --------------------------------


_R = np.array([[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]])
NOISES = {"deterministic": None, "process noise": 1e-2 * np.eye(2),
          "singular noise": _R @ np.diag([1e-2, 0.0]) @ _R.T}  # exact along one rotated direction


@pytest.mark.parametrize("noise", NOISES.values(), ids=NOISES.keys())
def test_levenberg_marquardt_is_the_exact_posterior_mean(noise):
    task = i2c.tasks.make("linear", noise_cov=noise)
    T, alpha = task.horizon, 1.0
    prior = open_loop(task, 0.0, 100.0)
    graph, initial = nonlinear_factor_graph(task, prior, alpha)
    assert assert_jacobians_match(graph, initial) == 3 * T + 1
    params = gtsam.LevenbergMarquardtParams()
    params.setOrdering(time_ordering(T))
    mean, x_T = trajectory(gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize(), T)

    posterior, _ = estep(ControlGraph.from_task(task, prior, alpha))
    dense_mean, dense_x_T = dense_map(task, prior, alpha)
    np.testing.assert_allclose(posterior.mean, dense_mean, rtol=0, atol=EXACT_ATOL)  # the references agree
    assert np.max(np.abs(dense_mean)) > 10.0  # a trajectory far from the start values' scale
    for reference, reference_T in ((posterior.mean, posterior.terminal.mean), (dense_mean, dense_x_T)):
        np.testing.assert_allclose(mean, reference, rtol=0, atol=MAP_ATOL)
        np.testing.assert_allclose(x_T, reference_T, rtol=0, atol=MAP_ATOL)


# --- initial values -------------------------------------------------------------------------------------


def test_default_values_are_the_prior_mean_rollout_and_initial_is_used():
    task = i2c.tasks.make("pendulum", horizon=20)
    rng = np.random.default_rng(4)
    prior = feedback(task, rng)
    graph, values = nonlinear_factor_graph(task, prior, 1.0)
    states, actions = [task.x0.mean], []
    for t in range(task.horizon):
        actions.append(prior.K[t] @ states[-1] + prior.k[t])
        states.append(pendulum.dynamics(states[-1][None], np.clip(actions[-1], -2, 2)[None])[0])
    mean, x_T = trajectory(values, task.horizon)
    np.testing.assert_allclose(mean, np.hstack([states[:-1], actions]), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(x_T, states[-1], rtol=1e-14, atol=1e-14)
    # on the mean rollout every dynamics and control-prior residual is zero
    for t in range(task.horizon):
        assert np.max(np.abs(graph.at(1 + 3 * t).unwhitenedError(values))) < 1e-12
        assert np.max(np.abs(graph.at(2 + 3 * t).unwhitenedError(values))) < 1e-12
    given = near_rollout(task, rng, 0.1, 0.1)
    _, values = nonlinear_factor_graph(task, prior, 1.0, initial=given)
    mean, x_T = trajectory(values, task.horizon)
    np.testing.assert_array_equal(mean, np.hstack([given[0][:-1], given[1]]))
    np.testing.assert_array_equal(x_T, given[0][-1])


# --- bad input --------------------------------------------------------------------------------------------


def test_bad_input_names_the_argument():
    task = i2c.tasks.make("pendulum", horizon=10)
    good = open_loop(task, 0.0, 1.0)
    wrong = [
        i2c.LinearGaussianPolicy.open_loop(np.zeros(1), np.eye(1), 9, 2),    # horizon
        i2c.LinearGaussianPolicy.open_loop(np.zeros(1), np.eye(1), 10, 3),   # dim_x
        i2c.LinearGaussianPolicy.open_loop(np.zeros(2), np.eye(2), 10, 2),   # dim_u
    ]
    for prior in wrong:
        with pytest.raises(ValueError, match="prior must have horizon 10, dim_x 2, dim_u 1"):
            nonlinear_factor_graph(task, prior, 1.0)
    with pytest.raises(ValueError, match="prior must be an i2c_fg.LinearGaussianPolicy"):
        nonlinear_factor_graph(task, i2c.Gaussian(np.zeros(1), np.eye(1)), 1.0)
    for alpha in (0.0, -1.0, float("nan"), float("inf"), "1"):
        with pytest.raises(ValueError, match="alpha must be a finite number > 0"):
            nonlinear_factor_graph(task, good, alpha)
    with pytest.raises(ValueError, match=r"initial must be \(states \[11, 2\], actions \[10, 1\]\)"):
        nonlinear_factor_graph(task, good, 1.0, initial=(np.zeros((10, 2)), np.zeros((10, 1))))
    with pytest.raises(ValueError, match="initial must be a pair"):
        nonlinear_factor_graph(task, good, 1.0, initial=np.zeros((11, 2)))
    with pytest.raises(ValueError, match="task must be an i2c_fg.Task"):
        nonlinear_factor_graph("pendulum", good, 1.0)


def test_gtsam_linearises_the_dynamics_on_its_own_as_the_estep_does():
    """GTSAM's own linearisation of the dynamics CustomFactor (from the quadcopter's analytic Jacobian)
    equals the E-step's statistical linearisation by cubature at a nearly deterministic belief, which uses
    nothing but evaluations of f at the sigma points: two independent routes to d f / d [x, u]."""
    task = i2c.tasks.make("quadcopter", horizon=10)
    graph, values = nonlinear_factor_graph(task, task.settings.control_prior, 1.0)
    linear = graph.linearize(values)
    dynamics = DynamicsFactor.from_task(task)
    checked = 0
    for i in range(linear.size()):
        factor = linear.at(i)
        keys = list(factor.keys())
        if len(keys) != 3:
            continue
        t = gtsam.Symbol(keys[0]).index()
        A = factor.getA()  # whitened [A_x(t), A_u(t), A_x(t+1)] = W [-F_x, -F_u, I]
        A_x, A_u, A_next = A[:, :6], A[:, 6:8], A[:, 8:]
        F_gtsam = -np.linalg.solve(A_next, np.hstack([A_x, A_u]))
        tau = np.concatenate([values.atVector(X(t)), values.atVector(U(t))])
        F_estep = dynamics.linear_at(t, tau, 1e-10 * np.eye(8), i2c.Cubature()).H
        np.testing.assert_allclose(F_estep, F_gtsam, rtol=1e-6, atol=1e-6)
        checked += 1
    assert checked == task.horizon
