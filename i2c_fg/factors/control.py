"""Control prior p(u_t | x_t), a conditional factor from X(t) to U(t).

Its Gaussian form at step t is u = K_t x + k_t + eps, eps ~ N(0, Sigma_t), i.e. the linear form
(H = K_t, b = k_t, Omega = Sigma_t):

- a :class:`~i2c_fg.policy.LinearGaussianPolicy` gives it directly (the open-loop
  prior N(mu_u, Sigma_u) is K = 0; after an EM iteration it is the previous
  posterior's conditional, posterior policy iteration): an affine family;
- an :class:`~i2c_fg.policy.ExpertPolicy` mixes closed and open loop by how
  plausible the state is under the plan, so its Gaussian form depends on the
  forward belief of x_t and is formed there (``linear_at``), like every other factor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from gtsam.symbol_shorthand import U, X

from ..gaussian import LinearGaussian
from ..policy import ExpertPolicy, LinearGaussianPolicy
from .base import Keys, affine_at


@dataclass(frozen=True)
class ControlPriorFactor:
    """The T control-prior factors of a policy (LinearGaussianPolicy or ExpertPolicy)."""

    policy: LinearGaussianPolicy | ExpertPolicy
    kind: ClassVar[str] = "control"
    is_cost: ClassVar[bool] = False
    compiled: ClassVar[None] = None
    steps: range = field(init=False)
    affine: LinearGaussian | None = field(init=False)

    def __post_init__(self) -> None:
        stacked = self.policy.gaussian_prior()
        object.__setattr__(self, "steps", range(self.policy.horizon))
        object.__setattr__(self, "affine", None if stacked is None else LinearGaussian(*stacked))
        object.__setattr__(self, "_zero", np.zeros((self.policy.dim_u, self.policy.dim_u)))

    def keys(self, t: int) -> Keys:
        return Keys((X(t),), U(t))

    def noise(self, t: int, alpha: float) -> np.ndarray:
        """The prior's own covariance is Omega; nothing is added."""
        return self._zero

    def linear_at(self, t: int, mean_x: np.ndarray) -> LinearGaussian:
        """(K, k, Sigma) of step t at the forward mean of x_t."""
        if self.affine is not None:
            return affine_at(self, t)
        return LinearGaussian(*self.policy.gaussian_at(t, mean_x))
