"""The i2c solver: expectation maximisation over the control factor graph.

Repeat for i = 1..N (Algorithm 1 of the paper):

- E-step: q(tau_{0:T}) = p(tau | z*, alpha_{i-1}) by the smoother (exact for
  linear Gaussian tasks, statistically linearised otherwise);
- M-step: the inverse temperature alpha and the control priors.

alpha is the paper's inverse temperature, a precision scale on the cost
likelihood exp(-alpha C / 2): larger is sharper and greedier. (The original
research code stored the temperature 1/alpha under the name alpha.) The closed
form maximises the expected log-likelihood sum_t E_q[log p(z*_t | tau_t, alpha)]:

    alpha = (sum_t rank Theta_t + rank Theta_T) / (sum_t E_q[C_t] + E_q[C_T])

Control priors for the next E-step (posterior policy iteration): "open_loop"
keeps the posterior u-marginal N(mu_u,t, Sigma_uu,t), "feedback" the posterior
conditional N(K_t x + k_t, Sigma_pi,t), "expert" the mixture of the two weighted by
p_CL = exp(-d/2), d the Mahalanobis distance of the forward belief's mean to the
posterior state marginal (moment-matched at that mean, see ExpertPolicy), and
"prior" keeps the user's prior (EM on alpha alone).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from . import _checks
from .gaussian import Gaussian, NumericalError
from .graph import ControlGraph
from .inference import resolve
from .policy import LinearGaussianPolicy
from .smoother import SMOOTHERS, Posterior, estep, prior_marginals


def closed_form_alpha(posterior: Posterior) -> float:
    """The alpha maximising the expected cost log-likelihood under ``posterior``:
    cost dimensions over expected cost."""
    total = posterior.total_cost
    if not np.isfinite(total) or total <= 0.0:
        raise NumericalError(f"the expected cost must be finite and positive to update alpha, got {total:.3g}")
    return posterior.cost_rank / total


class AlphaUpdate(Protocol):
    """An alpha strategy: ``start`` before the first E-step, ``update`` after each one."""

    def start(self, alpha: float, graph: ControlGraph, backend) -> float: ...

    def update(self, alpha: float, posterior: Posterior) -> float: ...


@dataclass(frozen=True)
class FixedAlpha:
    """alpha never changes."""

    def start(self, alpha: float, graph: ControlGraph, backend) -> float:
        return alpha

    def update(self, alpha: float, posterior: Posterior) -> float:
        return alpha


@dataclass(frozen=True)
class ClosedFormAlpha:
    """alpha <- closed form after every E-step."""

    def start(self, alpha: float, graph: ControlGraph, backend) -> float:
        return alpha

    def update(self, alpha: float, posterior: Posterior) -> float:
        return closed_form_alpha(posterior)


@dataclass(frozen=True)
class RatioLimitedAlpha:
    """The closed form with alpha_new / alpha_old clipped to [lower, upper].

    A KL bound on the cost likelihood's noise is such a ratio bound; the
    original double cart-pole configuration allowed 1 % per iteration.
    """

    lower: float = 0.99
    upper: float = 1.01

    def __post_init__(self) -> None:
        lower = _checks.positive_float("lower", self.lower)
        upper = _checks.positive_float("upper", self.upper)
        if not lower <= 1.0 <= upper:
            raise ValueError(f"ratio bounds must satisfy lower <= 1 <= upper, got lower={lower}, upper={upper}")

    def start(self, alpha: float, graph: ControlGraph, backend) -> float:
        return alpha

    def update(self, alpha: float, posterior: Posterior) -> float:
        return alpha * float(np.clip(closed_form_alpha(posterior) / alpha, self.lower, self.upper))


@dataclass(frozen=True)
class CalibratedAlpha:
    """alpha set once by the closed form, then frozen (as for MPC).

    posterior: the belief to calibrate on; None uses the simulated prior (the
    control prior rolled through the model without the cost).
    """

    posterior: Posterior | None = None

    def start(self, alpha: float, graph: ControlGraph, backend) -> float:
        posterior = self.posterior if self.posterior is not None else prior_marginals(graph, backend)
        return closed_form_alpha(posterior)

    def update(self, alpha: float, posterior: Posterior) -> float:
        return alpha


ALPHA_UPDATES: dict[str, Callable[[], AlphaUpdate]] = {
    "fixed": FixedAlpha,
    "closed_form": ClosedFormAlpha,
    "ratio_limited": RatioLimitedAlpha,
    "calibrated": CalibratedAlpha,
}


#: The next control prior from the posterior, the current prior and the posterior controller
#: (computed once per iteration and shared with the result).
CONTROLLERS: dict[str, Callable[[Posterior, object, LinearGaussianPolicy], object]] = {
    "open_loop": lambda posterior, prior, policy: posterior.open_loop_policy(),
    "feedback": lambda posterior, prior, policy: policy,
    "expert": lambda posterior, prior, policy: posterior.expert_policy(policy),
    "prior": lambda posterior, prior, policy: prior,
}


class History(NamedTuple):
    """One entry per EM iteration: the alpha its E-step used, the expected cost
    under its posterior, log p(z* | alpha) and the wall time of the iteration (s)."""

    alpha: np.ndarray
    cost: np.ndarray
    log_likelihood: np.ndarray
    time: np.ndarray

    @property
    def iterations(self) -> int:
        return self.alpha.shape[0]


class I2CResult(NamedTuple):
    """policy: the posterior controller of the last E-step; posterior: its marginals;
    history: per-iteration records; alpha: the value after the last M-step;
    prior: the control prior the next E-step would use."""

    policy: LinearGaussianPolicy
    posterior: Posterior
    history: History
    alpha: float
    prior: LinearGaussianPolicy


#: Library defaults, used when neither the caller nor the task's settings give a value.
DEFAULTS = {
    "inference": "cubature",
    "alpha": 1.0,
    "alpha_update": "closed_form",
    "control_prior": None,  # N(0, I)
    "controller": "open_loop",
    "stochastic": True,
}


class I2C:
    """Approximate Bayesian input inference for control.

    Every argument left as None is taken from ``task.settings`` (the task's
    recommended settings) and otherwise from :data:`DEFAULTS`.

    task: the problem; inference: backend name or object for nonlinear factors;
    alpha: initial inverse temperature; alpha_update: "fixed", "closed_form",
    "ratio_limited", "calibrated" or a strategy object; control_prior: an
    open-loop Gaussian N(mu_u, Sigma_u) or a LinearGaussianPolicy; controller:
    "open_loop", "feedback" or "prior"; smoother: "rts" or "gtsam";
    stochastic: plan with the model's process noise (True) or certainty-equivalent (False).
    """

    def __init__(self, task, inference: str | object | None = None, alpha: float | None = None,
                 alpha_update: str | AlphaUpdate | None = None,
                 control_prior: Gaussian | LinearGaussianPolicy | None = None, controller: str | None = None,
                 smoother: str = "rts", stochastic: bool | None = None) -> None:
        def pick(value, name: str):
            """The caller's value, else the task's recommendation, else the library default."""
            return task.settings.get(name, DEFAULTS[name]) if value is None else value

        inference, alpha = pick(inference, "inference"), pick(alpha, "alpha")
        alpha_update, control_prior = pick(alpha_update, "alpha_update"), pick(control_prior, "control_prior")
        controller, stochastic = pick(controller, "controller"), pick(stochastic, "stochastic")
        self.task = task
        self.backend = resolve(inference)
        self.alpha = _checks.positive_float("alpha", alpha)
        if isinstance(alpha_update, str):
            if alpha_update not in ALPHA_UPDATES:
                raise ValueError(f"alpha_update must be one of {sorted(ALPHA_UPDATES)} or a strategy object, "
                                 f"got {alpha_update!r}")
            alpha_update = ALPHA_UPDATES[alpha_update]()
        elif not (callable(getattr(alpha_update, "update", None)) and callable(getattr(alpha_update, "start", None))):
            raise ValueError(f"alpha_update must be a name or an object with start and update methods, "
                             f"got {type(alpha_update).__name__}")
        self.alpha_update = alpha_update
        if controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {sorted(CONTROLLERS)}, got {controller!r}")
        self.controller = controller
        if smoother not in SMOOTHERS:
            raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
        self.smoother = smoother
        self.prior = _initial_prior(task, control_prior)
        self.graph = ControlGraph.from_task(task, self.prior, self.alpha, stochastic=bool(stochastic))

    def fit(self, iterations: int | None = None, progress: bool = False, tol: float | None = None,
            callback: Callable[[int, Posterior, float], None] | None = None, refine: int | None = None) -> I2CResult:
        """Run EM for ``iterations`` iterations (fewer when the relative change of
        the expected cost falls below ``tol``), then ``refine`` iterations with the
        feedback controller and alpha held fixed. ``progress`` prints one line per
        iteration to stderr; ``callback(i, posterior, alpha)`` is called after each.
        iterations and refine default to the task's settings (else 50 and 0).

        The refinement is posterior policy iteration started from the last posterior
        controller: its penalty is centred on the current controller, so the plan
        barely moves while the gains converge towards their unregularised values.
        It matters after open-loop or expert EM, whose priors keep shrinking the gains
        (measured on the double cart-pole: the executed feedback policy falls over after
        120 expert iterations, and ends upright in every noisy rollout after 10 more
        refining ones, at the planned cost).

        Raises NumericalError naming the iteration and time step when a covariance
        loses definiteness or a value becomes non-finite; its ``result`` holds the
        last successful iterate.
        """
        settings = self.task.settings
        iterations = _checks.positive_int("iterations", settings.get("iterations", 50) if iterations is None
                                          else iterations)
        refine = _checks.positive_int("refine", settings.get("refine", 0) if refine is None else refine, minimum=0)
        if tol is not None:
            tol = _checks.positive_float("tol", tol)
        graph, prior = self.graph, self.prior
        alpha = self.alpha_update.start(self.alpha, graph.with_prior(prior, self.alpha), self.backend)
        records: list[tuple[float, float, float, float]] = []
        result = None
        total = iterations + refine
        phases = [(iterations, self.controller, self.alpha_update, ""), (refine, "feedback", FixedAlpha(), " refine")]
        for count, controller, alpha_update, tag in phases:
            for _ in range(count):
                i = len(records)
                start = time.perf_counter()
                try:
                    graph = graph.with_prior(prior, alpha)
                    posterior, _ = estep(graph, self.backend, self.smoother)
                    if not np.isfinite(posterior.total_cost):
                        raise NumericalError("non-finite expected cost in the posterior")
                    new_alpha = alpha_update.update(alpha, posterior)
                    policy = posterior.policy()
                    new_prior = CONTROLLERS[controller](posterior, prior, policy)
                except NumericalError as error:
                    raise error.at_iteration(i, result) from error
                except np.linalg.LinAlgError as error:
                    raise NumericalError(str(error)).at_iteration(i, result) from error
                elapsed = time.perf_counter() - start
                records.append((alpha, posterior.total_cost, posterior.log_likelihood, elapsed))
                result = I2CResult(policy, posterior, _history(records), new_alpha, new_prior)
                if progress:
                    print(f"iter {i + 1:4d}/{total}  cost {posterior.total_cost:12.6g}  alpha {alpha:10.4g}  "
                          f"log p(z*) {posterior.log_likelihood:12.6g}  {1e3 * elapsed:8.2f} ms{tag}", file=sys.stderr)
                if callback is not None:
                    callback(i, posterior, alpha)
                alpha, prior = new_alpha, new_prior
                if tol is not None and len(records) > 1 and not tag:
                    previous = records[-2][1]
                    if abs(posterior.total_cost - previous) <= tol * max(abs(previous), 1e-300):
                        break
        return result


def _history(records) -> History:
    columns = np.array(records, dtype=np.float64).reshape(-1, 4).T
    return History(*columns)


def _initial_prior(task, control_prior) -> LinearGaussianPolicy:
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    if control_prior is None:
        return LinearGaussianPolicy.open_loop(np.zeros(du), np.eye(du), T, dx)
    if isinstance(control_prior, Gaussian):
        if control_prior.dim != du:
            raise ValueError(f"control_prior must have dimension du = {du}, got {control_prior.dim}")
        from ._checks import symmetric_psd

        symmetric_psd("control_prior cov", control_prior.cov, definite=True)
        return LinearGaussianPolicy.open_loop(control_prior.mean, control_prior.cov, T, dx)
    if isinstance(control_prior, LinearGaussianPolicy):
        if (control_prior.horizon, control_prior.dim_u, control_prior.dim_x) != (T, du, dx):
            raise ValueError(f"control_prior must have horizon {T}, dim_u {du}, dim_x {dx}, got "
                             f"{control_prior.horizon}, {control_prior.dim_u}, {control_prior.dim_x}")
        return control_prior
    raise ValueError(f"control_prior must be a Gaussian or a LinearGaussianPolicy, got {type(control_prior).__name__}")
