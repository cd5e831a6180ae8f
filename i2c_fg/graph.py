"""The i2c factor graph on GTSAM keys X(t), U(t).

    p(x_0) prod_{t<T} p(u_t | x_t) p(z*_t | x_t, u_t, alpha) p(x_{t+1} | x_t, u_t)  p(z*_T | x_T, alpha)

One E-step linearises every factor at the forward belief (exact for affine
factors) into a :class:`Linearization`; its linear Gaussian factor graph is
what the RTS smoother solves and what :meth:`ControlGraph.gaussian_factor_graph`
hands to GTSAM.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import gtsam
from gtsam.symbol_shorthand import U, X

from .factors import ControlPriorFactor, CostFactor, DynamicsFactor, InitialStateFactor, LinearGaussian, TerminalFactor


class Linearization(NamedTuple):
    """The linear Gaussian factors of one E-step (time-stacked, time first).

    control: u_t = K_t x_t + k_t + N(0, Sigma_t) as (H=K, b=k, Omega=Sigma), [T, du, dx];
    cost: whitened y*_t = H tau_t + b + N(0, Omega + I / alpha), H [T, r, d];
    dynamics: x_{t+1} = F tau_t + c + N(0, Omega + Sigma_eta), F [T, dx, d];
    terminal: y*_T = H x_T + b + N(0, Omega + I / alpha), or None.
    """

    control: LinearGaussian
    cost: LinearGaussian
    dynamics: LinearGaussian
    terminal: LinearGaussian | None


@dataclass(frozen=True)
class ControlGraph:
    """The factors of one task, control prior and inverse temperature alpha."""

    initial: InitialStateFactor
    control: ControlPriorFactor
    cost: CostFactor
    dynamics: DynamicsFactor
    terminal: TerminalFactor | None
    alpha: float

    @classmethod
    def from_task(cls, task, prior, alpha: float, stochastic: bool = True) -> ControlGraph:
        """Build the graph for a control prior (LinearGaussianPolicy or ExpertPolicy);
        ``stochastic=False`` plans certainty-equivalent (Sigma_eta = 0)."""
        T, dx, du = task.horizon, task.dim_x, task.dim_u
        if prior.horizon != T or prior.dim_x != dx or prior.dim_u != du:
            raise ValueError(f"control prior must have horizon {T}, dim_x {dx}, dim_u {du}; got "
                             f"{prior.horizon}, {prior.dim_x}, {prior.dim_u}")
        return cls(
            initial=InitialStateFactor(task.x0),
            control=ControlPriorFactor.from_policy(prior),
            cost=CostFactor.from_cost(task.cost, T, dx, du),
            dynamics=DynamicsFactor.from_dynamics(task.dynamics, T, stochastic),
            terminal=TerminalFactor.from_cost(task.cost, T),
            alpha=float(alpha),
        )

    def with_prior(self, prior, alpha: float) -> ControlGraph:
        """The same task with another control prior and alpha (no other factor is rebuilt)."""
        return replace(self, control=ControlPriorFactor.from_policy(prior), alpha=float(alpha))

    @property
    def horizon(self) -> int:
        return self.control.policy.horizon

    @property
    def dim_x(self) -> int:
        return self.control.policy.dim_x

    @property
    def dim_u(self) -> int:
        return self.control.policy.dim_u

    @property
    def is_affine(self) -> bool:
        """True when every factor is exactly linear Gaussian and none depends on the belief."""
        return (self.control.affine is not None and self.cost.affine is not None and self.dynamics.affine is not None
                and (self.terminal is None or self.terminal.affine is not None))

    def exact_linearization(self) -> Linearization:
        """The linearisation of an affine graph (no belief needed)."""
        if not self.is_affine:
            raise ValueError("the graph has nonlinear factors: linearise it with an E-step (i2c_fg.smoother.estep)")
        return Linearization(self.control.affine, self.cost.affine, self.dynamics.affine,
                             None if self.terminal is None else self.terminal.affine)

    def ordering(self) -> gtsam.Ordering:
        """x_T, u_{T-1}, x_{T-1}, ..., u_0, x_0: eliminating backwards in time yields the
        conditionals p(x_{t+1} | x_t, u_t), p(u_t | x_t) (the feedback controller) and p(x_0)."""
        ordering = gtsam.Ordering()
        ordering.push_back(X(self.horizon))
        for t in reversed(range(self.horizon)):
            ordering.push_back(U(t))
            ordering.push_back(X(t))
        return ordering

    def gaussian_factor_graph(self, lin: Linearization | None = None) -> gtsam.GaussianFactorGraph:
        """The linear Gaussian factor graph of ``lin`` (default: the exact one of an affine graph)."""
        lin = self.exact_linearization() if lin is None else lin
        graph = gtsam.GaussianFactorGraph()
        graph.add(self.initial.to_gtsam())
        for t in range(self.horizon):
            graph.add(self.control.to_gtsam(t, LinearGaussian(*(part[t] for part in lin.control))))
            graph.add(self.cost.to_gtsam(t, LinearGaussian(*(part[t] for part in lin.cost)), self.alpha))
            graph.add(self.dynamics.to_gtsam(t, LinearGaussian(*(part[t] for part in lin.dynamics))))
        if self.terminal is not None:
            graph.add(self.terminal.to_gtsam(lin.terminal, self.alpha))
        return graph
