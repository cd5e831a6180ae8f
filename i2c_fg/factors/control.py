"""Control prior p(u_t | x_t) = N(K_t x_t + k_t, Sigma_pi,t), a between factor on (X(t), U(t)).

The open-loop prior N(mu_u, Sigma_u) is the case K_t = 0. After an EM
iteration the prior is the previous posterior's conditional (posterior policy
iteration) or its u-marginal.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import U, X

from .linear import jacobian_factor


@dataclass(frozen=True)
class ControlPriorFactor:
    """u_t = K_t x_t + k_t + eps_t, eps_t ~ N(0, Sigma_pi,t).

    K: [T, du, dx]; k: [T, du]; cov: [T, du, du] (positive definite).
    """

    K: np.ndarray
    k: np.ndarray
    cov: np.ndarray

    def to_gtsam(self, t: int) -> gtsam.JacobianFactor:
        """I u_t - K_t x_t - k_t ~ N(0, Sigma_pi,t)."""
        du = self.k.shape[-1]
        return jacobian_factor([X(t), U(t)], [-self.K[t], np.eye(du)], self.k[t], self.cov[t])
