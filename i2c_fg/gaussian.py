"""Gaussian value type and the positive-definite linear algebra the recursions use.

All solves with covariance matrices go through a Cholesky factorisation
(LAPACK ``potrf`` / ``potrs`` called directly, which costs ~1.5 us per call for
the small matrices of a time step, against ~14 us for ``scipy.linalg.cho_solve``).
A failed factorisation is reported as :class:`NotPositiveDefinite`; nothing
here adds jitter silently.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import lapack

from . import _checks


class NotPositiveDefinite(np.linalg.LinAlgError):
    """A matrix that must be positive definite is not (its Cholesky factorisation failed)."""


@dataclass(frozen=True)
class Gaussian:
    """A multivariate normal N(mean, cov).

    mean: [n]; cov: [n, n], symmetric positive semi-definite.
    """

    mean: np.ndarray
    cov: np.ndarray

    def __post_init__(self) -> None:
        mean = _checks.vector("Gaussian mean", self.mean)
        cov = _checks.as_float_array("Gaussian cov", self.cov)
        n = mean.shape[0]
        if cov.shape != (n, n):
            raise ValueError(f"Gaussian cov must have shape [{n}, {n}] to match the mean, got shape {list(cov.shape)}")
        _checks.symmetric_psd("Gaussian cov", cov, definite=False)
        mean.setflags(write=False)
        cov = symmetrize(cov)
        cov.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)

    @property
    def dim(self) -> int:
        return self.mean.shape[0]

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` samples, [size, n], through an eigen-factor (valid for singular cov)."""
        w, V = np.linalg.eigh(self.cov)
        root = V * np.sqrt(np.clip(w, 0.0, None))
        return self.mean + rng.standard_normal((size, self.dim)) @ root.T


def symmetrize(M: np.ndarray) -> np.ndarray:
    """(M + M^T) / 2 over the last two axes."""
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def cholesky(S: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of one symmetric positive definite matrix [n, n]."""
    L, info = lapack.dpotrf(S, lower=1, clean=1)
    if info != 0:
        raise NotPositiveDefinite(f"matrix is not positive definite (leading minor {info} of {S.shape[0]} failed)")
    return L


def cho_solve(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """S^-1 B given the lower Cholesky factor L of S; B is [n] or [n, m]."""
    X, info = lapack.dpotrs(L, B, lower=1)
    if info != 0:  # pragma: no cover - only on malformed arguments
        raise ValueError(f"potrs failed with info={info}")
    return X


def psd_solve(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """S^-1 B for a symmetric positive definite S [n, n] (no explicit inverse)."""
    return cho_solve(cholesky(S), B)


def psd_solve_batched(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """S_t^-1 B_t over a leading batch axis: S [T, n, n], B [T, n, m].

    Factorises every S_t by Cholesky (raising :class:`NotPositiveDefinite`
    with the first failing index) and solves the two triangular systems.
    """
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        bad = next(t for t in range(S.shape[0]) if lapack.dpotrf(S[t], lower=1)[1] != 0)
        error = NotPositiveDefinite(f"matrix {bad} of the batch is not positive definite")
        error.index = bad
        raise error from None
    Y = np.linalg.solve(L, B)
    return np.linalg.solve(np.swapaxes(L, -1, -2), Y)


class Whitener(NamedTuple):
    """A factor E [r, n] with E^T E = W for a PSD weight W [n, n], r = rank W.

    log_pdet is log of the product of E's nonzero singular values, i.e.
    0.5 * log pdet(W); it converts densities of E z back to densities of z.
    """

    E: np.ndarray
    log_pdet: float


def whitener(W: np.ndarray, rank_tol: float = 1e-12) -> Whitener:
    """Whitening factor of a PSD weight: the upper Cholesky factor when W is
    positive definite, otherwise diag(sqrt(lambda)) V^T over its positive eigenpairs."""
    n = W.shape[0]
    L, info = lapack.dpotrf(W, lower=1, clean=1)
    if info == 0:
        return Whitener(np.ascontiguousarray(L.T), float(np.sum(np.log(np.diag(L)))))
    lam, V = np.linalg.eigh(W)
    keep = lam > rank_tol * max(1.0, float(np.max(np.abs(lam), initial=0.0)))
    E = np.sqrt(lam[keep])[:, None] * V[:, keep].T
    log_pdet = float(0.5 * np.sum(np.log(lam[keep])))
    return Whitener(np.ascontiguousarray(E.reshape(-1, n)), log_pdet)


class NumericalError(RuntimeError):
    """Numerical trouble during a solve: a covariance lost definiteness or a value became non-finite.

    iteration and time_step say where; result holds the best result reached
    before the failure (an :class:`~i2c_fg.em.I2CResult`) when there is one.
    """

    def __init__(self, message: str, time_step: int | None = None, iteration: int | None = None,
                 result=None) -> None:
        self.detail = message
        self.time_step = time_step
        self.iteration = iteration
        self.result = result
        super().__init__(self._text())

    def _text(self) -> str:
        where = []
        if self.iteration is not None:
            where.append(f"EM iteration {self.iteration}")
        if self.time_step is not None:
            where.append(f"time step {self.time_step}")
        return f"{self.detail} ({', '.join(where)})" if where else self.detail

    def at_iteration(self, iteration: int, result=None) -> NumericalError:
        """The same error, located at an EM iteration and carrying the best result so far."""
        return NumericalError(self.detail, self.time_step, iteration, result)
