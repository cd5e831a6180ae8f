"""The i2c factor graph on GTSAM keys X(t), U(t): an ordered collection of factor families.

    p(x_0) prod_{t<T} p(u_t | x_t) p(z*_t | x_t, u_t, alpha) p(x_{t+1} | x_t, u_t)  p(z*_T | x_T, alpha)

At step t the E-step visits the families with a factor at t in the graph's order (initial, control,
measurements, dynamics); each gives its linear Gaussian form at the forward belief (exact for
affine families). One E-step's forms are a :class:`Linearization`, whose linear Gaussian factor
graph is what the smoother solves and what :meth:`ControlGraph.gaussian_factor_graph` hands to GTSAM.
Adding a kind of factor is adding a family here; the sweep does not change.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import U, X

from .factors import ControlPriorFactor, CostFactor, DynamicsFactor, InitialStateFactor, to_gtsam
from .factors.terminal import TerminalDistributionFactor
from .gaussian import LinearGaussian

#: The order in which a step visits the families' kinds.
KIND_ORDER = ("initial", "control", "measurement", "dynamics")


class Linearization(dict):
    """The linear Gaussian forms of one E-step: family index -> time-stacked LinearGaussian over its steps."""


@dataclass(frozen=True)
class ControlGraph:
    """The factor families of one task, control prior and inverse temperature alpha.

    factors: the families, any order (visited by kind at each step); horizon T; dim_x, dim_u.
    """

    factors: tuple
    alpha: float
    horizon: int
    dim_x: int
    dim_u: int

    def __post_init__(self) -> None:
        kinds = [f.kind for f in self.factors]
        for kind in kinds:
            if kind not in KIND_ORDER:
                raise ValueError(f"unknown factor kind {kind!r}; known: {KIND_ORDER}")
        for kind in ("initial", "control", "dynamics"):
            if kinds.count(kind) != 1:
                raise ValueError(f"a control graph needs exactly one {kind} family, got {kinds.count(kind)}")
        for f in self.factors:
            self._check_steps(f)
        order = sorted(range(len(self.factors)), key=lambda i: KIND_ORDER.index(kinds[i]))
        object.__setattr__(self, "factors", tuple(self.factors[i] for i in order))

    @classmethod
    def from_task(cls, task, prior, alpha: float, stochastic: bool = True) -> ControlGraph:
        """Build the graph for a control prior (LinearGaussianPolicy or ExpertPolicy);
        ``stochastic=False`` plans certainty-equivalent (Sigma_eta = 0)."""
        T, dx, du = task.horizon, task.dim_x, task.dim_u
        if prior.horizon != T or prior.dim_x != dx or prior.dim_u != du:
            raise ValueError(f"control prior must have horizon {T}, dim_x {dx}, dim_u {du}; got "
                             f"{prior.horizon}, {prior.dim_x}, {prior.dim_u}")
        factors = [InitialStateFactor(task.x0), ControlPriorFactor(prior), DynamicsFactor.from_task(task, stochastic)]
        factors += [f for f in (CostFactor.stage(task.cost, T, dx, du), CostFactor.terminal(task.cost, T, dx))
                    if f is not None]
        if task.terminal_distribution is not None:  # exclusive with a terminal cost (checked by Task)
            factors.append(TerminalDistributionFactor(task.terminal_distribution, T))
        return cls(tuple(factors), float(alpha), T, dx, du)

    def _check_steps(self, family) -> None:
        steps = family.steps
        if not len(steps):
            return
        if isinstance(steps, range) and steps.step > 0:  # O(1), not a pass over the steps (EM checks every prior)
            first, last = steps[0], steps[-1]
        else:
            first, last = min(steps), max(steps)
        if first < 0 or last > self.horizon:
            raise ValueError(f"the {family.kind} family has steps outside 0..{self.horizon}: {first}..{last}")

    def with_prior(self, prior, alpha: float) -> ControlGraph:
        """The same task with another control prior and alpha (no other factor is rebuilt, nothing but the new
        family is checked again, and what the graph formed of its families on first use is kept: EM makes a
        graph per iteration)."""
        control = ControlPriorFactor(prior)
        self._check_steps(control)
        graph = object.__new__(type(self))
        graph.__dict__.update(self.__dict__)  # the fields and the cached properties (the kinds stay in place)
        if control.steps != self.control.steps:
            graph.__dict__.pop("_steps", None)
        object.__setattr__(graph, "factors", tuple(control if f.kind == "control" else f for f in self.factors))
        object.__setattr__(graph, "alpha", float(alpha))
        return graph

    def with_beta(self, beta: float) -> ControlGraph:
        """The graph with the terminal distribution tempered by exponent beta (covariance control's
        annealing, one value per EM iteration); unchanged without a terminal distribution."""
        if self.terminal_distribution is None:
            return self
        factors = tuple(f.tempered(beta) if f is self.terminal_distribution else f for f in self.factors)
        return replace(self, factors=factors)

    def without_terminal_distribution(self) -> ControlGraph:
        """The graph without its terminal-distribution family (the rest of the model)."""
        return replace(self, factors=tuple(f for f in self.factors if not isinstance(f, TerminalDistributionFactor)))

    @property
    def terminal_distribution(self) -> TerminalDistributionFactor | None:
        """The terminal-distribution family (covariance control), or None."""
        return next((f for f in self.factors if isinstance(f, TerminalDistributionFactor)), None)

    def with_factor(self, factor) -> ControlGraph:
        """The graph with one more family."""
        return replace(self, factors=(*self.factors, factor))

    def at(self, t: int) -> tuple[int, ...]:
        """Indices of the families with a factor at step t, in visiting order."""
        return self._steps[t]

    @functools.cached_property
    def _steps(self) -> tuple[tuple[int, ...], ...]:
        """For each step the families with a factor at it (formed on first use: the compiled sweep never
        asks, and EM builds a graph per iteration)."""
        at = [[] for _ in range(self.horizon + 1)]
        for i, f in enumerate(self.factors):
            for t in f.steps:
                at[t].append(i)
        return tuple(tuple(a) for a in at)

    def family(self, kind: str):
        """The single family of a kind that has exactly one (initial, control, dynamics)."""
        return next(f for f in self.factors if f.kind == kind)

    @property
    def control(self) -> ControlPriorFactor:
        return self.family("control")

    @property
    def dynamics(self) -> DynamicsFactor:
        return self.family("dynamics")

    @property
    def initial(self) -> InitialStateFactor:
        return self.family("initial")

    @functools.cached_property
    def costs(self) -> tuple:
        """The cost families (stage and terminal)."""
        return tuple(f for f in self.factors if f.is_cost)

    @functools.cached_property
    def cost_rank(self) -> int:
        """Cost dimensions over the whole horizon (sum of rank Theta_t, terminal included)."""
        return sum(f.rank for f in self.costs)

    @property
    def is_affine(self) -> bool:
        """True when every family is exactly linear Gaussian and none depends on the belief."""
        return all(f.affine is not None for f in self.factors)

    def exact_linearization(self) -> Linearization:
        """The linearisation of an affine graph (no belief needed)."""
        if not self.is_affine:
            raise ValueError("the graph has nonlinear factors: linearise it with an E-step (i2c_fg.estep.estep)")
        return Linearization({i: f.affine for i, f in enumerate(self.factors)})

    @property
    def dims(self) -> dict[int, int]:
        """GTSAM key -> variable dimension."""
        return {X(t): self.dim_x for t in range(self.horizon + 1)} | {U(t): self.dim_u for t in range(self.horizon)}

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
        graph, dims = gtsam.GaussianFactorGraph(), self.dims
        for i, family in enumerate(self.factors):
            stacked = lin[i]
            for j, t in enumerate(family.steps):
                graph.add(to_gtsam(family, t, LinearGaussian(*(part[j] for part in stacked)), self.alpha, dims))
        return graph


def stack(parts: list[LinearGaussian]) -> LinearGaussian:
    """Time-stack single-step linear forms."""
    return LinearGaussian(*(np.stack(p) for p in zip(*parts)))
