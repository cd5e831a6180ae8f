"""Initial-state prior p(x_0) = N(m_0, P_0), a unary factor on X(0): the measurement m_0 = x_0 + N(0, P_0)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from gtsam.symbol_shorthand import X

from .. import kernels
from ..gaussian import Gaussian, LinearGaussian
from .base import Keys


@dataclass(frozen=True)
class InitialStateFactor:
    """x_0 ~ N(m_0, P_0)."""

    prior: Gaussian
    kind: ClassVar[str] = "initial"
    is_cost: ClassVar[bool] = False
    compiled: ClassVar[None] = None
    steps: tuple[int, ...] = (0,)
    affine: LinearGaussian = field(init=False)

    def __post_init__(self) -> None:
        n = self.prior.dim
        object.__setattr__(self, "affine", LinearGaussian(np.eye(n)[None], np.zeros((1, n)), np.zeros((1, n, n))))

    @functools.cached_property
    def whitened(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(W_0, W_0 m_0) with W_0 = chol(P_0)^-1, the prior as the information backward pass reads it;
        None when P_0 is not positive definite (formed once: every E-step asks)."""
        W, info = kernels.whitening_stack(kernels.contiguous(self.prior.cov)[0][None])
        return None if info != 0 else (W[0], W[0] @ self.prior.mean)

    def keys(self, t: int) -> Keys:
        return Keys((X(0),), None)

    def target(self, t: int) -> np.ndarray:
        return self.prior.mean

    def noise(self, t: int, alpha: float) -> np.ndarray:
        return self.prior.cov
