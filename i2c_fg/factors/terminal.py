"""The terminal-distribution factor of covariance control: x_T's distribution set to a target.

Instead of a terminal cost, the smoothed x_T is driven to a target p*(x_T) = N(mu*, Sigma*). With
N(m, P) the forward prediction of x_T and an exponent beta in [0, 1] (annealed over EM iterations),

    p(x_T) ∝ p*(x_T) p_fwd(x_T)^beta,   S_T = (Sigma*^-1 + beta P^-1)^-1,
                                        s_T = S_T (Sigma*^-1 mu* + beta P^-1 m).

beta = 1 is the plain pseudo-measurement x_T = mu* + N(0, Sigma*); beta = 0 replaces the terminal
marginal by the target. Since the forward filter already holds p_fwd(x_T), the factor that turns it
into p(x_T) is the ratio p*(x_T) / p_fwd(x_T)^(1 - beta), a Gaussian in information form

    Lambda = Sigma*^-1 - (1 - beta) P^-1,      eta = Sigma*^-1 mu* - (1 - beta) P^-1 m,

belief-dependent (through m, P) like every moment-matched factor. It enters the graph as a whitened
measurement of x_T, with E^T E = Lambda (eigen-factor, E [dx, dx], rows of dropped directions zero) and
E^T e = eta:

    0 = E x_T - e + N(0, I)        (target 0, noise I; linear form H = E, b = -e, Omega = 0)

so the forward filter's Kalman update and the backward passes (information, RTS, GTSAM) consume it as
they consume any measurement: the posterior precision of x_T is P^-1 + Lambda = S_T^-1 and its
information vector P^-1 m + eta = S_T^-1 s_T.

Lambda is PSD exactly when the tempered prediction is wider than the target, P >= (1 - beta) Sigma*
(Loewner order). EM's fixed point sits on that boundary: there the closed-loop prediction already has
the (tempered) target, Lambda = 0, and the factor carries no information. Eigenvalues of Lambda within
``clip_tol`` x lambda_max(Sigma*^-1) below zero are round-off about that fixed point and are set to zero
(the direction keeps its prediction); a more negative one means the prediction is tighter than the
tempered target, which no PSD factor can widen (the Kalman update only shrinks, square-root elimination
needs PSD rows), and raises NumericalError. Annealing a falling beta meets exactly that case at every
iteration once EM tracks the target (the fixed point (1 - beta) Sigma* widens as beta falls), so EM does
not smooth through this factor: :func:`i2c_fg.covariance.terminal_estep` sets x_T's marginal and runs the
covariance-form RTS sweep, exact for any sign of Lambda. The factor is the graph's exact model whenever
Lambda is PSD (always at beta = 0 from a wide prior, e.g. the linear task's first E-step), and is what
``estep`` and the GTSAM export consume. (The hint's alternative form H = I, noise Sigma*, Omega = R - Sigma*
with R = Lambda^-1 needs R, which diverges at the fixed point; the whitened rows stay finite there.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from gtsam.symbol_shorthand import X

from ..gaussian import Gaussian, NumericalError, cho_solve, cholesky, symmetrize
from .base import Keys

#: Negative eigenvalues of Lambda down to this fraction of lambda_max(Sigma*^-1) count as zero: the
#: subtraction Sigma*^-1 - P^-1 of nearly equal matrices near EM's fixed point leaves round-off there.
CLIP_TOL = 1e-8


@dataclass(frozen=True)
class TerminalDistributionFactor:
    """x_T ~ target, tempered by the forward prediction: p*(x_T) p_fwd(x_T)^beta (module docstring).

    distribution: the target N(mu*, Sigma*), Sigma* positive definite; horizon: T (the factor is on X(T));
    beta: the tempering exponent in [0, 1] (0: the target itself); clip_tol: see CLIP_TOL.
    """

    distribution: Gaussian
    horizon: int
    beta: float = 0.0
    clip_tol: float = CLIP_TOL
    name: str = "terminal distribution"
    kind: ClassVar[str] = "measurement"
    on_state: ClassVar[bool] = True
    is_cost: ClassVar[bool] = False
    compiled: ClassVar[None] = None
    affine: ClassVar[None] = None  # belief-dependent: linearised at the forward prediction
    steps: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        beta = float(self.beta)
        if not (np.isfinite(beta) and 0.0 <= beta <= 1.0):
            raise ValueError(f"beta must be a number in [0, 1], got {self.beta!r}")
        object.__setattr__(self, "beta", beta)
        object.__setattr__(self, "steps", (int(self.horizon),))
        L = cholesky(self.distribution.cov)  # Sigma* = L L^T; validated by Task, refactored here once
        precision = cho_solve(L, np.eye(self.dim))
        object.__setattr__(self, "_precision", symmetrize(precision))
        object.__setattr__(self, "_information", cho_solve(L, self.distribution.mean))

    @property
    def dim(self) -> int:
        return self.distribution.dim

    def tempered(self, beta: float) -> TerminalDistributionFactor:
        """The same target with another exponent beta."""
        return TerminalDistributionFactor(self.distribution, self.horizon, beta, self.clip_tol, self.name)

    def keys(self, t: int) -> Keys:
        return Keys((X(self.horizon),), None)

    def target(self, t: int) -> np.ndarray:
        return np.zeros(self.dim)

    def noise(self, t: int, alpha: float) -> np.ndarray:
        """The whitened rows carry their own scale; alpha does not temper a distribution constraint."""
        return np.eye(self.dim)

    def information(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Lambda [dx, dx], eta [dx]) of the factor at the forward prediction N(mean, cov) of x_T."""
        keep = 1.0 - self.beta
        if keep == 0.0:
            return self._precision, self._information
        L = cholesky(cov)
        P_inv = symmetrize(cho_solve(L, np.eye(self.dim)))
        return symmetrize(self._precision - keep * P_inv), self._information - keep * cho_solve(L, mean)

    def rows(self, mean: np.ndarray, cov: np.ndarray, t: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(E [dx, dx], e [dx]) with E^T E = Lambda and E^T e = eta (zero rows for directions without
        information). Raises NumericalError when Lambda is negative beyond round-off."""
        Lam, eta = self.information(mean, cov)
        lam, V = np.linalg.eigh(Lam)
        scale = float(np.linalg.eigvalsh(self._precision)[-1])
        if lam[0] < -self.clip_tol * scale:
            raise NumericalError(
                f"{self.name}: the forward prediction of x_T is tighter than the target allows at beta = "
                f"{self.beta:g} (Sigma*^-1 - (1 - beta) P^-1 has eigenvalue {lam[0]:.3g}, i.e. P is not >= "
                f"(1 - beta) Sigma*); no Gaussian measurement widens it: use a larger beta or a wider target",
                time_step=t)
        keep = lam > self.clip_tol * scale
        root = np.sqrt(np.where(keep, lam, 0.0))
        E = root[:, None] * V.T
        e = np.where(keep, (V.T @ eta) / np.where(keep, root, 1.0), 0.0)
        return E, e

    def moments(self, t: int, mean: np.ndarray, cov: np.ndarray, backend=None):
        """(mu_y, S_y, C_xy) of the whitened rows y = E x - e at the prediction N(mean, cov) of x_T: exact
        (they are linear in x once E and e are fixed at that belief); the backend is not needed."""
        E, e = self.rows(mean, cov, t)
        PE = cov @ E.T
        return E @ mean - e, symmetrize(E @ PE), PE

    def posterior(self, mean: np.ndarray, cov: np.ndarray) -> Gaussian:
        """p(x_T) ∝ p*(x_T) p_fwd(x_T)^beta for the prediction N(mean, cov), in closed form (for checks)."""
        L = cholesky(cov)
        precision = self._precision + self.beta * symmetrize(cho_solve(L, np.eye(self.dim)))
        information = self._information + self.beta * cho_solve(L, mean)
        Lp = cholesky(symmetrize(precision))
        return Gaussian(cho_solve(Lp, information), symmetrize(cho_solve(Lp, np.eye(self.dim))))
