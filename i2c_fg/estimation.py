"""State estimation for model predictive control: a Gaussian (cubature by default) Kalman filter over a task's sensor.

The partially observed model (paper, "Integrating State Estimation and Control"):

    x_{t+1} = f_t(x_t, u_t) + eta_t,   eta_t ~ N(0, Sigma_eta)        (u_t: the applied action, a constant)
    y_t     = g(x_t) + zeta_t,         zeta_t ~ N(0, Sigma_zeta)

The belief of x_t is N(m_t, P_t). Each step is built from the E-step's typed steps, with the moments
(mu, S, C) of a function under the belief from any inference backend (cubature: 2 d points of weight
1 / (2 d); exact for affine functions):

    predict:  (mu, S, C) of f_t(., u_t) under N(m, P);    m- = mu,   P- = S + Sigma_eta      (estep.predict)
    update:   (y^, S_y, C) of g under N(m-, P-);  statistical linearisation H = C^T P-^-1,
              Omega = S_y - H P- H^T (g's moment-matching residual, projected onto the PSD cone);
              S = S_y + Sigma_zeta,   G = C S^-1 (Cholesky solve),   m = m- + G (y - y^)
    Joseph:   P = (I - G H) P- (I - G H)^T + G (Omega + Sigma_zeta) G^T

which equals P- - G S G^T in exact arithmetic but is a sum of PSD terms, so it cannot lose
definiteness by cancellation; it is then symmetrised. When P- is numerically singular (no process
noise and a degenerate belief) its Cholesky factorisation fails and P- + epsilon I is used instead,
epsilon = :data:`JITTER` x max(1, max_i P-_ii) (documented jitter, the only one). The order of one
control step is measure, update, plan, apply, step, predict: the first measurement updates the
initial belief (the original code skipped that update at t = 0).

A sensor is a :class:`~i2c_fg.problem.MeasurementModel` (``task.measurement``); its output size and its
noise are checked at the boundary, before any work.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np
from scipy.linalg import lapack

from . import _checks
from .estep import predict
from .gaussian import Gaussian, cho_solve, cholesky, symmetrize
from .inference import checked_moments, resolve

Array = np.ndarray

#: Relative jitter added to a singular predicted covariance before its Cholesky factorisation (see module docstring).
JITTER = 1e-12


def check_sensor(sensor, dim_x: int, probe: Array):
    """Validate a sensor y = g(x) + zeta against the state dimension, at a probe state [dx].

    sensor: an object with ``g`` (batched, [N, dx] -> [N, dim_y]), ``dim_y`` and ``noise_cov``
    [dim_y, dim_y] symmetric positive definite (a MeasurementModel). Raises ValueError naming what is wrong.
    """
    for name in ("g", "dim_y", "noise_cov"):
        if not hasattr(sensor, name):
            raise ValueError(f"sensor must be an i2c_fg.MeasurementModel (g, dim_y, noise_cov), got "
                             f"{type(sensor).__name__} without {name!r}")
    dy = _checks.positive_int("sensor dim_y", sensor.dim_y)
    noise = _checks.as_float_array("sensor noise_cov", sensor.noise_cov)
    if noise.shape != (dy, dy):
        raise ValueError(f"sensor noise_cov must have shape [{dy}, {dy}], got shape {list(noise.shape)}")
    _checks.symmetric_psd("sensor noise_cov", noise, definite=True)
    probe = _checks.vector("probe state", probe, dim_x)
    y = np.asarray(sensor.g(probe[None]))
    if y.shape != (1, dy):
        raise ValueError(f"sensor g must return shape [N, {dy}] (dim_y = {dy}) for states [N, {dim_x}], got "
                         f"shape {list(y.shape)} for N = 1")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"sensor g returned non-finite values at the probe state: {y.ravel()}")
    return sensor


def _psd_part(M: Array) -> Array:
    """The nearest PSD matrix (negative eigenvalues set to zero) of a symmetric M."""
    lam, V = np.linalg.eigh(symmetrize(M))
    if lam[0] >= 0.0:
        return symmetrize(M)
    return (V * np.maximum(lam, 0.0)) @ V.T


def _factor(P: Array) -> Array:
    """Lower Cholesky factor of a predicted covariance, with the documented jitter if it is singular."""
    L, info = lapack.dpotrf(P, lower=1, clean=1)
    if info == 0:
        return L
    return cholesky(P + JITTER * max(1.0, float(np.max(np.diag(P)))) * np.eye(P.shape[0]))


def _at_applied(jacobian, saturate, x: Array, u: Array) -> Array:
    """A model Jacobian evaluated at the saturated (applied) action."""
    return jacobian(x, saturate(u))


class FilterResult(NamedTuple):
    """Beliefs of a filtered sequence (time first): after the update with y_t, mean [T, dx], cov [T, dx, dx];
    the predictions before it, predicted_mean [T, dx], predicted_cov [T, dx, dx] (entry 0: the prior)."""

    mean: Array
    cov: Array
    predicted_mean: Array
    predicted_cov: Array


@dataclass(frozen=True)
class KalmanFilter:
    """The Gaussian filter of the module docstring.

    transition: the mean dynamics f_t(x [N, dx], u [N, du], t) -> [N, dx] (``task.transition``: the action
    saturated as the plant applies it); process_noise: Sigma_eta [dx, dx] or [T, dx, dx] (PSD); sensor: a
    MeasurementModel; backend: a moment-matching backend name or object ("cubature" by default; any
    registered one works); dim_x; probe: a state [dx] at which the sensor is checked; jacobian: optional
    batched d f / d [x, u] (x [N, dx], u [N, du]) -> [N, dx, dx+du] at the applied action, for backends that
    differentiate (the sensor's own ``jacobian`` is used likewise).
    """

    transition: Callable[[Array, Array, int], Array]
    process_noise: Array
    sensor: object
    dim_x: int
    backend: object = "cubature"
    probe: Array | None = None
    jacobian: Callable[[Array, Array], Array] | None = None

    def __post_init__(self) -> None:
        dx = _checks.positive_int("dim_x", self.dim_x)
        noise = _checks.as_float_array("process_noise", self.process_noise)
        if noise.shape[-2:] != (dx, dx) or noise.ndim not in (2, 3):
            raise ValueError(f"process_noise must have shape [{dx}, {dx}] or [T, {dx}, {dx}], got shape "
                             f"{list(noise.shape)}")
        _checks.symmetric_psd("process_noise", noise, definite=False)
        check_sensor(self.sensor, dx, np.zeros(dx) if self.probe is None else self.probe)
        object.__setattr__(self, "process_noise", noise)
        object.__setattr__(self, "backend", resolve(self.backend))
        object.__setattr__(self, "_zeta", np.array(self.sensor.noise_cov, dtype=np.float64))

    @classmethod
    def from_task(cls, task, sensor=None, backend: str | object = "cubature") -> KalmanFilter:
        """The filter of a task: its transition, process noise Sigma_eta and sensor (default ``task.measurement``)."""
        sensor = task.measurement if sensor is None else sensor
        if sensor is None:
            raise ValueError(f"task {task.name!r} has no measurement model: pass sensor= or use full observation")
        noise = np.asarray(task.dynamics.noise(task.horizon))
        noise = noise[0] if np.all(noise == noise[0]) else noise
        jacobian = task.dynamics.jacobian
        if jacobian is not None:
            jacobian = partial(_at_applied, jacobian, task.saturate)
        return cls(task.transition, noise, sensor, task.dim_x, backend, probe=task.x0.mean, jacobian=jacobian)

    def _eta(self, t: int) -> Array:
        noise = self.process_noise
        return noise if noise.ndim == 2 else noise[min(t, noise.shape[0] - 1)]

    def predict(self, belief: Gaussian, u: Array, t: int) -> Gaussian:
        """N(m-, P-) of x_{t+1} given the belief of x_t and the applied action u [du]."""
        u = np.atleast_1d(np.asarray(u, dtype=np.float64))
        f, jac, dx = self.transition, self.jacobian, self.dim_x

        def step(x: Array) -> Array:
            return f(x, np.broadcast_to(u, (x.shape[0], u.shape[0])), t)

        def step_jacobian(x: Array) -> Array:
            return np.asarray(jac(x, np.broadcast_to(u, (x.shape[0], u.shape[0]))))[:, :, :dx]

        moments = checked_moments(self.backend, step, belief.mean, belief.cov, "filter dynamics", t, dx,
                                  None if jac is None else step_jacobian)
        mean, cov, _ = predict(moments, self._eta(t))
        return Gaussian(mean, cov)

    def update(self, belief: Gaussian, y: Array) -> Gaussian:
        """N(m, P) after the measurement y [dim_y], in Joseph form (module docstring)."""
        y = _checks.vector("y", y, self.sensor.dim_y)
        m, P = belief.mean, belief.cov
        y_hat, S_y, C = checked_moments(self.backend, self.sensor.g, m, P, "sensor", 0, self.sensor.dim_y,
                                        getattr(self.sensor, "jacobian", None))
        H = cho_solve(_factor(P), C).T                     # C^T P^-1
        Omega = _psd_part(S_y - H @ C)                     # S_y - H P H^T, as H P = C^T
        S = S_y + self._zeta
        G = cho_solve(cholesky(S), C.T).T                  # C S^-1
        A = np.eye(self.dim_x) - G @ H
        cov = A @ P @ A.T + G @ (Omega + self._zeta) @ G.T
        return Gaussian(m + G @ (y - y_hat), symmetrize(cov))

    def run(self, prior: Gaussian, actions: Array, measurements: Array) -> FilterResult:
        """Filter a whole sequence: update with y_0, predict with u_0, update with y_1, ...

        prior: the belief of x_0 before y_0; actions [T-1, du] (applied); measurements [T, dim_y].
        """
        y = _checks.as_float_array("measurements", measurements)
        u = _checks.as_float_array("actions", actions)
        if y.ndim != 2 or u.ndim != 2 or u.shape[0] != y.shape[0] - 1:
            raise ValueError(f"measurements must be [T, dim_y] and actions [T-1, du], got shapes {list(y.shape)} "
                             f"and {list(u.shape)}")
        T, dx = y.shape[0], self.dim_x
        out = [np.empty((T, dx)), np.empty((T, dx, dx)), np.empty((T, dx)), np.empty((T, dx, dx))]
        belief = prior
        for t in range(T):
            out[2][t], out[3][t] = belief.mean, belief.cov
            belief = self.update(belief, y[t])
            out[0][t], out[1][t] = belief.mean, belief.cov
            if t < T - 1:
                belief = self.predict(belief, u[t], t)
        return FilterResult(*out)
