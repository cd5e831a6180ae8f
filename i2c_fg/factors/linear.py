"""Linear Gaussian factors and their conversion to whitened GTSAM factors.

A linearised factor states y = H tau + b + N(0, Omega). As a GTSAM factor its
residual sum_i A_i v_i - rhs has covariance Sigma; GTSAM 4.3's linear factors
take only diagonal noise models, so the rows are pre-whitened with L^-1
(Sigma = L L^T, so (L^-1)^T L^-1 = Sigma^-1) and given a unit model. A
singular Sigma (deterministic dynamics) is rotated onto its eigenvectors
instead, and its zero directions become hard constraints
(``noiseModel.Constrained``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import gtsam
import numpy as np
from scipy.linalg import lapack, solve_triangular

#: Eigenvalues of a factor covariance below this fraction of its largest are
#: treated as exactly zero (hard constraints) when the covariance is singular.
CONSTRAINT_TOL = 1e-14


class LinearGaussian(NamedTuple):
    """y = H tau + b + N(0, Omega); fields single or time-stacked (time first).

    H: [..., dy, dtau]; b: [..., dy]; Omega: [..., dy, dy] (PSD).
    """

    H: np.ndarray
    b: np.ndarray
    Omega: np.ndarray


def jacobian_factor(keys: Sequence[int], blocks: Sequence[np.ndarray], rhs: np.ndarray,
                    cov: np.ndarray) -> gtsam.JacobianFactor:
    """The factor ||sum_i A_i v_i - rhs||^2 with residual covariance ``cov``, whitened.

    keys: up to three GTSAM keys; blocks: their matrices A_i [m, n_i]; rhs [m]; cov [m, m] PSD.
    """
    m = rhs.shape[0]
    L, info = lapack.dpotrf(cov, lower=1, clean=1)
    if info == 0:
        blocks = [solve_triangular(L, A, lower=True) for A in blocks]
        rhs = solve_triangular(L, rhs, lower=True)
        model = gtsam.noiseModel.Unit.Create(m)
    else:
        lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
        lam[lam < CONSTRAINT_TOL * max(1.0, float(np.max(lam)))] = 0.0
        blocks = [V.T @ A for A in blocks]
        rhs = V.T @ rhs
        model = gtsam.noiseModel.Constrained.MixedSigmas(1000.0, np.sqrt(lam))  # mu: GTSAM default penalty
    args: list = []
    for key, A in zip(keys, blocks):
        args += [key, np.asarray(A, dtype=np.float64)]
    return gtsam.JacobianFactor(*args, np.asarray(rhs, dtype=np.float64), model)


class WhitenedMeasurement(NamedTuple):
    """Cost pseudo-measurements in whitened coordinates, for T steps.

    With E_t^T E_t = Theta_t, the cost likelihood exp(-alpha C_t / 2) is the
    measurement y*_t = E_t z*_t = E_t h_t(v) + N(0, I / alpha), which stays well
    defined when Theta_t is only semi-definite (E_t then has rank(Theta_t) rows;
    steps of lower rank than the largest are padded with zero rows).

    E: [T, r, dz]; target: y* [T, r]; rank: [T] (rows that count);
    log_pdet: [T], 0.5 log pdet(Theta_t), which turns densities of E z back into densities of z.
    """

    E: np.ndarray
    target: np.ndarray
    rank: np.ndarray
    log_pdet: np.ndarray

    @classmethod
    def from_weights(cls, targets: np.ndarray, weights: np.ndarray) -> WhitenedMeasurement:
        """targets z* [T, dz], weights Theta [T, dz, dz] (PSD)."""
        from ..gaussian import whitener

        T, dz = targets.shape
        if T > 1 and np.all(weights == weights[0]):
            factors = [whitener(weights[0])] * T
        else:
            factors = [whitener(W) for W in weights]
        rank = np.array([f.E.shape[0] for f in factors], dtype=int)
        r = int(rank.max(initial=0))
        E = np.zeros((T, r, dz))
        for t, f in enumerate(factors):
            E[t, : rank[t]] = f.E
        target = np.einsum("trz,tz->tr", E, targets)
        return cls(E, target, rank, np.array([f.log_pdet for f in factors]))

    def expected_cost(self, lin: LinearGaussian, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """E ||y* - y||^2 with y = H v + b + N(0, Omega), v ~ N(mean, cov), over all T steps.

        lin: time-stacked; mean [T, n]; cov [T, n, n]. Returns [T] (cost units, no 1/2).
        """
        e = self.target - np.einsum("tij,tj->ti", lin.H, mean) - lin.b
        HP = np.einsum("tij,tjk->tik", lin.H, cov)
        spread = np.einsum("tik,tik->t", HP, lin.H) + np.trace(lin.Omega, axis1=1, axis2=2)
        return np.einsum("ti,ti->t", e, e) + spread
