"""Cost factors p(z*_t | x_t, u_t, alpha) = N(z*_t; h_t(x_t, u_t), (alpha Theta_t)^-1), and the terminal
cost p(z*_T | x_T, alpha) on X(T): measurements of known targets.

The likelihood is exp(-alpha C_t / 2). Held in whitened coordinates (see
:class:`~i2c_fg.factors.base.WhitenedMeasurement`): y*_t = E_t h_t(v) + N(0, I / alpha). With h = None
(z = [x; u], or z_T = x) the factor is exactly affine; otherwise it is moment-matched by the backend
at the forward belief. The terminal cost's update shapes the smoothed trajectory through the backward
pass in every backend (the original research code lost it in its quadrature path).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from gtsam.symbol_shorthand import U, X

from .. import kernels
from ..gaussian import LinearGaussian, NumericalError
from ..inference import checked_moments, statistical_linearization
from ..inference.quadrature import expected_squared_distance
from .base import Keys, WhitenedMeasurement, affine_at, step_index


@dataclass(frozen=True)
class CostFactor:
    """Cost measurements at ``steps``: on tau_t = [x_t; u_t] (stage costs) or on x_T (terminal cost).

    measurement: whitened targets and weights, one row block per step; h: None or batched
    h(v [N, n]) -> [N, dz] of the factor's input v (tau or x); dim_x: splits tau; on_state: the
    input is x alone; affine: the exact linear form when h is None; name: for messages; compiled: the
    task's h (h_T) when it is a numba function, for the compiled sweep, else None; model: the task's h(x, u)
    (h_T(x)) when it is not compiled, for the compiled sweep to call back, else None.
    """

    measurement: WhitenedMeasurement
    h: Callable[[np.ndarray], np.ndarray] | None
    steps: range | tuple[int, ...]
    dim_x: int
    on_state: bool
    affine: LinearGaussian | None
    name: str = "cost"
    compiled: object | None = None
    model: Callable | None = None
    kind: ClassVar[str] = "measurement"
    is_cost: ClassVar[bool] = True

    @classmethod
    def stage(cls, cost, horizon: int, dim_x: int, dim_u: int) -> CostFactor | None:
        """The T stage costs of a QuadraticCost (None when every weight is zero)."""
        targets, weights = cost.targets(horizon)
        m = WhitenedMeasurement.from_weights(np.asarray(targets), np.asarray(weights))
        if m.rows == 0:
            return None
        h = None if cost.h is None else (lambda tau, h=cost.h, dx=dim_x: h(tau[:, :dx], tau[:, dx:]))
        compiled = kernels.as_stage_function(cost.h) if kernels.is_compiled(cost.h) else None
        model = cost.h if compiled is None else None
        return cls(m, h, range(horizon), dim_x, False, _affine(m) if cost.h is None else None, "cost", compiled,
                   model)

    @classmethod
    def terminal(cls, cost, horizon: int, dim_x: int) -> CostFactor | None:
        """The terminal cost of a QuadraticCost on x_T (None without one, or with a zero weight)."""
        if not cost.has_terminal:
            return None
        m = WhitenedMeasurement.from_weights(cost.terminal_target[None], cost.terminal_weight[None])
        if m.rows == 0:
            return None
        affine = _affine(m) if cost.terminal_h is None else None
        compiled = kernels.as_state_function(cost.terminal_h) if kernels.is_compiled(cost.terminal_h) else None
        model = cost.terminal_h if compiled is None else None
        return cls(m, cost.terminal_h, (horizon,), dim_x, True, affine, "terminal cost", compiled, model)

    def keys(self, t: int) -> Keys:
        return Keys((X(t),) if self.on_state else (X(t), U(t)), None)

    def target(self, t: int) -> np.ndarray:
        return self.measurement.target[step_index(self, t)]

    def noise(self, t: int, alpha: float) -> np.ndarray:
        return np.eye(self.measurement.rows) / alpha

    @property
    def rank(self) -> int:
        """Cost dimensions over all steps (sum of rank Theta_t)."""
        return int(self.measurement.rank.sum())

    def log_normalizer(self, alpha: float) -> float:
        """What turns the whitened innovations' log density into log p(z* | alpha): adds
        sum_t 0.5 log pdet(Theta_t) (the Jacobian of z -> E z) and removes the zero padding rows of
        lower-rank steps (each contributed log N(0; 0, 1/alpha))."""
        log_pdet, padding = self._normalizer_terms
        return log_pdet + 0.5 * padding * (_LOG_2PI - np.log(alpha))

    @functools.cached_property
    def _normalizer_terms(self) -> tuple[float, int]:
        """(the steps' log pdet terms summed, the number of zero padding rows): the part of the log normalizer
        that does not depend on alpha (formed once; EM asks at every iteration)."""
        E = self.measurement.E
        return float(self.measurement.log_pdet.sum()), int(E.shape[0] * E.shape[1] - self.measurement.rank.sum())

    def function(self, t: int) -> Callable[[np.ndarray], np.ndarray]:
        """g(v [N, n]) = E_t h(v), the whitened measurement function of step t."""
        E, h = self.measurement.E[step_index(self, t)], self.h
        return lambda v: h(v) @ E.T

    def moments(self, t: int, mean: np.ndarray, cov: np.ndarray, backend):
        """(mu, S, C) of the whitened measurement of step t under N(mean, cov) of its input (nonlinear h)."""
        return checked_moments(backend, self.function(t), mean, cov, self.name, t, self.measurement.rows)

    def linear_at(self, t: int, mean: np.ndarray, cov: np.ndarray, backend) -> LinearGaussian:
        """(H, b, Omega) of step t at the belief N(mean, cov) of its input."""
        if self.affine is not None:
            return affine_at(self, t)
        return statistical_linearization(backend, self.function(t), mean, cov, self.name, t,
                                         self.measurement.rows)

    def expected_cost(self, mean: np.ndarray, cov: np.ndarray, backend) -> np.ndarray:
        """E_q[C_t] at every step under marginals N(mean_i, cov_i) of the input: [len(steps)] (no 1/2).
        With a point-set backend, mean [B, len(steps), n] and cov [B, len(steps), n, n] give the expected
        costs [B, len(steps)] of B graphs' marginals in the same one call of h."""
        m = self.measurement
        P, d = m.E.shape[0], mean.shape[-1]
        if mean.ndim not in (2, 3) or mean.shape[-2] != P or cov.shape != (*mean.shape, d):
            raise ValueError(f"{self.name} factor: expected costs need marginals mean [{P}, n] (or [B, {P}, n]) "
                             f"and cov [..., n, n], got {list(mean.shape)} and {list(cov.shape)}")
        rule = None if self.affine is not None else backend.rule(d)
        if mean.ndim == 3 and rule is None:
            raise ValueError(f"{self.name} factor: a leading batch axis needs a point-set backend")
        if self.affine is not None:
            return m.expected_cost(self.affine, mean, cov)
        if rule is not None:  # point-set backends: every step's points in one call of h
            M, C = mean.reshape(-1, d), cov.reshape(-1, d, d)
            X, info = kernels.marginal_points(M, C, rule[0])
            if info != 0:  # a marginal that is not positive definite: each graph's on its own, eigen-roots there
                if mean.ndim == 3:
                    return np.stack([self.expected_cost(mean[b], cov[b], backend) for b in range(len(mean))])
                return self._eigen_expected_cost(mean, cov, rule)
            Z = np.asarray(self.h(X), dtype=np.float64)
            if Z.shape != (X.shape[0], m.E.shape[2]):
                raise NumericalError(f"{self.name} factor: function returned shape {list(Z.shape)} for "
                                     f"{X.shape[0]} points, expected {[X.shape[0], m.E.shape[2]]}")
            costs, info = kernels.point_costs(Z, m.E, m.target, rule[1], rule[2])
            if info < 0:
                raise self._non_finite((-info - 1) % P)
            return costs.reshape(mean.shape[:-1])
        lins = [self.linear_at(t, mean[i], cov[i], backend) for i, t in enumerate(self.steps)]
        return m.expected_cost(LinearGaussian(*(np.stack(parts) for parts in zip(*lins))), mean, cov)

    def _eigen_expected_cost(self, mean: np.ndarray, cov: np.ndarray, rule) -> np.ndarray:
        """:meth:`expected_cost` of one graph's marginals, some not positive definite: points from eigen-roots."""
        E, h = self.measurement.E, self.h

        def g_all(V):
            S, n, d = V.shape
            Z = np.asarray(h(V.reshape(S * n, d)))
            return np.einsum("trz,tnz->tnr", E, Z.reshape(S, n, -1))

        try:
            return expected_squared_distance(g_all, self.measurement.target, mean, cov, *rule)
        except NumericalError as error:
            raise self._non_finite(error.time_step) from None

    def _non_finite(self, i: int) -> NumericalError:
        """The error of features that are not finite at the smoothed belief of the family's i-th step."""
        return NumericalError(f"{self.name} factor: function returned non-finite values at the smoothed belief",
                              time_step=int(self.steps[i]))


#: log(2 pi), as numpy gives it.
_LOG_2PI = np.log(2.0 * np.pi)


def _affine(m: WhitenedMeasurement) -> LinearGaussian:
    S, r, _ = m.E.shape
    return LinearGaussian(m.E, np.zeros((S, r)), np.zeros((S, r, r)))
