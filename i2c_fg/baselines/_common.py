"""What the baselines share: the result type, the Gauss-Newton expansion, rollouts, the box QP and the Riccati sweep.

Every baseline plans for the task's deterministic problem (certainty equivalent, unless a method says otherwise)

    min_u  C_T(x_T) + sum_{t<T} C_t(x_t, u_t),   x_{t+1} = f_t(x_t, sat(u_t)),   x_0 = m_0
    C_t = e_t^T Theta_t e_t,   e_t = z*_t - h(x_t, u_t)           (no 1/2: the task's own accounting)

Gauss-Newton expansion about a nominal trajectory (xbar, ubar), in deviations dtau_t = [dx_t; du_t]:

    C_t ~ Cbar_t + l_t^T dtau + 1/2 dtau^T L_t dtau,   J_t = dh/dtau,
    l_t = -2 J_t^T Theta_t e_t,   L_t = 2 J_t^T Theta_t J_t
    dx_{t+1} ~ F_t dtau_t,   F_t = [A_t B_t] = d f_t(x, sat(u)) / d[x; u]

F comes from the affine form of linear dynamics, else from the dynamics' own ``jacobian``, else from batched
central finite differences of ``task.transition`` (all time steps in one call, steps h_i = step max(1, |tau_i|));
J from batched central differences of the features (identity for h = None). The saturation's derivative is 1 inside
the limits and 0 outside: the u-columns of F vanish for a commanded action beyond a limit, and for an action on a
limit the u-stencil is moved inside by one step so that F has the plant's control authority there (what the box QP
of the backward pass needs).

Riccati sweep (DDP in the 1/2 convention of l and L; V_T, v_T from the terminal expansion):

    Q_t = L_t + F_t^T V_{t+1} F_t,   q_t = l_t + F_t^T v_{t+1},   Q~_uu = Q_uu + lambda I   (Levenberg-Marquardt)
    du_t = k_t + K_t dx_t:  k_t = -Q~_uu^-1 q_u,  K_t = -Q~_uu^-1 Q_ux;   with a box, k_t solves
        min_k 1/2 k^T Q~_uu k + q_u^T k   s.t.   low - ubar_t <= k <= high - ubar_t
    by projected Newton and K_t = -(Q~_uu)_ff^-1 (Q_ux)_f on the free rows f, 0 on the clamped ones
    v_t = q_x + K^T Q_uu k + K^T q_u + Q_ux^T k,   V_t = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K
    predicted cost change of a step alpha k:  alpha sum_t k_t^T q_u,t + alpha^2 / 2 sum_t k_t^T Q_uu,t k_t
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .. import _checks, kernels
from ..gaussian import NotPositiveDefinite, psd_solve_batched, symmetrize
from ..policy import LinearGaussianPolicy
from ..problem import Task
from ..rollout import rollout as shared_rollout

Array = np.ndarray

#: Relative step of the central finite differences (as the library's linearisation).
FD_STEP = 1e-5


class BaselineHistory(NamedTuple):
    """One entry per iteration: cost [n] after the iteration (the method's own measure, see each method),
    time [n] cumulative wall seconds; method-specific columns are None where a method has no such quantity:
    kl [n], eta [n] (ME-iLQG: KL to the previous trajectory distribution and its dual variable),
    step [n], regularization [n] (iLQR: accepted line-search step, 0 when rejected, and lambda)."""

    cost: Array
    time: Array
    kl: Array | None = None
    eta: Array | None = None
    step: Array | None = None
    regularization: Array | None = None


class BaselineResult(NamedTuple):
    """A baseline's plan and the controller that executes it.

    method: the registry name; states [T+1, dx], actions [T, du]: the noise-free rollout of ``policy``'s mean
    from x0.mean through ``task.transition`` (actions as commanded, before saturation); policy: u = K_t x + k_t
    (= ubar_t + K_t (x - xbar_t)), K = 0 for open-loop methods; history: per-iteration record; cost:
    task.trajectory_cost(states, actions).sum(); converged: a stopping tolerance was met; iterations: run.
    """

    method: str
    states: Array
    actions: Array
    policy: LinearGaussianPolicy
    history: BaselineHistory
    cost: float
    converged: bool
    iterations: int


class Expansion(NamedTuple):
    """Gauss-Newton expansion of the problem about a nominal (xbar [T+1, dx], ubar [T, du]).

    F [T, dx, dx+du]; cost [T+1] (per-step costs, last terminal); l [T, dx+du]; L [T, dx+du, dx+du];
    lT [dx]; LT [dx, dx] (zeros without a terminal cost)."""

    F: Array
    cost: Array
    l: Array
    L: Array
    lT: Array
    LT: Array


class Sweep(NamedTuple):
    """A Riccati sweep: K [T, du, dx], k [T, du], Quu [T, du, du] (regularised Q~_uu, positive definite),
    dV [2] = (sum k^T q_u, 1/2 sum k^T Q_uu k), the predicted change is alpha dV[0] + alpha^2 dV[1]."""

    K: Array
    k: Array
    Quu: Array
    dV: Array


# ---- validation ---------------------------------------------------------------------------------------------

def check_task(task: Task) -> Task:
    if not isinstance(task, Task):
        raise ValueError(f"task must be an i2c_fg.Task, got {type(task).__name__}")
    return task


def iterations_arg(iterations: int) -> int:
    return _checks.positive_int("iterations", iterations)


def initial_guess(task: Task, seed: int, initial_actions: Array | None) -> Array:
    """The initial actions [T, du]: ``initial_actions``, or i2c's 0.01 N(0, I) from ``default_rng(seed)``."""
    T, du = task.horizon, task.dim_u
    if initial_actions is None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        return 0.01 * np.random.default_rng(seed).standard_normal((T, du))
    u = _checks.as_float_array("initial_actions", initial_actions)
    if u.shape != (T, du):
        raise ValueError(f"initial_actions must have shape [{T}, {du}] (horizon, dim_u), got shape {list(u.shape)}")
    return u


# ---- rollouts ------------------------------------------------------------------------------------------------

def rollout(task: Task, x0: Array, controller: Callable[[int, Array], Array]) -> tuple[Array, Array]:
    """Noise-free batched rollout: x0 [N, dx], controller(t, x [N, dx]) -> commanded u [N, du], through the
    library's one rollout (one ``task.transition`` call per time step for the whole batch).
    Returns x [N, T+1, dx], u [N, T, du]."""
    x, u = shared_rollout(task, controller, x0)
    return x, u


def open_loop_rollout(task: Task, actions: Array) -> tuple[Array, Array]:
    """The rollout of one action sequence [T, du] from x0.mean: x [T+1, dx], u [T, du]."""
    x, u = rollout(task, task.x0.mean[None], lambda t, _: actions[None, t])
    return x[0], u[0]


def total_cost(task: Task, x: Array, u: Array) -> Array | float:
    """The summed trajectory cost: x [T+1, dx] -> float, or [N, T+1, dx] -> [N]."""
    return task.trajectory_cost(x, u).sum(axis=-1)


# ---- derivatives -------------------------------------------------------------------------------------------

def _steps(points: Array, step: float) -> Array:
    return step * np.maximum(1.0, np.abs(points))


def _central(g: Callable[[Array], Array], centres: Array, h: Array) -> Array:
    """Central differences of a batched g over [T, d] stencil centres [T, d, d] (row i perturbs coordinate i)
    with steps h [T, d]: one call of g on 2 T d points. Returns J [T, m, d]."""
    T, d, _ = centres.shape
    delta = h[:, :, None] * np.eye(d)
    Y = g(np.concatenate([centres + delta, centres - delta], axis=1).reshape(2 * T * d, d)).reshape(T, 2 * d, -1)
    return np.swapaxes((Y[:, :d] - Y[:, d:]) / (2.0 * h[:, :, None]), 1, 2)


def dynamics_jacobian(task: Task, x: Array, u: Array, step: float = FD_STEP) -> Array:
    """F_t = d f_t(x, sat(u)) / d[x; u] at x [T, dx], commanded u [T, du]: [T, dx, dx+du] (see the module)."""
    T, dx = u.shape[0], task.dim_x
    affine = task.dynamics.affine(task.horizon)
    limits = task.action_limits
    if affine is not None:
        F = np.array(affine[0][:T])
    elif task.dynamics.jacobian is not None:
        F = np.array(task.dynamics.jacobian(x, task.saturate(u)), dtype=np.float64).reshape(T, dx, -1)
    else:
        # a FunctionDynamics is time-invariant: every time step's stencil goes into one call
        tau = np.concatenate([x, u], axis=1)
        h = _steps(tau, step)
        centres = np.repeat(tau[:, None, :], tau.shape[1], axis=1)
        if limits is not None:  # u-rows of the stencil lie inside the limits
            centres[:, dx:, dx:] = np.clip(u, limits[0] + h[:, dx:], limits[1] - h[:, dx:])[:, None, :]
        F = _central(lambda p: task.transition(p[:, :dx], p[:, dx:], 0), centres, h)
    if limits is not None:
        inside = (u >= limits[0]) & (u <= limits[1])
        F[:, :, dx:] *= inside[:, None, :]
    return F


def _feature_jacobian(h_fn: Callable[[Array], Array], tau: Array, step: float) -> Array:
    h = _steps(tau, step)
    return _central(h_fn, np.repeat(tau[:, None, :], tau.shape[1], axis=1), h)


def expand(task: Task, x: Array, u: Array, step: float = FD_STEP) -> Expansion:
    """The Gauss-Newton expansion about xbar [T+1, dx], ubar [T, du] (see the module)."""
    T, dx = task.horizon, task.dim_x
    cost = task.cost
    F = dynamics_jacobian(task, x[:-1], u, step)
    tau = np.concatenate([x[:-1], u], axis=1)
    targets, weights = cost.targets(T)
    e = targets - cost.features(x[:-1], u)
    if cost.h is None:
        J = np.broadcast_to(np.eye(tau.shape[1]), (T, tau.shape[1], tau.shape[1]))
    else:
        J = _feature_jacobian(lambda p: cost.features(p[:, :dx], p[:, dx:]), tau, step)
    WJ = weights @ J
    l = -2.0 * np.einsum("tzi,tz->ti", WJ, e)
    L = 2.0 * symmetrize(np.swapaxes(J, 1, 2) @ WJ)
    per_step = np.empty(T + 1)
    per_step[:T] = np.einsum("tz,tz->t", e, np.einsum("tzy,ty->tz", weights, e))
    if cost.has_terminal:
        xT = x[-1:]
        eT = cost.terminal_target - cost.terminal_features(xT)[0]
        JT = np.eye(dx) if cost.terminal_h is None else _feature_jacobian(cost.terminal_h, xT, step)[0]
        WJT = cost.terminal_weight @ JT
        lT, LT = -2.0 * WJT.T @ eT, 2.0 * symmetrize(JT.T @ WJT)
        per_step[T] = eT @ cost.terminal_weight @ eT
    else:
        lT, LT, per_step[T] = np.zeros(dx), np.zeros((dx, dx)), 0.0
    return Expansion(F, per_step, l, L, lT, LT)


# ---- the box QP and the sweep ------------------------------------------------------------------------------

def box_qp(H: Array, g: Array, lower: Array, upper: Array, x0: Array) -> tuple[Array, Array, Array | None]:
    """min_x 1/2 x^T H x + g^T x s.t. lower <= x <= upper, by projected Newton (Bertsekas 1982, as in
    Tassa, Mansard & Todorov 2014): Newton steps on the free coordinates, a projected Armijo line search
    (compiled: :func:`i2c_fg.kernels.box_qp`).

    H [n, n] positive definite on the free rows (raises NotPositiveDefinite otherwise); g, lower, upper,
    x0 (warm start) [n]. Returns x [n], free [n] bool (the rows not held at a bound by the gradient) and
    the lower Cholesky factor of H over the free rows (None when every row is clamped)."""
    x, free, chol, info = kernels.box_qp(*kernels.contiguous(H, g, lower, upper, x0))
    if info != 0:
        raise NotPositiveDefinite("box QP Hessian is not positive definite on the free rows")
    return x, free, (chol if chol.shape[0] else None)


def riccati(ex: Expansion, regularization: float = 0.0, bounds: tuple[Array, Array] | None = None,
            warm: Array | None = None) -> Sweep:
    """The sweep of the module docstring (compiled: :func:`i2c_fg.kernels.riccati`). bounds: (low - ubar,
    high - ubar) [T, du] each, or None (unconstrained); warm [T, du]: box-QP warm start (default 0). Raises
    NotPositiveDefinite when some Q~_uu is not positive definite (increase the regularisation)."""
    T, dx, d = ex.F.shape
    low, high = (np.zeros((T, d - dx)), np.zeros((T, d - dx))) if bounds is None else bounds
    warm = np.zeros((T, d - dx)) if warm is None else warm
    K, k, Quu, dV, info = kernels.riccati(*kernels.contiguous(ex.F, ex.l, ex.L, ex.lT, ex.LT), float(regularization),
                                          *kernels.contiguous(low, high), bounds is not None,
                                          *kernels.contiguous(warm))
    if info != 0:
        raise NotPositiveDefinite(f"Q_uu + lambda I is not positive definite at time step {info - 1}")
    return Sweep(K, k, Quu, dV)


def inverse(S: Array) -> Array:
    """S_t^-1 for a stack of positive definite matrices [T, n, n], through Cholesky."""
    return symmetrize(psd_solve_batched(S, np.broadcast_to(np.eye(S.shape[-1]), S.shape)))


# ---- results -----------------------------------------------------------------------------------------------

class Recorder:
    """Collects the per-iteration history (costs, cumulative wall time, method columns) and prints progress."""

    def __init__(self, method: str, progress: bool, columns: tuple[str, ...] = ()) -> None:
        self.method, self.progress, self.start = method, progress, time.perf_counter()
        self.rows: dict[str, list[float]] = {name: [] for name in ("cost", "time", *columns)}

    def add(self, cost: float, **columns: float) -> None:
        self.rows["cost"].append(float(cost))
        self.rows["time"].append(time.perf_counter() - self.start)
        for name, value in columns.items():
            self.rows[name].append(float(value))
        if self.progress:
            extra = "".join(f"  {name} {value:.4g}" for name, value in columns.items())
            print(f"{self.method} {len(self.rows['cost']):4d}  cost {cost:14.8g}{extra}  "
                  f"{self.rows['time'][-1]:8.3f} s", file=sys.stderr)

    def history(self) -> BaselineHistory:
        return BaselineHistory(**{name: np.array(values) for name, values in self.rows.items()})


def affine_policy(xbar: Array, ubar: Array, K: Array, cov: Array) -> LinearGaussianPolicy:
    """u = ubar_t + K_t (x - xbar_t) written as K_t x + k_t: xbar [T+1, dx], ubar [T, du], K [T, du, dx]."""
    return LinearGaussianPolicy(K, ubar - np.einsum("tux,tx->tu", K, xbar[:-1]), cov)


def finish(method: str, task: Task, policy: LinearGaussianPolicy, recorder: Recorder, converged: bool,
           iterations: int) -> BaselineResult:
    """Roll the policy's mean out from x0.mean and package the result."""
    x, u = rollout(task, task.x0.mean[None], lambda t, x: policy(t, x))
    return BaselineResult(method, x[0], u[0], policy, recorder.history(), float(total_cost(task, x[0], u[0])),
                          bool(converged), int(iterations))
