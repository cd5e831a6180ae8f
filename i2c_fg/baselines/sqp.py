"""Direct multiple shooting in CasADi, solved by IPOPT, executed with TV-LQR about the optimum.

The nonlinear programme over w = (x_0, u_0, x_1, ..., u_{T-1}, x_T), the task's own discrete dynamics and cost:

    min_w  sum_{t<T} (z*_t - h(x_t, u_t))^T Theta_t (z*_t - h(x_t, u_t)) + (z*_T - h_T(x_T))^T Theta_T (...)
    s.t.   x_0 = m_0,   x_{t+1} = f_t(x_t, u_t),   low <= u_t <= high

solved by IPOPT (interior point with the exact Hessian of the Lagrangian from CasADi's algorithmic
differentiation; not CasADi's ``sqpmethod``) from the rollout of the initial actions. Within the bounds the
saturation of the actions is the identity, so the programme uses f without it; :func:`casadi_model` with
``saturate=True`` is the saturated model, equal to ``task.transition`` everywhere.

CasADi cannot trace numpy code, so the built-in tasks' dynamics and features are written here again in CasADi
form: linear tasks with z = [x; u] from their A, B, c; the pendulum from :mod:`i2c_fg.tasks.pendulum`'s
constants; the cart-pole chains from their :class:`~i2c_fg.tasks.poles.PoleChainParams` (the Lagrangian closed
form, semi-implicit Euler or RK4 substeps) with the features [x, sin theta_i, cos theta_i, velocities, u]. Every
model is checked against ``task.transition`` and ``task.trajectory_cost`` at random points when it is built
(a ValueError on any disagreement above 1e-9), and any other task raises ValueError: sqp needs a CasADi model.

Execution: the open-loop plan (xbar, ubar) with TV-LQR feedback from the Riccati sweep about it (Gauss-Newton
Q, R of the cost and the linearised dynamics, see :mod:`~i2c_fg.baselines._common`):
u = ubar_t + K_t (x - xbar_t), covariance Q_uu,t^-1.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import casadi as ca
import numpy as np

from .. import _checks
from ..problem import LinearDynamics, Task
from ..tasks import pendulum as pendulum_task
from ..tasks.poles import PoleChainParams
from ._common import (
    FD_STEP,
    BaselineResult,
    Recorder,
    affine_policy,
    check_task,
    expand,
    finish,
    initial_guess,
    inverse,
    iterations_arg,
    open_loop_rollout,
    riccati,
)

#: Largest disagreement of a CasADi model with the task allowed when it is built.
MODEL_TOL = 1e-9


class CasadiModel(NamedTuple):
    """The task in CasADi: transition(x, u, t) -> x' (SX column vectors), stage(x, u, t) -> C_t,
    terminal(x) -> C_T; the transition saturates u when built with ``saturate=True``."""

    transition: Callable[[ca.SX, ca.SX, int], ca.SX]
    stage: Callable[[ca.SX, ca.SX, int], ca.SX]
    terminal: Callable[[ca.SX], ca.SX]


def _quadratic(e: ca.SX, W: np.ndarray) -> ca.SX:
    return ca.mtimes([e.T, ca.DM(W), e])


def _pendulum_step(x: ca.SX, u: ca.SX) -> ca.SX:
    p = pendulum_task  # the torque limit is the task's action limit: _saturation applies it
    thetaddot = 1.5 * p.G / p.LENGTH * ca.sin(x[0]) - p.DAMPING * x[1] + 3.0 * u[0] / (p.MASS * p.LENGTH**2)
    thetadot = x[1] + p.DT * thetaddot
    return ca.vertcat(x[0] + p.DT * thetadot, thetadot)


def _angle_features(x: ca.SX, poles: int) -> list[ca.SX]:
    """[x, sin theta_1, cos theta_1, ..., velocities] of a cart-pole chain (the pendulum: poles = 0, angle x_0)."""
    if poles == 0:
        return [ca.sin(x[0]), ca.cos(x[0]), x[1]]
    angles = [f(x[1 + i]) for i in range(poles) for f in (ca.sin, ca.cos)]
    return [x[0], *angles, *[x[poles + 1 + i] for i in range(poles + 1)]]


def _chain_step(params: PoleChainParams, integrator: str) -> Callable[[ca.SX, ca.SX], ca.SX]:
    """The closed form of :mod:`~i2c_fg.tasks.poles` (written from its equations, not its code)."""
    n, g = params.poles, params.gravity
    m, L, l, J = (np.array(params.pole_masses), np.array(params.pole_lengths), params.com, params.inertia)
    above = np.array([m[i + 1:].sum() for i in range(n)])
    a = m * l + L * above
    b = np.array([[m[i] * l[i] ** 2 + J[i] + L[i] ** 2 * above[i] if i == j else L[min(i, j)] * a[max(i, j)]
                   for j in range(n)] for i in range(n)])

    def accelerations(q: ca.SX, qd: ca.SX, force: ca.SX) -> ca.SX:
        M = ca.SX(n + 1, n + 1)
        M[0, 0] = params.cart_mass + m.sum()
        tau = ca.SX(n + 1, 1)
        tau[0] = force + sum(a[i] * ca.sin(q[1 + i]) * qd[1 + i] ** 2 for i in range(n))
        for i in range(n):
            M[0, 1 + i] = M[1 + i, 0] = a[i] * ca.cos(q[1 + i])
            for j in range(n):
                M[1 + i, 1 + j] = b[i, j] * ca.cos(q[1 + i] - q[1 + j])
            tau[1 + i] = a[i] * g * ca.sin(q[1 + i]) - sum(
                b[i, j] * ca.sin(q[1 + i] - q[1 + j]) * qd[1 + j] ** 2 for j in range(n))
        return ca.solve(M, tau)

    def step(x: ca.SX, u: ca.SX) -> ca.SX:
        q, qd = x[: n + 1], x[n + 1:]
        force = params.gear * u[0]  # the force limit is the task's action limit: _saturation applies it
        h = params.dt / params.substeps
        for _ in range(params.substeps):
            if integrator == "euler":
                qd = qd + h * accelerations(q, qd, force)
                q = q + h * qd
            else:
                k1q, k1v = qd, accelerations(q, qd, force)
                k2q, k2v = qd + 0.5 * h * k1v, accelerations(q + 0.5 * h * k1q, qd + 0.5 * h * k1v, force)
                k3q, k3v = qd + 0.5 * h * k2v, accelerations(q + 0.5 * h * k2q, qd + 0.5 * h * k2v, force)
                k4q, k4v = qd + h * k3v, accelerations(q + h * k3q, qd + h * k3v, force)
                q = q + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
                qd = qd + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
        return ca.vertcat(q, qd)

    return step


def _saturation(task: Task, saturate: bool) -> Callable[[ca.SX], ca.SX]:
    if not saturate or task.action_limits is None:
        return lambda u: u
    low, high = (ca.DM(v) for v in task.action_limits)
    return lambda u: ca.fmax(ca.fmin(u, high), low)


def casadi_model(task: Task, saturate: bool = True) -> CasadiModel:
    """The CasADi form of a built-in task (see the module), checked against the task at random points.

    saturate: clip u to the action limits inside the transition (as ``task.transition``); the programme uses
    False (its bounds keep u inside). Raises ValueError for a task without a CasADi model."""
    task = check_task(task)
    T = task.horizon
    cost = task.cost
    targets, weights = cost.targets(T)
    sat = _saturation(task, saturate)
    features: Callable[[ca.SX, ca.SX], ca.SX]
    terminal_features: Callable[[ca.SX], ca.SX]
    if isinstance(task.dynamics, LinearDynamics) and cost.h is None and cost.terminal_h is None:
        F, c = task.dynamics.affine(T)
        dx = task.dim_x

        def transition(x: ca.SX, u: ca.SX, t: int) -> ca.SX:
            return ca.mtimes(ca.DM(F[t, :, :dx]), x) + ca.mtimes(ca.DM(F[t, :, dx:]), sat(u)) + ca.DM(c[t])

        features, terminal_features = (lambda x, u: ca.vertcat(x, u)), (lambda x: x)
    elif task.name == "pendulum":
        def transition(x: ca.SX, u: ca.SX, t: int) -> ca.SX:
            return _pendulum_step(x, sat(u))

        features = lambda x, u: ca.vertcat(*_angle_features(x, 0), u[0])
        terminal_features = lambda x: ca.vertcat(*_angle_features(x, 0))
    elif task.name in ("cartpole", "double_cartpole") and isinstance(task.params, PoleChainParams):
        integrator = getattr(task.dynamics.f, "keywords", {}).get("integrator", "euler")
        step = _chain_step(task.params, integrator)
        poles = task.params.poles

        def transition(x: ca.SX, u: ca.SX, t: int) -> ca.SX:
            return step(x, sat(u))

        features = lambda x, u: ca.vertcat(*_angle_features(x, poles), u[0])
        terminal_features = lambda x: ca.vertcat(*_angle_features(x, poles))
    else:
        raise ValueError(f"sqp needs a CasADi model of task {task.name!r}: only linear tasks with z = [x; u] and "
                         f"the built-in pendulum, cartpole and double_cartpole have one")

    def stage(x: ca.SX, u: ca.SX, t: int) -> ca.SX:
        return _quadratic(ca.DM(targets[t]) - features(x, u), weights[t])

    def terminal(x: ca.SX) -> ca.SX:
        if not cost.has_terminal:
            return ca.SX(0.0)
        return _quadratic(ca.DM(cost.terminal_target) - terminal_features(x), cost.terminal_weight)

    model = CasadiModel(transition, stage, terminal)
    _check_model(task, model, saturate)
    return model


def _check_model(task: Task, model: CasadiModel, saturate: bool, points: int = 5) -> None:
    """ValueError unless the model equals the task (dynamics, every stage cost, terminal cost) at random points."""
    rng = np.random.default_rng(0)
    dx, du, T = task.dim_x, task.dim_u, task.horizon
    x, u = ca.SX.sym("x", dx), ca.SX.sym("u", du)
    X = task.x0.mean + rng.standard_normal((points, dx))
    U = rng.standard_normal((points, du))
    if task.action_limits is not None:
        low, high = task.action_limits
        U = low + (high - low) * rng.uniform(-0.25 if saturate else 0.0, 1.25 if saturate else 1.0, (points, du))
    worst = 0.0
    for t in sorted({0, T // 2, T - 1}):
        f = ca.Function("f", [x, u], [model.transition(x, u, t), model.stage(x, u, t)])
        for i in range(points):
            x_next, c = (np.array(v).ravel() for v in f(X[i], U[i]))
            reference = task.transition(X[i: i + 1], U[i: i + 1], t)[0]
            worst = max(worst, np.max(np.abs(x_next - reference)) / max(1.0, np.max(np.abs(reference))))
            c_ref = task.cost.stage(X[i: i + 1], U[i: i + 1], t)[0]
            worst = max(worst, abs(c[0] - c_ref) / max(1.0, abs(c_ref)))
    fT = ca.Function("fT", [x], [model.terminal(x)])
    for i in range(points):
        c_ref = task.cost.terminal(X[i: i + 1])[0]
        worst = max(worst, abs(float(fT(X[i])) - c_ref) / max(1.0, abs(c_ref)))
    if worst > MODEL_TOL:
        raise ValueError(f"sqp's CasADi model of task {task.name!r} disagrees with the task by {worst:.3g} "
                         f"(relative) at random points, tolerance {MODEL_TOL:g}: sqp needs a CasADi model of it")


class _Iterations(ca.Callback):
    """IPOPT's iteration callback: records the objective and the wall time of each iterate."""

    def __init__(self, nx: int, ng: int, recorder: Recorder) -> None:
        ca.Callback.__init__(self)
        self.nx, self.ng, self.recorder = nx, ng, recorder
        self.construct("iterations", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = ca.nlpsol_out(i)
        if n in ("f",):
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        self.recorder.add(float(arg[ca.nlpsol_out().index("f")]))
        return [0]


def sqp(task: Task, iterations: int = 500, seed: int = 0, initial_actions: np.ndarray | None = None,
        progress: bool = False, *, tol: float = 1e-10, fd_step: float = FD_STEP) -> BaselineResult:
    """Multiple shooting with IPOPT on ``task`` from the rollout of ``initial_actions`` [T, du] (default
    0.01 N(0, I) from ``seed``, as i2c), then TV-LQR about the optimum.

    iterations: IPOPT's max_iter; tol: its convergence tolerance; progress: IPOPT's own output.
    history.cost: IPOPT's objective at each iterate (the iterates violate the dynamics until convergence);
    converged: IPOPT reports success.
    """
    task = check_task(task)
    iterations = iterations_arg(iterations)
    tol = _checks.positive_float("tol", tol)
    fd_step = _checks.positive_float("fd_step", fd_step)
    u0 = initial_guess(task, seed, initial_actions)
    limits = task.action_limits
    if limits is not None:
        u0 = np.clip(u0, limits[0], limits[1])
    model = casadi_model(task, saturate=False)
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    recorder = Recorder("sqp", False)
    start = time.perf_counter()

    X = ca.SX.sym("X", dx, T + 1)
    U = ca.SX.sym("U", du, T)
    objective = model.terminal(X[:, T])
    gaps = [X[:, 0] - ca.DM(task.x0.mean)]
    for t in range(T):
        objective += model.stage(X[:, t], U[:, t], t)
        gaps.append(X[:, t + 1] - model.transition(X[:, t], U[:, t], t))
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    g = ca.vertcat(*gaps)
    callback = _Iterations(w.shape[0], g.shape[0], recorder)
    options = {"iteration_callback": callback, "print_time": progress,
               "ipopt": {"max_iter": iterations, "tol": tol, "print_level": 5 if progress else 0, "sb": "yes"}}
    solver = ca.nlpsol("sqp", "ipopt", {"x": w, "f": objective, "g": g}, options)
    lower = np.full(w.shape[0], -np.inf)
    upper = np.full(w.shape[0], np.inf)
    if limits is not None:
        lower[dx * (T + 1):] = np.tile(limits[0], T)  # vec(U) is column-major: u_0, u_1, ...
        upper[dx * (T + 1):] = np.tile(limits[1], T)
    x_init, _ = open_loop_rollout(task, u0)
    recorder.start = start
    solution = solver(x0=np.concatenate([x_init.ravel(), u0.ravel()]), lbx=lower, ubx=upper, lbg=0.0, ubg=0.0)
    converged = bool(solver.stats()["success"])
    w_opt = np.array(solution["x"]).ravel()
    xbar = w_opt[: dx * (T + 1)].reshape(T + 1, dx)
    ubar = w_opt[dx * (T + 1):].reshape(T, du)

    sweep = riccati(expand(task, xbar, ubar, fd_step))
    policy = affine_policy(xbar, ubar, sweep.K, inverse(sweep.Quu))
    return finish("sqp", task, policy, recorder, converged, int(solver.stats()["iter_count"]))
