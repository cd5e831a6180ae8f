"""The i2c joint density as a nonlinear GTSAM factor graph (``gtsam.CustomFactor``).

Over the keys X(t) (t = 0..T) and U(t) (t < T), with vector values,

    -log p(x_0) prod_t p(u_t | x_t) p(x_{t+1} | x_t, u_t) p(z*_t | x_t, u_t, alpha) p(z*_T | x_T, alpha)
        = 1/2 ||x_0 - m_0||^2_{P_0^-1}                                        initial state
        + 1/2 sum_t ||u_t - K_t x_t - k_t||^2_{Sigma_pi,t^-1}                 control prior
        + 1/2 sum_t ||x_{t+1} - f_t(x_t, sat(u_t))||^2_{Sigma_eta,t^-1}       dynamics
        + 1/2 alpha sum_t ||E_t (z*_t - h_t(x_t, u_t))||^2                    stage costs, alpha C_t / 2
        + 1/2 alpha ||E_T (z*_T - h_T(x_T))||^2                               terminal cost, alpha C_T / 2
        + const,

which is ``graph.error(values)`` up to the constant, so the graph's MAP (e.g. GTSAM's
Levenberg-Marquardt) is the MAP trajectory of the i2c posterior; on a linear task it is
the posterior mean that the E-step computes.

- Cost whitening: E_t^T E_t = Theta_t from the eigen-decomposition Theta_t = V diag(lambda) V^T,
  E_t = diag(sqrt(lambda_i)) V_i^T over the eigenvalues lambda_i > RANK_TOL * max(lambda), so a
  semi-definite weight gives a factor of dimension rank(Theta_t) with noise model I / alpha
  (a weight of rank 0 gives no factor).
- Dynamics: f_t(x, sat(u)) is ``task.transition`` (the action saturated to ``task.action_limits``).
  Its Jacobian is exact for affine dynamics, ``[A_t, B_t]``; the model's ``jacobian(x, sat(u))``
  for FunctionDynamics that have one; otherwise central differences of ``task.transition``.
  With the first two, the chain rule through the clip is applied: d sat(u)/du = 1 for
  low <= u <= high (the limits themselves count as inside) and 0 outside, so the u-columns of a
  saturated action component are zero. Central differences see the clip as it is.
- Dynamics noise: Sigma_eta,t positive definite is a full Gaussian model. A singular Sigma_eta,t
  (zero for deterministic dynamics and for ``stochastic=False``, certainty-equivalent planning)
  is rotated onto its eigenvectors, residual V^T (x_{t+1} - f), and the directions with
  eigenvalue <= NOISE_TOL * max(1, max eigenvalue) become hard constraints
  (``noiseModel.Constrained``): linearised, GTSAM's QR eliminates them exactly, and LM on the
  deterministic linear task reproduces the exact posterior mean to 8.5e-10. Their ``error`` is
  GTSAM's penalty 1/2 mu ||r||^2 (mu = PENALTY_MU), not a density: a delta has none, so on
  trajectories that satisfy the dynamics they add nothing. A tiny isotropic sigma instead solves a
  relaxed problem, off by ~sigma^2 (1.3e-3 at sigma = 1e-4), and from sigma = 1e-5 down GTSAM's
  elimination reports an indeterminate system (measurements: tests/test_nonlinear_graph.py).
- Ordering: eliminate backwards in time (x_T, u_{T-1}, x_{T-1}, ..., x_0, e.g. by
  ``LevenbergMarquardtParams.setOrdering``); GTSAM's default COLAMD reached only 2.3e-8 on the
  deterministic linear task with its near-hard x_0 prior (P_0 = 1e-12 I).
- Cost features: the Jacobian of h is exact when h is None (z = [x; u], dh/dtau = I), else
  central differences, steps FD_STEP * max(1, |v_i|), all 2n + 1 points in one batched call.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from functools import partial

import gtsam
import numpy as np
from gtsam.symbol_shorthand import U, X

from .gaussian import whitener
from .policy import LinearGaussianPolicy
from .problem import Task

__all__ = ["control_error", "cost_error", "dynamics_error", "nonlinear_factor_graph"]

#: Eigenvalues of Sigma_eta,t at or below this fraction of max(1, largest) are exact zeros (hard constraints).
NOISE_TOL = 1e-14
#: GTSAM's penalty weight mu of a hard constraint in ``error`` (its default; elimination ignores it).
PENALTY_MU = 1000.0
#: Relative central-difference step: h_i = FD_STEP * max(1, |v_i|).
FD_STEP = 1e-5

#: A step model: (x [dx], u [du]) -> (f_t(x, sat(u)) [dx], d f_t / d[x; u] [dx, dx + du]).
StepModel = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def nonlinear_factor_graph(task: Task, prior: LinearGaussianPolicy, alpha: float, stochastic: bool = True,
                           initial: tuple[np.ndarray, np.ndarray] | None = None,
                           ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The task's i2c factor graph under the control prior ``prior`` and inverse temperature ``alpha``.

    task: the control problem (dynamics, cost, x_0 ~ N(m_0, P_0), horizon T);
    prior: the control prior u_t = K_t x_t + k_t + N(0, Sigma_pi,t), K [T, du, dx];
    alpha: inverse temperature (> 0), the precision scale of the cost likelihood;
    stochastic: plan with the model's Sigma_eta (True) or certainty-equivalent, Sigma_eta = 0 (False);
    initial: (states [T+1, dx], actions [T, du]) for the returned Values; default the prior's mean
    rollout through the model, x_0 = m_0, u_t = K_t x_t + k_t, x_{t+1} = f_t(x_t, sat(u_t)).

    Returns the graph (factor order: initial prior, then per step control prior, dynamics, cost,
    then the terminal cost) and the initial Values.
    """
    if not isinstance(task, Task):
        raise ValueError(f"task must be an i2c_fg.Task, got {type(task).__name__}")
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    if not isinstance(prior, LinearGaussianPolicy):
        raise ValueError(f"prior must be an i2c_fg.LinearGaussianPolicy (a fixed Gaussian control prior), "
                         f"got {type(prior).__name__}")
    if (prior.horizon, prior.dim_x, prior.dim_u) != (T, dx, du):
        raise ValueError(f"prior must have horizon {T}, dim_x {dx}, dim_u {du} (the task's); got horizon "
                         f"{prior.horizon}, dim_x {prior.dim_x}, dim_u {prior.dim_u}")
    if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real) or not (np.isfinite(alpha) and alpha > 0):
        raise ValueError(f"alpha must be a finite number > 0, got {alpha!r}")
    if not isinstance(stochastic, (bool, np.bool_)):
        raise ValueError(f"stochastic must be a bool, got {type(stochastic).__name__}")
    if initial is not None:
        initial = _checked_initial(initial, T, dx, du)
    alpha = float(alpha)

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorVector(X(0), task.x0.mean, gtsam.noiseModel.Gaussian.Covariance(task.x0.cov)))

    noise = np.broadcast_to(task.dynamics.noise(T), (T, dx, dx)) if stochastic else np.zeros((T, dx, dx))
    steps = _step_models(task)
    targets, weights = task.cost.targets(T)
    h = task.cost.h
    for t in range(T):
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(prior.cov[t]), [X(t), U(t)],
                                     partial(control_error, prior.K[t], prior.k[t])))
        rotation, model = _dynamics_noise(noise[t])
        graph.add(gtsam.CustomFactor(model, [X(t), U(t), X(t + 1)], partial(dynamics_error, steps[t], rotation)))
        E = whitener(weights[t]).E
        if E.shape[0] > 0:
            features = None if h is None else partial(_stage_features, h, dx)
            graph.add(_cost_factor([X(t), U(t)], E, targets[t], features, alpha))
    cost = task.cost
    if cost.has_terminal:
        E = whitener(cost.terminal_weight).E
        if E.shape[0] > 0:
            graph.add(_cost_factor([X(T)], E, cost.terminal_target, cost.terminal_h, alpha))

    states, actions = _mean_rollout(task, prior) if initial is None else initial
    values = gtsam.Values()
    for t in range(T + 1):
        values.insert(X(t), states[t])
    for t in range(T):
        values.insert(U(t), actions[t])
    return graph, values


# --- error functions (bound with functools.partial; GTSAM calls them with (this, values, H)) -------------


def control_error(K: np.ndarray, k: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values,
                  H: list[np.ndarray] | None) -> np.ndarray:
    """u_t - K_t x_t - k_t on keys (X(t), U(t)); K [du, dx], k [du]. Jacobians (-K, I)."""
    x, u = (values.atVector(key) for key in this.keys())
    if H is not None:
        H[0] = -K
        H[1] = np.eye(k.shape[0])
    return u - K @ x - k


def dynamics_error(step: StepModel, rotation: np.ndarray | None, this: gtsam.CustomFactor,
                   values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
    """R (x_{t+1} - f_t(x_t, sat(u_t))) on keys (X(t), U(t), X(t+1)).

    rotation R [dx, dx]: the eigenvectors V^T of a singular Sigma_eta,t, or None (identity).
    Jacobians R (-F_x, -F_u, I) with F = d f_t / d[x; u] from ``step``.
    """
    x, u, x_next = (values.atVector(key) for key in this.keys())
    f, F = step(x, u)
    residual = x_next - f
    dx = x.shape[0]
    if rotation is not None:
        residual, F = rotation @ residual, rotation @ F
    if H is not None:
        H[0] = -F[:, :dx]
        H[1] = -F[:, dx:]
        H[2] = np.eye(dx) if rotation is None else rotation
    return residual


def cost_error(E: np.ndarray, target: np.ndarray, features: Callable[[np.ndarray], np.ndarray] | None,
               this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
    """E (z* - h(v)) on the factor's keys, v their stacked values ([x_t; u_t], or x_T).

    E [r, dz], target z* [dz]; features: batched h(v [N, n]) -> [N, dz], or None for h(v) = v.
    Jacobian -E dh/dv, split over the keys.
    """
    parts = [values.atVector(key) for key in this.keys()]
    v = np.concatenate(parts)
    if features is None:
        z, Jh = v, None
    elif H is None:
        z, Jh = features(v[None])[0], None
    else:
        z, Jh = _central_differences(features, v)
    if H is not None:
        J = -E if Jh is None else -E @ Jh
        col = 0
        for i, part in enumerate(parts):
            H[i] = J[:, col: col + part.shape[0]]
            col += part.shape[0]
    return E @ (target - z)


# --- step models of the dynamics --------------------------------------------------------------------------


def _affine_step(task: Task, t: int, F: np.ndarray, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f_t = A_t x + B_t sat(u) + c_t (``task.transition``), Jacobian [A_t, B_t D], D = d sat / du."""
    return task.transition(x[None], u[None], t)[0], _through_saturation(task, F, u)


def _model_jacobian_step(task: Task, t: int, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f_t(x, sat(u)) with the model's Jacobian at (x, sat(u)), chained through the clip."""
    u_applied = task.saturate(u[None])
    F = np.asarray(task.dynamics.jacobian(x[None], u_applied), dtype=np.float64)[0]
    return task.transition(x[None], u[None], t)[0], _through_saturation(task, F, u)


def _finite_difference_step(task: Task, t: int, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f_t(x, sat(u)) and its central-difference Jacobian (the clip included as it is)."""
    dx = x.shape[0]
    return _central_differences(lambda tau: task.transition(tau[:, :dx], tau[:, dx:], t), np.concatenate([x, u]))


def _central_differences(g: Callable[[np.ndarray], np.ndarray], v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g(v) [m] and dg/dv [m, n] for batched g([N, n]) -> [N, m], from one call on 2n + 1 points."""
    n = v.shape[0]
    step = FD_STEP * np.maximum(1.0, np.abs(v))
    points = np.vstack([v, v + np.diag(step), v - np.diag(step)])
    y = np.asarray(g(points), dtype=np.float64)
    return y[0], ((y[1: n + 1] - y[n + 1:]) / (2.0 * step[:, None])).T


def _through_saturation(task: Task, F: np.ndarray, u: np.ndarray) -> np.ndarray:
    """[F_x, F_u D] with D = diag(low <= u <= high): no control authority beyond a limit."""
    if task.action_limits is None:
        return F
    low, high = task.action_limits
    inside = ((u >= low) & (u <= high)).astype(np.float64)
    dx = task.dim_x
    return np.hstack([F[:, :dx], F[:, dx:] * inside])


def _step_models(task: Task) -> list[StepModel]:
    """One step model per t: exact for affine dynamics, the model's Jacobian, else central differences."""
    T = task.horizon
    exact = task.dynamics.affine(T)
    if exact is not None:
        F = np.broadcast_to(exact[0], (T, task.dim_x, task.dim_x + task.dim_u))
        return [partial(_affine_step, task, t, np.ascontiguousarray(F[t])) for t in range(T)]
    if task.dynamics.jacobian is not None:  # FunctionDynamics (affine dynamics returned above)
        return [partial(_model_jacobian_step, task, t) for t in range(T)]
    return [partial(_finite_difference_step, task, t) for t in range(T)]


# --- noise models and whitening -----------------------------------------------------------------------------


def _dynamics_noise(Sigma: np.ndarray) -> tuple[np.ndarray | None, gtsam.noiseModel.Base]:
    """(rotation or None, noise model) of the dynamics residual with covariance Sigma [dx, dx] (PSD)."""
    lam, V = np.linalg.eigh(0.5 * (Sigma + Sigma.T))
    zero = lam <= NOISE_TOL * max(1.0, float(lam[-1]))
    if not np.any(zero):
        return None, gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(Sigma, dtype=np.float64))
    sigmas = np.where(zero, 0.0, np.sqrt(np.maximum(lam, 0.0)))
    return np.ascontiguousarray(V.T), gtsam.noiseModel.Constrained.MixedSigmas(PENALTY_MU, sigmas)


def _cost_factor(keys: list[int], E: np.ndarray, target: np.ndarray, features, alpha: float) -> gtsam.CustomFactor:
    """Whitened cost residual E (z* - h) with noise I / alpha: error alpha C / 2."""
    model = gtsam.noiseModel.Isotropic.Sigma(E.shape[0], 1.0 / np.sqrt(alpha))
    return gtsam.CustomFactor(model, keys, partial(cost_error, E, np.asarray(target, dtype=np.float64), features))


def _stage_features(h: Callable[[np.ndarray, np.ndarray], np.ndarray], dx: int, tau: np.ndarray) -> np.ndarray:
    """h(x, u) of stacked tau [N, dx + du] -> [N, dz]."""
    return np.asarray(h(tau[:, :dx], tau[:, dx:]), dtype=np.float64)


# --- initial values ---------------------------------------------------------------------------------------


def _mean_rollout(task: Task, prior: LinearGaussianPolicy) -> tuple[np.ndarray, np.ndarray]:
    """x_0 = m_0, u_t = K_t x_t + k_t, x_{t+1} = f_t(x_t, sat(u_t)): states [T+1, dx], actions [T, du]."""
    T = task.horizon
    states, actions = np.empty((T + 1, task.dim_x)), np.empty((T, task.dim_u))
    states[0] = task.x0.mean
    for t in range(T):
        actions[t] = prior.K[t] @ states[t] + prior.k[t]
        states[t + 1] = task.transition(states[t][None], actions[t][None], t)[0]
    return states, actions


def _checked_initial(initial, T: int, dx: int, du: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        states, actions = initial
    except (TypeError, ValueError):
        raise ValueError("initial must be a pair (states [T+1, dx], actions [T, du])") from None
    states, actions = np.asarray(states, dtype=np.float64), np.asarray(actions, dtype=np.float64)
    if states.shape != (T + 1, dx) or actions.shape != (T, du):
        raise ValueError(f"initial must be (states [{T + 1}, {dx}], actions [{T}, {du}]), got shapes "
                         f"{list(states.shape)} and {list(actions.shape)}")
    if not (np.all(np.isfinite(states)) and np.all(np.isfinite(actions))):
        raise ValueError("initial states and actions must be finite")
    return np.ascontiguousarray(states), np.ascontiguousarray(actions)
