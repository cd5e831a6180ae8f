"""The control problem: dynamics, cost, initial state and horizon.

    minimise  E[ C_T(x_T) + sum_{t<T} C_t(x_t, u_t) ]
    x_{t+1} = f_t(x_t, u_t) + eta_t,           eta_t ~ N(0, Sigma_eta)
    C_t(x, u) = (z*_t - h_t(x, u))^T Theta_t (z*_t - h_t(x, u))      (no 1/2)
    C_T(x)    = (z*_T - h_T(x))^T Theta_T (z*_T - h_T(x))
    x_0 ~ N(m_0, P_0)

Every value here is immutable and validated at construction: a wrong shape,
a non-finite entry, an asymmetric or indefinite matrix or a bad horizon raises
``ValueError`` naming the argument, what was expected and what was received.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from . import _checks
from .gaussian import Gaussian

Array = np.ndarray

ALPHA_UPDATE_NAMES = ("fixed", "closed_form", "ratio_limited", "calibrated")
CONTROLLER_NAMES = ("open_loop", "feedback", "expert", "prior")


@dataclass(frozen=True)
class Settings:
    """Recommended solver settings of a task: what :class:`~i2c_fg.I2C` and its ``fit`` use for every
    argument they are not given (a description: no solver objects).

    inference: backend name; alpha: initial inverse temperature; alpha_update: one of
    ALPHA_UPDATE_NAMES; alpha_ratio: (lower, upper) bounds of alpha_new / alpha_old for
    "ratio_limited"; controller: one of CONTROLLER_NAMES; control_prior: None (N(0, I)), an open-loop
    Gaussian N(mu_u, Sigma_u) or a time-varying prior (a ``LinearGaussianPolicy``); stochastic: plan with
    the process noise (False: certainty equivalent); iterations, refine and polish: the phases of ``fit``.
    """

    inference: str = "cubature"
    alpha: float = 1.0
    alpha_update: str = "closed_form"
    alpha_ratio: tuple[float, float] = (0.99, 1.01)
    controller: str = "open_loop"
    control_prior: Any = None
    stochastic: bool = True
    iterations: int = 50
    refine: int = 0
    polish: int = 0

    def __post_init__(self) -> None:
        _checks.positive_float("alpha", self.alpha)
        if self.alpha_update not in ALPHA_UPDATE_NAMES:
            raise ValueError(f"alpha_update must be one of {ALPHA_UPDATE_NAMES}, got {self.alpha_update!r}")
        if self.controller not in CONTROLLER_NAMES:
            raise ValueError(f"controller must be one of {CONTROLLER_NAMES}, got {self.controller!r}")
        lower, upper = (_checks.positive_float("alpha_ratio", r) for r in self.alpha_ratio)
        if not lower <= 1.0 <= upper:
            raise ValueError(f"alpha_ratio must satisfy lower <= 1 <= upper, got {self.alpha_ratio}")
        if not isinstance(self.stochastic, bool):
            raise ValueError(f"stochastic must be True or False, got {self.stochastic!r}")
        _checks.positive_int("iterations", self.iterations)
        _checks.positive_int("refine", self.refine, minimum=0)
        _checks.positive_int("polish", self.polish, minimum=0)

    def replace(self, **changes) -> Settings:
        """A copy with some fields changed (unknown names raise)."""
        known = {f.name for f in fields(self)}
        unknown = set(changes) - known
        if unknown:
            raise ValueError(f"unknown settings {sorted(unknown)}; known: {sorted(known)}")
        return Settings(**{f.name: getattr(self, f.name) for f in fields(self)} | changes)


def _freeze(array: Array) -> Array:
    array = np.asarray(array)
    if array.flags.writeable and array.base is None:
        array.setflags(write=False)
    return array


def _time_length(*arrays: tuple[Array, int]) -> int | None:
    """The horizon implied by time-varying arrays: pairs (array, ndim when constant)."""
    lengths = {a.shape[0] for a, nd in arrays if a.ndim == nd + 1}
    if len(lengths) > 1:
        raise ValueError(f"time-varying arguments disagree on the horizon: leading axes {sorted(lengths)}")
    return lengths.pop() if lengths else None


def _stack(array: Array, ndim: int, horizon: int) -> Array:
    """Broadcast a constant array (ndim dims) to [horizon, ...]; time-varying ones pass."""
    return np.broadcast_to(array, (horizon, *array.shape)) if array.ndim == ndim else array


@dataclass(frozen=True)
class LinearDynamics:
    """Affine dynamics x_{t+1} = A_t x_t + B_t u_t + c_t + eta_t, eta_t ~ N(0, Sigma_eta,t).

    A: [dx, dx] or [T, dx, dx]; B: [dx, du] or [T, dx, du]; c: [dx] or [T, dx]
    (default 0); noise_cov: [dx, dx] or [T, dx, dx], PSD (default 0, deterministic).
    """

    A: Array
    B: Array
    c: Array | None = None
    noise_cov: Array | None = None

    def __post_init__(self) -> None:
        A = _checks.as_float_array("A", self.A)
        if A.ndim not in (2, 3) or A.shape[-1] != A.shape[-2]:
            raise ValueError(f"A must have shape [dx, dx] or [T, dx, dx], got shape {list(A.shape)}")
        dx = A.shape[-1]
        B = _checks.as_float_array("B", self.B)
        if B.ndim not in (2, 3) or B.shape[-2] != dx or B.shape[-1] < 1:
            raise ValueError(f"B must have shape [{dx}, du] or [T, {dx}, du] with du >= 1, got shape {list(B.shape)}")
        c = _checks.stacked("c", np.zeros(dx) if self.c is None else self.c, (dx,), None)
        noise = _checks.stacked("noise_cov", np.zeros((dx, dx)) if self.noise_cov is None else self.noise_cov,
                                (dx, dx), None)
        _checks.symmetric_psd("noise_cov", noise, definite=False)
        _time_length((A, 2), (B, 2), (c, 1), (noise, 2))
        for name, value in (("A", A), ("B", B), ("c", c), ("noise_cov", noise)):
            object.__setattr__(self, name, _freeze(value))

    #: Affine dynamics need no model Jacobian (their linear form is exact).
    jacobian = None

    @property
    def dim_x(self) -> int:
        return self.A.shape[-1]

    @property
    def dim_u(self) -> int:
        return self.B.shape[-1]

    @property
    def horizon(self) -> int | None:
        """The horizon of time-varying matrices, None when time-invariant."""
        return _time_length((self.A, 2), (self.B, 2), (self.c, 1), (self.noise_cov, 2))

    def affine(self, horizon: int) -> tuple[Array, Array]:
        """Time-stacked F = [A B] [T, dx, dx+du] and c [T, dx]."""
        A, B = _stack(self.A, 2, horizon), _stack(self.B, 2, horizon)
        return np.concatenate([A, B], axis=-1), np.ascontiguousarray(_stack(self.c, 1, horizon))

    def noise(self, horizon: int) -> Array:
        """Time-stacked Sigma_eta [T, dx, dx]."""
        return _stack(self.noise_cov, 2, horizon)

    def __call__(self, x: Array, u: Array, t: int = 0) -> Array:
        """Mean next state for a batch: x [N, dx], u [N, du] -> [N, dx]."""
        A = self.A[t] if self.A.ndim == 3 else self.A
        B = self.B[t] if self.B.ndim == 3 else self.B
        c = self.c[t] if self.c.ndim == 2 else self.c
        return x @ A.T + u @ B.T + c


@dataclass(frozen=True)
class FunctionDynamics:
    """Nonlinear dynamics x_{t+1} = f(x_t, u_t) + eta_t, eta_t ~ N(0, noise_cov).

    f: batched, f(x [N, dx], u [N, du]) -> [N, dx]; every inference backend
    calls it once per time step with all its points. The arrays x and u are the
    sweep's work space, refilled at the next step: f may return a new array or
    one of them, but must not keep them (copy what it keeps).
    jacobian: optional, jacobian(x [N, dx], u [N, du]) -> [N, dx, dx + du].
    noise_cov: [dx, dx] PSD (default 0).
    """

    f: Callable[[Array, Array], Array]
    dim_x: int
    dim_u: int
    noise_cov: Array | None = None
    jacobian: Callable[[Array, Array], Array] | None = None

    def __post_init__(self) -> None:
        if not callable(self.f):
            raise ValueError(f"f must be callable f(x [N, dx], u [N, du]) -> [N, dx], got {type(self.f).__name__}")
        if self.jacobian is not None and not callable(self.jacobian):
            raise ValueError(f"jacobian must be callable or None, got {type(self.jacobian).__name__}")
        dx = _checks.positive_int("dim_x", self.dim_x)
        du = _checks.positive_int("dim_u", self.dim_u)
        noise = _checks.stacked("noise_cov", np.zeros((dx, dx)) if self.noise_cov is None else self.noise_cov,
                                (dx, dx), None)
        _checks.symmetric_psd("noise_cov", noise, definite=False)
        object.__setattr__(self, "dim_x", dx)
        object.__setattr__(self, "dim_u", du)
        object.__setattr__(self, "noise_cov", _freeze(noise))

    @property
    def horizon(self) -> int | None:
        return self.noise_cov.shape[0] if self.noise_cov.ndim == 3 else None

    def affine(self, horizon: int) -> None:
        """Nonlinear: no exact affine form (inference backends linearise f)."""
        return None

    def noise(self, horizon: int) -> Array:
        return _stack(self.noise_cov, 2, horizon)

    def __call__(self, x: Array, u: Array, t: int = 0) -> Array:
        return self.f(x, u)


@dataclass(frozen=True)
class QuadraticCost:
    """C_t = (z*_t - h(x, u))^T Theta_t (z*_t - h(x, u)), C_T = (z*_T - h_T(x))^T Theta_T (...).

    target z*: [dz] or [T, dz]; weight Theta: [dz, dz] or [T, dz, dz], PSD.
    h: None for z = [x; u], else batched h(x [N, dx], u [N, du]) -> [N, dz].
    terminal_target [dzT], terminal_weight [dzT, dzT] PSD, both or neither;
    terminal_h: None for z_T = x, else batched h_T(x [N, dx]) -> [N, dzT].
    Like the dynamics' f, h must not keep its input arrays (the sweep's work space).
    """

    target: Array
    weight: Array
    h: Callable[[Array, Array], Array] | None = None
    terminal_target: Array | None = None
    terminal_weight: Array | None = None
    terminal_h: Callable[[Array], Array] | None = None

    def __post_init__(self) -> None:
        target = _checks.as_float_array("target", self.target)
        if target.ndim not in (1, 2) or target.shape[-1] < 1:
            raise ValueError(f"target must have shape [dz] or [T, dz], got shape {list(target.shape)}")
        dz = target.shape[-1]
        weight = _checks.stacked("weight", self.weight, (dz, dz), None)
        _checks.symmetric_psd("weight", weight, definite=False)
        _time_length((target, 1), (weight, 2))
        for name in ("h", "terminal_h"):
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise ValueError(f"{name} must be callable or None, got {type(value).__name__}")
        if (self.terminal_target is None) != (self.terminal_weight is None):
            raise ValueError("terminal_target and terminal_weight must be given together (or neither)")
        object.__setattr__(self, "target", _freeze(target))
        object.__setattr__(self, "weight", _freeze(weight))
        if self.terminal_target is not None:
            zT = _checks.vector("terminal_target", self.terminal_target)
            WT = _checks.as_float_array("terminal_weight", self.terminal_weight)
            if WT.shape != (zT.shape[0], zT.shape[0]):
                raise ValueError(f"terminal_weight must have shape [{zT.shape[0]}, {zT.shape[0]}] to match "
                                 f"terminal_target, got shape {list(WT.shape)}")
            _checks.symmetric_psd("terminal_weight", WT, definite=False)
            object.__setattr__(self, "terminal_target", _freeze(zT))
            object.__setattr__(self, "terminal_weight", _freeze(WT))
        if not np.any(weight) and (self.terminal_weight is None or not np.any(self.terminal_weight)):
            raise ValueError("the cost is zero everywhere: weight (and terminal_weight) are all zero; a step "
                             "with a zero weight is a step without cost, but some step must have one")

    @property
    def dim_z(self) -> int:
        return self.target.shape[-1]

    @property
    def has_terminal(self) -> bool:
        return self.terminal_target is not None

    @property
    def horizon(self) -> int | None:
        return _time_length((self.target, 1), (self.weight, 2))

    def targets(self, horizon: int) -> tuple[Array, Array]:
        """Time-stacked z* [T, dz] and Theta [T, dz, dz] (read-only; kept for the last horizon asked: EM's
        rollout monitor asks at every iteration)."""
        kept = self.__dict__.get("_targets")
        if kept is None or kept[0] != horizon:
            kept = (horizon, _stack(self.target, 1, horizon), _stack(self.weight, 2, horizon))
            object.__setattr__(self, "_targets", kept)
        return kept[1], kept[2]

    def features(self, x: Array, u: Array) -> Array:
        """z = h(x, u) for a batch: [N, dz]."""
        return np.concatenate([x, u], axis=-1) if self.h is None else self.h(x, u)

    def terminal_features(self, x: Array) -> Array:
        """z_T = h_T(x) for a batch: [N, dzT]."""
        return x if self.terminal_h is None else self.terminal_h(x)

    def stage(self, x: Array, u: Array, t: int) -> Array:
        """C_t for a batch: x [N, dx], u [N, du] -> [N]."""
        target = self.target[t] if self.target.ndim == 2 else self.target
        weight = self.weight[t] if self.weight.ndim == 3 else self.weight
        e = target - self.features(x, u)
        return np.einsum("ni,ij,nj->n", e, weight, e)

    def terminal(self, x: Array) -> Array:
        """C_T for a batch: x [N, dx] -> [N] (zeros without a terminal cost)."""
        if not self.has_terminal:
            return np.zeros(x.shape[0])
        e = self.terminal_target - self.terminal_features(x)
        return np.einsum("ni,ij,nj->n", e, self.terminal_weight, e)


@dataclass(frozen=True)
class MeasurementModel:
    """A sensor y_t = g(x_t) + zeta_t, zeta_t ~ N(0, noise_cov), for state estimation.

    g: batched g(x [N, dx]) -> [N, dim_y]; dim_y; noise_cov: [dim_y, dim_y] symmetric positive definite;
    jacobian: optional batched dg/dx (x [N, dx]) -> [N, dim_y, dx].
    """

    g: Callable[[Array], Array]
    dim_y: int
    noise_cov: Array
    jacobian: Callable[[Array], Array] | None = None

    def __post_init__(self) -> None:
        if not callable(self.g):
            raise ValueError(f"g must be callable g(x [N, dx]) -> [N, dim_y], got {type(self.g).__name__}")
        if self.jacobian is not None and not callable(self.jacobian):
            raise ValueError(f"jacobian must be callable or None, got {type(self.jacobian).__name__}")
        dy = _checks.positive_int("dim_y", self.dim_y)
        noise = _checks.as_float_array("noise_cov", self.noise_cov)
        if noise.shape != (dy, dy):
            raise ValueError(f"noise_cov must have shape [{dy}, {dy}], got shape {list(noise.shape)}")
        _checks.symmetric_psd("noise_cov", noise, definite=True)
        object.__setattr__(self, "dim_y", dy)
        object.__setattr__(self, "noise_cov", _freeze(noise))

    def __call__(self, x: Array) -> Array:
        return self.g(x)


@dataclass(frozen=True)
class Task:
    """A finite-horizon stochastic optimal control problem.

    dynamics: LinearDynamics or FunctionDynamics; cost: QuadraticCost;
    x0: Gaussian initial state (covariance positive definite); horizon: T >= 1;
    name: for display; settings: recommended solver settings (:class:`Settings`), used for every
    argument of :class:`~i2c_fg.I2C` and its ``fit`` that is not given;
    action_limits: (low [du], high [du]) that the dynamics saturate the applied
    action to (the cost sees the commanded action), or None; dt: the time step in
    seconds (for plots; 1.0 for discrete-time tasks); params: the physical parameter
    object of a simulated system (``i2c_fg.plant.make_plant(task)`` builds its plant from it);
    measurement: the sensor model of a partially observed task (:class:`MeasurementModel`), or None;
    terminal_distribution: covariance control's target N(mu*, Sigma*) for x_T (a Gaussian, Sigma*
    positive definite, Sigma* - Sigma_eta,T-1 PSD: the existence condition), exclusive with a terminal
    cost; the stage cost may be control-only (minimum energy).
    """

    dynamics: LinearDynamics | FunctionDynamics
    cost: QuadraticCost
    x0: Gaussian
    horizon: int
    name: str = field(default="task", compare=False)
    settings: Settings = field(default_factory=Settings, compare=False)
    action_limits: tuple[Array, Array] | None = None
    dt: float = 1.0
    params: Any = field(default=None, compare=False)
    success: Callable[[Array], bool] | None = field(default=None, compare=False)
    state_names: tuple[str, ...] | None = field(default=None, compare=False)
    action_names: tuple[str, ...] | None = field(default=None, compare=False)
    measurement: MeasurementModel | None = field(default=None, compare=False)
    terminal_distribution: Gaussian | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.settings, Settings):
            raise ValueError(f"settings must be an i2c_fg.Settings, got {type(self.settings).__name__}")
        object.__setattr__(self, "dt", _checks.positive_float("dt", self.dt))
        if self.action_limits is not None:
            low, high = self.action_limits
            low = _checks.vector("action_limits low", low, self.dynamics.dim_u)
            high = _checks.vector("action_limits high", high, self.dynamics.dim_u)
            if np.any(low >= high):
                raise ValueError(f"action_limits must have low < high, got low={low}, high={high}")
            object.__setattr__(self, "action_limits", (low, high))
        T = _checks.positive_int("horizon", self.horizon)
        object.__setattr__(self, "horizon", T)
        if not isinstance(self.x0, Gaussian):
            raise ValueError(f"x0 must be an i2c_fg.Gaussian, got {type(self.x0).__name__}")
        dx, du = self.dynamics.dim_x, self.dynamics.dim_u
        if self.x0.dim != dx:
            raise ValueError(f"x0 must have dimension {dx} (the dynamics' dim_x), got {self.x0.dim}")
        _checks.symmetric_psd("x0 cov", self.x0.cov, definite=True)
        for owner, implied in (("dynamics'", self.dynamics.horizon), ("cost's", self.cost.horizon)):
            if implied is not None and implied != T:
                raise ValueError(f"the {owner} time-varying arrays have {implied} steps, expected horizon={T}")
        if self.measurement is not None:
            if not isinstance(self.measurement, MeasurementModel):
                raise ValueError(f"measurement must be an i2c_fg.MeasurementModel, got "
                                 f"{type(self.measurement).__name__}")
            _probe("measurement g", self.measurement(self.x0.mean[None, :]), (1, self.measurement.dim_y))
        probe_x, probe_u = self.x0.mean[None, :], np.zeros((1, du))
        _probe("dynamics f", self.dynamics(probe_x, probe_u, 0), (1, dx))
        if self.dynamics.jacobian is not None:
            _probe("dynamics jacobian", self.dynamics.jacobian(probe_x, probe_u), (1, dx, dx + du),
                   "[N, dx, dx + du]")
        dz = self.cost.dim_z
        if self.cost.h is None and dz != dx + du:
            raise ValueError(f"target must have dz = dx + du = {dx + du} when h is None (z = [x; u]), got {dz}")
        _probe("cost h", self.cost.features(probe_x, probe_u), (1, dz))
        if self.cost.has_terminal:
            dzT = self.cost.terminal_target.shape[0]
            if self.cost.terminal_h is None and dzT != dx:
                raise ValueError(f"terminal_target must have dimension dx = {dx} when terminal_h is None, got {dzT}")
            _probe("cost terminal_h", self.cost.terminal_features(probe_x), (1, dzT))
        if self.terminal_distribution is not None:
            self._check_terminal_distribution()

    def _check_terminal_distribution(self) -> None:
        target, dx = self.terminal_distribution, self.dynamics.dim_x
        if not isinstance(target, Gaussian):
            raise ValueError(f"terminal_distribution must be an i2c_fg.Gaussian N(mu*, Sigma*), got "
                             f"{type(target).__name__}")
        if target.dim != dx:
            raise ValueError(f"terminal_distribution must have dimension dx = {dx}, got {target.dim}")
        _checks.symmetric_psd("terminal_distribution cov", target.cov, definite=True)
        if self.cost.has_terminal:
            raise ValueError("terminal_distribution and a terminal cost (cost.terminal_target) are exclusive: "
                             "the terminal distribution replaces the terminal cost; give one of them")
        noise = np.asarray(self.dynamics.noise(self.horizon))[-1]
        gap = float(np.min(np.linalg.eigvalsh(target.cov - noise)))
        if gap < -_checks.PSD_TOL * max(1.0, float(np.max(np.abs(target.cov)))):
            raise ValueError(f"terminal_distribution cov must be at least the last step's process noise "
                             f"(Sigma* - Sigma_eta PSD, the existence condition), got min eigenvalue of "
                             f"Sigma* - Sigma_eta = {gap:.3g}")

    def saturate(self, u: Array) -> Array:
        """The applied action: u [N, du] clipped to ``action_limits`` (unchanged without limits)."""
        if self.action_limits is None:
            return u
        return np.clip(u, self.action_limits[0], self.action_limits[1])

    def transition(self, x: Array, u: Array, t: int = 0) -> Array:
        """Mean next state f_t(x, sat(u)) for a batch x [N, dx], u [N, du] -> [N, dx]: the action is
        saturated to ``action_limits`` first, so every user of the task (inference, rollouts,
        baselines) applies the same action whatever its dynamics function does with limits."""
        return self.dynamics(x, self.saturate(u), t)

    @property
    def dim_x(self) -> int:
        return self.dynamics.dim_x

    @property
    def dim_u(self) -> int:
        return self.dynamics.dim_u

    def trajectory_cost(self, x: Array, u: Array) -> Array:
        """Per-step costs of state and action trajectories.

        x: [T+1, dx] or [N, T+1, dx]; u: [T, du] or [N, T, du]. Returns [T+1]
        (or [N, T+1]): C_0 .. C_{T-1}, then C_T.
        """
        x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
        single = x.ndim == 2
        if single:
            x, u = x[None], u[None]
        costs = np.empty((x.shape[0], self.horizon + 1))
        for t in range(self.horizon):
            costs[:, t] = self.cost.stage(x[:, t], u[:, t], t)
        costs[:, -1] = self.cost.terminal(x[:, -1])
        return costs[0] if single else costs


def _probe(name: str, value: Array, shape: tuple[int, ...], symbols: str | None = None) -> None:
    """Check a model function's value at the initial state (a batch of one) has ``shape`` (its shape for N rows
    in ``symbols``, when given) and is finite."""
    value = np.asarray(value)
    if value.shape != shape:
        expected = f"{symbols} = {list(shape)}" if symbols is not None else f"{list(shape)}"
        raise ValueError(f"{name} must return shape {expected} for a batch of one, got shape {list(value.shape)}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} returned non-finite values at the initial state: {value.ravel()}")
