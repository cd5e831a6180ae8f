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

from . import _checks, kernels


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

    @classmethod
    def _of(cls, mean: np.ndarray, cov: np.ndarray) -> Gaussian:
        """The Gaussian of arrays the library computed (float64, C-contiguous, writeable, mean [n], cov
        [n, n], given up by the caller): the constructor's checks in one compiled pass when cov is positive
        definite (else the constructor runs: a semi-definite cov passes, anything else raises its error)."""
        if not kernels.all_valid(mean, mean[:0], cov[None], _checks.SYMMETRY_TOL):
            return cls(mean, cov)
        gaussian = object.__new__(cls)
        cov = kernels.symmetrize(cov)  # in place (the caller gave it up): the constructor's symmetrize, compiled
        mean.setflags(write=False)
        cov.setflags(write=False)
        object.__setattr__(gaussian, "mean", mean)
        object.__setattr__(gaussian, "cov", cov)
        return gaussian

    @property
    def dim(self) -> int:
        return self.mean.shape[0]

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` samples, [size, n], through an eigen-factor (valid for singular cov)."""
        root, _ = psd_root(self.cov)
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


#: Eigenvalues of a PSD matrix at or below this fraction of its largest count as zero when its rank is
#: revealed (cost weights, factor covariances). Random rank-deficient weights formed as sums of outer
#: products sit at ~1e-17 relative; genuine directions of the built-in tasks at >= 1e-4.
RANK_TOL = 1e-10


def psd_root(S: np.ndarray, tol: float = RANK_TOL) -> tuple[np.ndarray, int]:
    """A square root of a PSD matrix S [n, n] and its rank: (L [n, n], r) with L L^T = S.

    The lower Cholesky factor when S is positive definite with all eigenvalues above
    ``tol`` x the largest; otherwise the eigen-root V sqrt(Lambda) whose first n - r
    columns (the directions at or below the tolerance) are exactly zero. The one PSD
    square root of the library: sampling, sigma points, whitening and ranks use it.
    """
    lam, V = np.linalg.eigh(symmetrize(S))
    top = float(lam[-1]) if lam.size else 0.0
    if top <= 0.0:
        return np.zeros_like(S), 0
    keep = lam > tol * top
    rank = int(keep.sum())
    if rank == S.shape[0]:
        L, info = lapack.dpotrf(S, lower=1, clean=1)
        if info == 0:
            return L, rank
    lam = np.where(keep, lam, 0.0)
    return V * np.sqrt(lam), rank


class Whitener(NamedTuple):
    """A factor E [r, n] with E^T E = W for a PSD weight W [n, n], r = rank W (revealed by eigenvalues).

    log_pdet is log of the product of E's nonzero singular values, i.e.
    0.5 * log pdet(W); it converts densities of E z back to densities of z.
    """

    E: np.ndarray
    log_pdet: float


def whitener(W: np.ndarray, tol: float = RANK_TOL) -> Whitener:
    """Whitening factor of a PSD weight: diag(sqrt(lambda)) V^T over the eigenpairs above ``tol`` x the
    largest eigenvalue, so the row count is the numerical rank (a Cholesky that succeeds on a singular W
    would overstate it). A zero W has rank 0: no rows."""
    n = W.shape[0]
    lam, V = np.linalg.eigh(symmetrize(W))
    top = float(lam[-1]) if lam.size else 0.0
    keep = lam > tol * top if top > 0.0 else np.zeros(n, dtype=bool)
    E = np.sqrt(lam[keep])[:, None] * V[:, keep].T
    return Whitener(np.ascontiguousarray(E.reshape(-1, n)), float(0.5 * np.sum(np.log(lam[keep]))))


class LinearGaussian(NamedTuple):
    """The linear Gaussian factor form y = H v + b + N(0, Omega); fields single or time-stacked (time first).

    H: [..., dy, dv]; b: [..., dy]; Omega: [..., dy, dy] (PSD). Every factor of the graph, and every
    statistical linearisation, is one of these.
    """

    H: np.ndarray
    b: np.ndarray
    Omega: np.ndarray


def linear_from_moments(mu_y: np.ndarray, S_y: np.ndarray, C_xy: np.ndarray, m: np.ndarray,
                        P: np.ndarray) -> LinearGaussian:
    """The statistical linearisation reproducing moments of y = g(x) under N(m, P):

        H = C_xy^T P^-1,   b = mu_y - H m,   Omega = S_y - H P H^T  (= S_y - H C_xy)

    for one step or a stack over time: mu_y [..., dy], S_y [..., dy, dy], C_xy [..., dx, dy],
    m [..., dx], P [..., dx, dx] positive definite (raises NotPositiveDefinite otherwise).
    """
    HT = psd_solve(P, C_xy) if P.ndim == 2 else psd_solve_batched(P, C_xy)
    H = np.ascontiguousarray(np.swapaxes(HT, -1, -2))
    Omega = symmetrize(S_y - H @ C_xy)
    return LinearGaussian(H, mu_y - np.einsum("...ij,...j->...i", H, m), Omega)


class NumericalError(RuntimeError):
    """Numerical trouble during a solve: a covariance lost definiteness or a value became non-finite.

    iteration (1-based, as the progress lines count), phase (the phase of ``I2C.fit`` it belongs to: "em",
    "refine" or "polish"; None: "em") and time_step say where; in an MPC episode control_step is the
    episode's step whose planning failed, phase "warm start" when it was the warm start, and time_step the
    step within its window. result holds the best result reached before the failure by the EM objective
    (an :class:`~i2c_fg.em.I2CResult`), or None.
    """

    def __init__(self, message: str, time_step: int | None = None, iteration: int | None = None,
                 result=None, phase: str | None = None, control_step: int | None = None) -> None:
        self.detail = message
        self.time_step = time_step
        self.iteration = iteration
        self.result = result
        self.phase = phase
        self.control_step = control_step
        super().__init__(self._text())

    def _text(self) -> str:
        where = []
        if self.control_step is not None:
            where.append(f"MPC control step {self.control_step}")
            if self.phase is not None:
                where.append(self.phase)
        if self.iteration is not None:
            where.append(fit_location(self.iteration, self.phase))
        if self.time_step is not None:
            where.append(f"{'window step' if self.control_step is not None else 'time step'} {self.time_step}")
        return f"{self.detail} ({', '.join(where)})" if where else self.detail

    def at_iteration(self, iteration: int, result=None, phase: str | None = None) -> NumericalError:
        """The same error, located at an iteration of ``fit`` (in ``phase``) and carrying the best result so far."""
        return NumericalError(self.detail, self.time_step, iteration, result, phase)

    def at_control_step(self, control_step: int, phase: str | None = None) -> NumericalError:
        """The same error, located at an MPC episode's control step (its time step is the window's)."""
        return NumericalError(self.detail, self.time_step, None, self.result, phase, control_step)


def fit_location(iteration: int, phase: str | None = None) -> str:
    """Where in ``I2C.fit`` an iteration is, as messages say it: "EM iteration 3", "polish phase, iteration 21"."""
    if phase is None or phase == "em":
        return f"EM iteration {iteration}"
    return f"{phase} phase, iteration {iteration}"
