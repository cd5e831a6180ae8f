"""Initial-state prior p(x_0) = N(m_0, P_0), a unary factor on X(0)."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from ..gaussian import Gaussian
from .linear import jacobian_factor


@dataclass(frozen=True)
class InitialStateFactor:
    """x_0 ~ N(m_0, P_0)."""

    prior: Gaussian

    def to_gtsam(self) -> gtsam.JacobianFactor:
        """I x_0 - m_0 ~ N(0, P_0)."""
        n = self.prior.dim
        return jacobian_factor([X(0)], [np.eye(n)], self.prior.mean, self.prior.cov)
