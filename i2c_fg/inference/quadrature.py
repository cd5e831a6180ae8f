"""Shared machinery of the point-set backends (cubature, unscented, Gauss-Hermite, Monte Carlo).

A rule is a set of unit points xi_i [n, d] with mean weights w_m and covariance
weights w_c. Under x ~ N(m, P) with P = L L^T the points are x_i = m + L xi_i, and

    mu_y = sum_i w_m,i y_i,   S_y = sum_i w_c,i (y_i - mu_y)(y_i - mu_y)^T,
    C_xy = sum_i w_c,i (x_i - m)(y_i - mu_y)^T,      y_i = g(x_i)  (one batched call)

with centred deviations (never E[yy^T] - mu mu^T). Any square root L serves:
the Cholesky factor when P is positive definite, otherwise the eigen-root
V sqrt(Lambda) of a positive semi-definite P (exact, no jitter needed).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.linalg import lapack

from .. import kernels
from ..gaussian import NumericalError, psd_root

#: Negative eigenvalues of a belief covariance down to this fraction of its
#: largest are treated as round-off and clipped when P is not positive definite.
PSD_CLIP_TOL = 1e-10


def sqrt_cov(P: np.ndarray) -> np.ndarray:
    """A square root L of P (L L^T = P): Cholesky, else the eigen-root of a PSD P."""
    L, info = lapack.dpotrf(P, lower=1, clean=1)
    if info == 0:
        return L
    if not np.all(np.isfinite(P)):
        raise NumericalError("belief covariance has non-finite entries")
    lam = np.linalg.eigvalsh(0.5 * (P + P.T))
    if lam[0] < -PSD_CLIP_TOL * max(float(np.max(np.abs(lam))), 1e-300):
        raise NumericalError(f"belief covariance is not positive semi-definite (min eigenvalue {lam[0]:.3g})")
    return psd_root(P)[0]


def evaluate(g: Callable[[np.ndarray], np.ndarray], X: np.ndarray) -> np.ndarray:
    """g on a batch of points with a shape and finiteness check."""
    Y = np.asarray(g(X), dtype=np.float64)
    if Y.ndim != 2 or Y.shape[0] != X.shape[0]:
        raise NumericalError(f"function returned shape {list(Y.shape)} for {X.shape[0]} points, "
                             f"expected [{X.shape[0]}, dy]")
    if not math.isfinite(float(Y.sum())):
        raise NumericalError(f"function returned non-finite values at {int(np.sum(~np.isfinite(Y).all(1)))} "
                             f"of {X.shape[0]} points")
    return Y


def weighted_moments(g: Callable[[np.ndarray], np.ndarray], m: np.ndarray, P: np.ndarray, xi: np.ndarray,
                     w_m: np.ndarray, w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moments of y = g(x), x ~ N(m, P), from unit points xi [n, d] and weights (module docstring)."""
    m = np.ascontiguousarray(m, dtype=np.float64)
    xi, w_m, w_c = (np.array(a, dtype=np.float64) for a in (xi, w_m, w_c))  # writeable: one kernel type
    R = np.ascontiguousarray(sqrt_cov(P))
    Y = np.ascontiguousarray(evaluate(g, kernels.points_from_root(m, R, xi)))
    mu, S, C, _ = kernels.weighted_moments(R, xi, Y, w_m, w_c)  # streamed: no [n, d, d] temporaries
    return mu, S, C


def batched_sqrt_cov(P: np.ndarray) -> np.ndarray:
    """Square roots of a stack of covariances [T, d, d] (Cholesky, eigen-root where that fails)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return np.stack([sqrt_cov(p) for p in P])


def expected_squared_distance(g_all: Callable[[np.ndarray], np.ndarray], target: np.ndarray, M: np.ndarray,
                              P: np.ndarray, xi: np.ndarray, w_m: np.ndarray, w_c: np.ndarray) -> np.ndarray:
    """E ||target_t - g_t(x)||^2 under x ~ N(M_t, P_t) for all t at once, = ||target_t - mu_t||^2 + tr S_t.

    g_all maps points [T, n, d] to [T, n, dy] in one call; target [T, dy]; M [T, d]; P [T, d, d].
    Holds [T, n, d] points at once: for large rules stream the steps instead (the E-step does).
    """
    X = M[:, None, :] + xi @ np.swapaxes(batched_sqrt_cov(P), 1, 2)
    Y = np.asarray(g_all(X), dtype=np.float64)
    del X
    if not math.isfinite(float(Y.sum())):
        bad = int(np.argmin(np.isfinite(Y).all(axis=(1, 2))))
        raise NumericalError("function returned non-finite values at the smoothed belief", time_step=bad)
    mu = np.einsum("n,tny->ty", w_m, Y)
    Y -= mu[:, None, :]
    e = target - mu
    return np.einsum("ty,ty->t", e, e) + np.einsum("n,tny,tny->t", w_c, Y, Y)
