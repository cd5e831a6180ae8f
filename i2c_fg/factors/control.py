"""Control prior p(u_t | x_t), a between factor on (X(t), U(t)).

Its Gaussian form at step t is u = K_t x + k_t + eps, eps ~ N(0, Sigma_t):

- a :class:`~i2c_fg.policy.LinearGaussianPolicy` gives it directly (the open-loop
  prior N(mu_u, Sigma_u) is K = 0; after an EM iteration it is the previous
  posterior's conditional, posterior policy iteration);
- an :class:`~i2c_fg.policy.ExpertPolicy` mixes closed and open loop by how
  plausible the state is under the plan, so its Gaussian form depends on the
  forward belief and is formed there (``linearize``), like every other factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import U, X

from .linear import LinearGaussian, jacobian_factor


@dataclass(frozen=True)
class ControlPriorFactor:
    """The T control-prior factors of a policy (LinearGaussianPolicy or ExpertPolicy).

    affine: the time-stacked (K, k, Sigma) as LinearGaussian(H=K, b=k, Omega=Sigma)
    when the prior does not depend on the belief, else None.
    """

    policy: object
    affine: LinearGaussian | None

    @classmethod
    def from_policy(cls, policy) -> ControlPriorFactor:
        stacked = policy.gaussian_prior()
        return cls(policy, None if stacked is None else LinearGaussian(*stacked))

    def linearize(self, t: int, mean_x: np.ndarray) -> LinearGaussian:
        """(K, k, Sigma) of step t at the forward mean of x_t."""
        if self.affine is not None:
            return LinearGaussian(self.affine.H[t], self.affine.b[t], self.affine.Omega[t])
        return LinearGaussian(*self.policy.gaussian_at(t, mean_x))

    def to_gtsam(self, t: int, lin: LinearGaussian) -> gtsam.JacobianFactor:
        """I u_t - K_t x_t - k_t ~ N(0, Sigma_t)."""
        du = lin.b.shape[0]
        return jacobian_factor([X(t), U(t)], [-lin.H, np.eye(du)], lin.b, lin.Omega)
