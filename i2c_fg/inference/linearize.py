"""Linearisation: y ~ g(m) + J (x - m), so mu_y = g(m), S_y = J P J^T, C_xy = P J^T.

J is the Jacobian at the mean: the model's own (the ``jacobian`` argument of
``moments``, passed by factors whose model supplies one), else central finite
differences, evaluated with g(m) in one batched
call of 2d + 1 points with steps h_i = step * max(1, |m_i|).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .quadrature import evaluate


@dataclass(frozen=True)
class Linearize:
    """First-order (extended-Kalman) moment matching."""

    step: float = 1e-5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.step) and self.step > 0):
            raise ValueError(f"Linearize step must be > 0, got {self.step!r}")

    def rule(self, d: int) -> None:
        """Not a point-set backend."""
        return None

    def moments(self, g, m, P, jacobian: Callable[[np.ndarray], np.ndarray] | None = None):
        """mu = g(m), S = J P J^T, C = P J^T with J the given jacobian at m or finite differences."""
        jac = jacobian
        d = m.shape[0]
        if jac is not None:
            mu = evaluate(g, m[None])[0]
            J = np.asarray(jac(m[None]), dtype=np.float64).reshape(mu.shape[0], d)
        else:
            h = self.step * np.maximum(1.0, np.abs(m))
            X = np.vstack([m, m + np.diag(h), m - np.diag(h)])
            Y = evaluate(g, X)
            mu = Y[0]
            J = ((Y[1: d + 1] - Y[d + 1:]) / (2.0 * h[:, None])).T
        PJ = P @ J.T
        return mu, 0.5 * (J @ PJ + (J @ PJ).T), PJ
