"""The factor protocol: every term of the i2c joint density is a family of factors over time.

    p(x_0) prod_t p(u_t | x_t) p(z*_t | x_t, u_t, alpha) p(x_{t+1} | x_t, u_t)  p(z*_T | x_T, alpha) ...

A family declares, per step t in ``steps``, its variables (``keys(t)``: the inputs, and the output
variable of a conditional or None for a measurement of a known value) and its linear Gaussian form
at a belief of the inputs,

    output = H input + b + N(0, Omega + noise(t, alpha))     (conditional: control prior, dynamics)
    target(t) = H input + b + N(0, Omega + noise(t, alpha))  (measurement: costs, sensors, x_0's prior)

exact and belief-free when the family is affine (``affine`` is its time-stacked form), otherwise
moment-matched by a backend (``moments``). ``kind`` names the E-step's typed step that consumes it
("initial", "control", "measurement", "dynamics"); a new kind of factor is a new family, and a new
kind of step only when its algebra is new. :func:`to_gtsam` exports any family's factor at t as a
whitened ``gtsam.JacobianFactor``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar, NamedTuple, Protocol

import gtsam
import numpy as np
from scipy.linalg import lapack, solve_triangular

from ..gaussian import RANK_TOL, LinearGaussian, whitener


class Keys(NamedTuple):
    """The variables of one factor: inputs (GTSAM keys, in the order of H's column blocks) and the
    output variable of a conditional (None for a measurement of a known target)."""

    inputs: tuple[int, ...]
    output: int | None


class FactorFamily(Protocol):
    """The protocol of factor families (module docstring)."""

    kind: ClassVar[str]
    is_cost: ClassVar[bool]  # a cost term (its expected value and rank enter the M-step)
    steps: range | tuple[int, ...]
    affine: LinearGaussian | None  # time-stacked over ``steps`` when the family is affine
    compiled: object | None  # a numba-compiled model function for the compiled sweep, or None

    def keys(self, t: int) -> Keys: ...

    def noise(self, t: int, alpha: float) -> np.ndarray: ...


def step_index(family, t: int) -> int:
    """Position of step t in a family's time-stacked arrays."""
    return t - family.steps[0]


def affine_at(family, t: int) -> LinearGaussian:
    """The exact linear form of an affine family at step t."""
    i = step_index(family, t)
    return LinearGaussian(family.affine.H[i], family.affine.b[i], family.affine.Omega[i])


def jacobian_factor(keys: Sequence[int], blocks: Sequence[np.ndarray], rhs: np.ndarray,
                    cov: np.ndarray) -> gtsam.JacobianFactor:
    """The factor ||sum_i A_i v_i - rhs||^2 with residual covariance ``cov``, whitened.

    GTSAM 4.3's linear factors take only diagonal noise models, so the rows are pre-whitened with
    L^-1 (cov = L L^T) and given a unit model. A singular cov (deterministic dynamics) is rotated
    onto its eigenvectors instead, and its zero directions (eigenvalues at or below RANK_TOL x the
    largest) become hard constraints (``noiseModel.Constrained``).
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
        lam[lam <= RANK_TOL * max(1.0, float(np.max(lam)))] = 0.0
        blocks = [V.T @ A for A in blocks]
        rhs = V.T @ rhs
        model = gtsam.noiseModel.Constrained.MixedSigmas(1000.0, np.sqrt(lam))  # mu: GTSAM's default penalty
    args: list = []
    for key, A in zip(keys, blocks):
        args += [key, np.ascontiguousarray(A, dtype=np.float64)]
    return gtsam.JacobianFactor(*args, np.asarray(rhs, dtype=np.float64), model)


def to_gtsam(family, t: int, lin: LinearGaussian, alpha: float, dims: dict[int, int]) -> gtsam.JacobianFactor:
    """Any family's factor at step t, linear form ``lin``, as a whitened GTSAM factor.

    A conditional output = H input + b + noise becomes I output - H input = b; a measurement
    target = H input + b + noise becomes H input = target - b. dims: key -> dimension.
    """
    keys = family.keys(t)
    blocks, col = [], 0
    for key in keys.inputs:
        blocks.append(lin.H[:, col: col + dims[key]])
        col += dims[key]
    cov = lin.Omega + family.noise(t, alpha)
    if keys.output is None:
        return jacobian_factor(keys.inputs, blocks, family.target(t) - lin.b, cov)
    n = lin.b.shape[0]
    return jacobian_factor((*keys.inputs, keys.output), [-A for A in blocks] + [np.eye(n)], lin.b, cov)


class WhitenedMeasurement(NamedTuple):
    """Cost pseudo-measurements in whitened coordinates, for T steps.

    With E_t^T E_t = Theta_t, the cost likelihood exp(-alpha C_t / 2) is the
    measurement y*_t = E_t z*_t = E_t h_t(v) + N(0, I / alpha), which stays well
    defined when Theta_t is only semi-definite (E_t then has rank(Theta_t) rows,
    revealed by eigenvalues with RANK_TOL; steps of lower rank than the largest are
    padded with zero rows, and a zero weight is a step without cost).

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

    @property
    def rows(self) -> int:
        return self.E.shape[1]

    def expected_cost(self, lin: LinearGaussian, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """E ||y* - y||^2 with y = H v + b + N(0, Omega), v ~ N(mean, cov), over all T steps.

        lin: time-stacked; mean [T, n]; cov [T, n, n]. Returns [T] (cost units, no 1/2).
        """
        e = self.target - np.einsum("tij,tj->ti", lin.H, mean) - lin.b
        HP = np.einsum("tij,tjk->tik", lin.H, cov)
        spread = np.einsum("tik,tik->t", HP, lin.H) + np.trace(lin.Omega, axis1=1, axis2=2)
        return np.einsum("ti,ti->t", e, e) + spread
