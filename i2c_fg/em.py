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

Covariance control (a task with a ``terminal_distribution``): before E-step i the graph's terminal
distribution is tempered to p*(x_T) p_fwd(x_T)^beta_i by a schedule (:mod:`i2c_fg.covariance`; default
beta = 0 on affine tasks, where the E-step is exact, and the harmonic beta_i = 1 / i otherwise), and the
E-step is :func:`~i2c_fg.covariance.terminal_estep` (the terminal marginal set, then RTS), and the
history records beta_i and the KL of the returned policy's closed-loop terminal law to the target
(exact on affine tasks, moment-matched by the inference backend otherwise).
"""

from __future__ import annotations

import copy
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple, Protocol

import gtsam
import numpy as np

from . import _checks
from .converge import Polished, rollout_cost
from .converge import polish as polish_plan
from .covariance import BetaSchedule, FixedBeta, HarmonicBeta, terminal_kl
from .estep import SMOOTHERS, Posterior, prior_marginals
from .gaussian import Gaussian, NumericalError, fit_location
from .graph import ControlGraph, Linearization
from .inference import resolve
from .multistart import EStepRequest, FusedRequest, RolloutRequest, Starts, drive, fit_starts, start_priors
from .policy import ExpertPolicy, LinearGaussianPolicy
from .problem import Settings, Task

#: alpha never exceeds this: on tasks whose targets can be met exactly the closed form grows without
#: bound (the expected cost goes to zero), and past ~1e12 the cost likelihood's noise I / alpha is
#: below round-off of typical innovation covariances. Hitting it warns once per fit.
ALPHA_MAX = 1e12


def closed_form_alpha(posterior: Posterior) -> float:
    """The alpha maximising the expected cost log-likelihood under ``posterior``:
    cost dimensions over expected cost."""
    total = posterior.total_cost
    if not np.isfinite(total) or total <= 0.0:
        raise NumericalError(f"the expected cost must be finite and positive to update alpha, got {total:.3g}")
    return posterior.cost_rank / total


def _capped(alpha: float) -> float:
    if alpha > ALPHA_MAX:
        warnings.warn(f"alpha reached its cap ALPHA_MAX = {ALPHA_MAX:g} (the closed form asked for {alpha:.3g}): "
                      "the task's targets are met almost exactly", RuntimeWarning, stacklevel=3)
        return ALPHA_MAX
    return alpha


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
        return _capped(closed_form_alpha(posterior))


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
        return _capped(alpha * float(np.clip(closed_form_alpha(posterior) / alpha, self.lower, self.upper)))


@dataclass(frozen=True)
class CalibratedAlpha:
    """alpha set once by the closed form, then frozen (as for MPC).

    posterior: the belief to calibrate on; None uses the simulated prior (the
    control prior rolled through the model without the cost).
    """

    posterior: Posterior | None = None

    def start(self, alpha: float, graph: ControlGraph, backend) -> float:
        posterior = self.posterior if self.posterior is not None else prior_marginals(graph, backend)
        return _capped(closed_form_alpha(posterior))

    def update(self, alpha: float, posterior: Posterior) -> float:
        return alpha


ALPHA_UPDATES: dict[str, Callable[[], AlphaUpdate]] = {
    "fixed": FixedAlpha,
    "closed_form": ClosedFormAlpha,
    "ratio_limited": RatioLimitedAlpha,
    "calibrated": CalibratedAlpha,
}


# --- the M-step's prior updates (posterior policy iteration) -----------------------------------------

def open_loop_prior(posterior: Posterior, prior) -> LinearGaussianPolicy:
    """The posterior u-marginals N(mu_u,t, Sigma_uu,t), ignoring the state."""
    T, du = posterior.action_mean.shape
    return LinearGaussianPolicy._of(np.zeros((T, du, posterior.dim_x)), np.array(posterior.action_mean, order="C"),
                                    np.array(posterior.action_cov, order="C"))


def feedback_prior(posterior: Posterior, prior) -> LinearGaussianPolicy:
    """The posterior conditional p(u_t | x_t) = N(K_t x + k_t, Sigma_pi,t)."""
    return posterior.policy()


def expert_prior(posterior: Posterior, prior) -> ExpertPolicy:
    """The expert mixture of the posterior conditional and the u-marginals, weighted by the plausibility
    p_CL = exp(-d/2) of x under the smoothed state marginals."""
    dx = posterior.dim_x
    state_mean, state_cov = np.array(posterior.mean[:, :dx], order="C"), np.array(posterior.cov[:, :dx, :dx], order="C")
    return ExpertPolicy._of(posterior.policy(), open_loop_prior(posterior, prior), state_mean, state_cov)


def keep_prior(posterior: Posterior, prior):
    """The user's prior, unchanged (EM on alpha alone)."""
    return prior


#: The next control prior from the posterior and the current prior, by controller name.
CONTROLLERS: dict[str, Callable[[Posterior, object], object]] = {
    "open_loop": open_loop_prior,
    "feedback": feedback_prior,
    "expert": expert_prior,
    "prior": keep_prior,
}


class History(NamedTuple):
    """One entry per iteration: the alpha its E-step used, the expected (planned) cost under its posterior,
    log p(z* | alpha), the wall time of the iteration (s: its M-step, its rollout and the next iteration's
    E-step, computed together as the rollout rides along that sweep; the first iteration also counts its own
    E-step, one that no iteration follows its rollout alone); for covariance control the beta its terminal
    distribution used and terminal_kl, KL(closed-loop x_T || target) of its posterior controller (NaN
    without a terminal distribution); rollout_cost, the noise-free rollout cost of its posterior controller's
    mean from the mean x_0 (what the plan achieves; the planned cost can sit below the true optimum); phase,
    "em", "refine" or "polish". Fields after ``time`` are None when built without them."""

    alpha: np.ndarray
    cost: np.ndarray
    log_likelihood: np.ndarray
    time: np.ndarray
    beta: np.ndarray | None = None
    terminal_kl: np.ndarray | None = None
    rollout_cost: np.ndarray | None = None
    phase: np.ndarray | None = None

    @property
    def iterations(self) -> int:
        return self.alpha.shape[0]


class I2CResult(NamedTuple):
    """policy: the posterior controller of the last E-step; posterior: its marginals;
    history: per-iteration records; alpha: the value after the last M-step;
    prior: the control prior the next E-step would use; graph: the graph of the last E-step
    (with the prior and alpha it used; for covariance control the graph without the terminal distribution,
    which its E-step sets as x_T's marginal); linearization: that E-step's linear forms; starts: every
    start of a multi-start fit (``I2C(task, starts=...)``; this result is the best of them), else None;
    polish: what the polish phase ran (a :class:`~i2c_fg.converge.Polished`: its Gauss-Newton iterations,
    convergence, cost and wall time), None when it did not run; its E-step is the history's last entry (phase
    "polish") when the polished controller was kept."""

    policy: LinearGaussianPolicy
    posterior: Posterior
    history: History
    alpha: float
    prior: LinearGaussianPolicy | ExpertPolicy
    graph: ControlGraph
    linearization: Linearization
    starts: Starts | None = None
    polish: Polished | None = None

    def factor_graph(self) -> gtsam.GaussianFactorGraph:
        """The ``gtsam.GaussianFactorGraph`` of the last E-step: GTSAM's ``optimize()`` and ``Marginals`` on it
        reproduce ``posterior`` (its elimination order: ``graph.ordering()``)."""
        return self.graph.gaussian_factor_graph(self.linearization)


class I2C:
    """Approximate Bayesian input inference for control.

    Every argument left as None is taken from ``task.settings`` (the task's recommended
    :class:`~i2c_fg.Settings`).

    task: the problem (a :class:`~i2c_fg.Task`); inference: backend name or object for nonlinear factors;
    alpha: initial inverse temperature; alpha_update: "fixed", "closed_form", "ratio_limited",
    "calibrated" or a strategy object; control_prior: an open-loop Gaussian N(mu_u, Sigma_u) or a
    LinearGaussianPolicy; controller: "open_loop", "feedback", "expert" or "prior"; smoother:
    "information" (default), "rts" or "gtsam"; stochastic: plan with the model's process noise (True) or
    certainty-equivalent (False); beta: the annealing schedule of a terminal distribution (a
    :class:`~i2c_fg.covariance.BetaSchedule`, e.g. ``HarmonicBeta()``; default: :func:`default_beta`).

    Multi-start (:mod:`i2c_fg.multistart`): ``starts=B`` makes ``fit`` run B independent fits of the task
    in lock step and return the one with the lowest final noise-free rollout cost, with every start in
    ``result.starts``. Start 0 is the ordinary fit from ``control_prior``; starts 1..B-1 draw their prior
    means k_t ~ N(k_t, spread^2 Sigma_t) from it with ``seed`` (an int or a ``numpy.random.Generator``;
    default 0; ``spread`` default :data:`~i2c_fg.multistart.SPREAD`). ``starts`` may instead be a
    sequence of control priors (Gaussians or LinearGaussianPolicy), the priors of starts 1.. .
    ``batched`` (default True) evaluates the user's functions once per step on the stacked points of all
    starts (the same numbers as separate fits, to round-off); False runs each start's E-step on its own.
    """

    def __init__(self, task: Task, inference: str | object | None = None, alpha: float | None = None,
                 alpha_update: str | AlphaUpdate | None = None,
                 control_prior: Gaussian | LinearGaussianPolicy | None = None, controller: str | None = None,
                 smoother: str = "information", stochastic: bool | None = None,
                 beta: BetaSchedule | None = None, starts: int | Sequence | None = None,
                 seed: int | np.random.Generator | None = None, spread: float | None = None,
                 batched: bool = True) -> None:
        if not isinstance(task, Task):
            raise ValueError(f"task must be an i2c_fg.Task (e.g. i2c_fg.tasks.make('linear')), "
                             f"got {type(task).__name__}")
        settings: Settings = task.settings
        inference = settings.inference if inference is None else inference
        alpha = settings.alpha if alpha is None else alpha
        control_prior = settings.control_prior if control_prior is None else control_prior
        controller = settings.controller if controller is None else controller
        stochastic = settings.stochastic if stochastic is None else stochastic
        if alpha_update is None:
            alpha_update = (RatioLimitedAlpha(*settings.alpha_ratio) if settings.alpha_update == "ratio_limited"
                            else settings.alpha_update)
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
        if not isinstance(stochastic, bool):
            raise ValueError(f"stochastic must be True or False, got {stochastic!r}")
        self.stochastic = stochastic
        if beta is None:
            beta = default_beta(task)
        elif not callable(beta):
            raise ValueError(f"beta must be a schedule beta(iteration) -> float (e.g. "
                             f"i2c_fg.covariance.HarmonicBeta()), got {type(beta).__name__}")
        self.beta = beta
        self.prior = initial_prior(task, control_prior)
        self.graph = ControlGraph.from_task(task, self.prior, self.alpha, stochastic=stochastic)
        #: The initial control prior of every start (None: the ordinary single fit).
        self.starts = start_priors(self.prior, starts, seed, spread, partial(initial_prior, task))
        if not isinstance(batched, bool):
            raise ValueError(f"batched must be True or False, got {batched!r}")
        self.batched = batched

    def fit(self, iterations: int | None = None, progress: bool = False, tol: float | None = None,
            callback: Callable[[int, Posterior, float], None] | None = None, refine: int | None = None,
            max_time: float | None = None, polish: int | None = None) -> I2CResult:
        """Run the phases (each defaulting to the task's settings):

        1. EM: ``iterations`` iterations of the configured controller and alpha strategy, fewer when the
           relative change of the noise-free rollout cost of the posterior controller falls below ``tol``;
        2. refine: up to ``refine`` iterations with the feedback controller and alpha held fixed, stopped when
           the rollout cost has not improved for REFINE_PATIENCE iterations. This posterior policy iteration
           starts from the last posterior controller: the plan barely moves while the gains converge towards
           their unregularised values (it matters after open-loop or expert EM, whose priors keep shrinking
           the gains);
        3. polish: up to ``polish`` Gauss-Newton iterations about the rollout of the controller, then one
           E-step with the polished controller as a tight prior (:mod:`i2c_fg.converge`); kept only when its
           rollout cost is lower. Not for covariance control (its goal is a distribution, not a cost).

        ``max_time`` (s) bounds the whole fit: no iteration starts after it. ``progress`` prints one line
        per iteration to stderr; ``callback(i, posterior, alpha)`` is called after each (i counts from 1).
        A RuntimeWarning says when the final planned cost and the rollout cost differ by more than
        PLAN_ROLLOUT_FACTOR, and why: the fit was cut off by ``max_time`` before its plan settled, or (otherwise)
        with process noise and a large alpha the stochastic posterior is risk seeking (the risk-sensitive
        recursion P~ = (P^-1 + alpha Sigma_eta)^-1 discounts the cost of noise), and its plan is then no
        estimate of what the policy achieves.

        Raises NumericalError naming the (1-based) iteration, its phase and the time step when a covariance
        loses definiteness, a value becomes non-finite or the user's functions fail numerically; its
        ``result`` holds the best iterate so far by the EM objective log p(z* | alpha) (None if none); a
        ValueError, FloatingPointError or LinAlgError raised during the solve, the user's f or h's included,
        is reported so, the original as its ``__cause__``. Any other exception (a KeyError the user's f
        raises, say) propagates as it is, with a note naming the phase and iteration (``error.__notes__``,
        shown in its traceback; raised inside the compiled sweep, a first note names the function and the
        time step). A polish whose starting rollout diverges (EM's monitor gives inf) is skipped.

        With ``starts`` (see the class), every start runs these phases in lock step, one iteration of each
        per round: ``max_time`` bounds them all together, progress lines carry a "start b/B" tag (and one
        line per start closes the fit), ``callback`` is called after every start's iteration, and a start
        that fails numerically is reported in ``result.starts.errors`` while the others go on;
        NumericalError is raised only when every start fails.
        """
        settings = self.task.settings
        iterations = _checks.positive_int("iterations", settings.iterations if iterations is None else iterations)
        refine = _checks.positive_int("refine", settings.refine if refine is None else refine, minimum=0)
        polish = _checks.positive_int("polish", settings.polish if polish is None else polish, minimum=0)
        if tol is not None:
            tol = _checks.positive_float("tol", tol)
        if max_time is not None:
            max_time = _checks.positive_float("max_time", max_time)
        total = iterations + refine + (1 if polish else 0)
        if self.starts is None:
            states = [_Run(self, progress, callback, max_time, total)]
            result = drive(self._phases(states[0], iterations, refine, polish, tol))
        else:
            started, B, states, runs = time.perf_counter(), len(self.starts), [], []
            for b, prior in enumerate(self.starts):
                start = self._start(prior)
                states.append(_Run(start, progress, callback, max_time, total, started, f"start {b}/{B}  "))
                runs.append(start._phases(states[-1], iterations, refine, polish, tol))
            result = fit_starts(runs, self.starts, self.batched, progress)
        _warn_if_plan_disagrees(result, any(state.cut_off for state in states))
        return result

    def _phases(self, run: _Run, iterations: int, refine: int, polish: int, tol: float | None):
        """The phases of ``fit`` as a coroutine: it yields every E-step and rollout cost it needs (an
        :class:`~i2c_fg.multistart.EStepRequest`, a :class:`~i2c_fg.multistart.RolloutRequest` or the two as
        a :class:`~i2c_fg.multistart.FusedRequest`), is sent back the answer or thrown its error, and
        returns the result (:func:`~i2c_fg.multistart.drive` runs it)."""
        try:
            alpha = self.alpha_update.start(self.alpha, self.graph.with_prior(self.prior, self.alpha), self.backend)
        except (NumericalError, np.linalg.LinAlgError) as error:
            raise _located(error, 0, None) from error
        except Exception as error:  # the user's f or h, say: its own type, with where it happened
            run.note(error, "alpha_update.start, before EM iteration 1")
            raise
        prior = self.prior
        for n in range(iterations):
            if run.out_of_time():
                break
            ahead = n + 1 < iterations or refine > 0  # another iteration is expected to follow
            alpha, prior = yield from run.iterate(prior, alpha, self.controller, self.alpha_update, "em", ahead)
            if tol is not None and run.rollout_change() <= tol:
                break
        best_rollout, stalled = run.last_rollout(), 0
        for n in range(refine):
            if run.out_of_time() or stalled >= REFINE_PATIENCE:
                break
            alpha, prior = yield from run.iterate(prior, alpha, "feedback", FixedAlpha(), "refine", n + 1 < refine)
            stalled = stalled + 1 if not run.last_rollout() < best_rollout * (1.0 - REFINE_TOL) else 0
            best_rollout = min(best_rollout, run.last_rollout())
        if polish and self.task.terminal_distribution is None and not run.out_of_time() and run.result is not None:
            yield from run.polish(polish, alpha)
        return run.result

    def _start(self, prior: LinearGaussianPolicy) -> I2C:
        """This solver with another initial control prior: one start of a multi-start fit, which is exactly
        the ordinary fit of ``I2C(task, control_prior=prior, ...)``."""
        solver = copy.copy(self)
        solver.starts, solver.prior, solver.graph = None, prior, self.graph.with_prior(prior, self.alpha)
        return solver


#: The refine phase stops after this many iterations without a rollout cost REFINE_TOL (relative) lower
#: than its best.
REFINE_PATIENCE = 3
REFINE_TOL = 1e-4
#: Planned and rollout costs further apart than this factor trigger a warning (see ``I2C.fit``).
PLAN_ROLLOUT_FACTOR = 10.0
#: The failures inside fit that are reported as a NumericalError at their iteration and phase (any other error,
#: such as one the user's f or h raises, keeps its type and gets a note saying where it happened).
_NUMERICAL = (NumericalError, np.linalg.LinAlgError, ValueError, FloatingPointError)


class _Run:
    """The mutable state of one ``fit``: records, the current and best results, progress and timing (``started``:
    the clock of ``max_time``, shared by the starts of a multi-start; ``tag`` prefixes the progress lines)."""

    def __init__(self, solver: I2C, progress: bool, callback, max_time: float | None, total: int,
                 started: float | None = None, tag: str = "") -> None:
        self.solver, self.task, self.progress, self.callback = solver, solver.task, progress, callback
        self.max_time, self.total, self.tag = max_time, total, tag
        self.started = time.perf_counter() if started is None else started
        self.records: list[tuple] = []
        self.phases: list[str] = []
        self.graph = solver.graph
        self.ahead = None  # (prior, alpha, graph, E-step answer) computed ahead for the next iteration
        self._latest = self._best = None  # (I2CResult without its history, the number of records it has)
        self.polished: Polished | None = None  # the polish phase's Gauss-Newton run
        self.covariance = self.task.terminal_distribution is not None
        self.cut_off = False  # max_time stopped the fit

    @property
    def result(self) -> I2CResult | None:
        """The result of the last iteration (None before one)."""
        return self._with_history(self._latest)

    @property
    def best(self) -> I2CResult | None:
        """The result of the iteration with the highest log p(z* | alpha) so far (None before one)."""
        return self._with_history(self._best)

    def _with_history(self, kept) -> I2CResult | None:
        if kept is None:
            return None
        result, n = kept
        columns = np.array(self.records[:n], dtype=np.float64).T
        return result._replace(history=History(*columns, phase=np.array(self.phases[:n])), polish=self.polished)

    def out_of_time(self) -> bool:
        """Whether ``max_time`` is spent (then ``cut_off`` is set: the fit stops short of its plan)."""
        if self.max_time is not None and time.perf_counter() - self.started > self.max_time:
            self.cut_off = True
        return self.cut_off

    def last_rollout(self) -> float:
        return self.records[-1][6] if self.records else float("inf")

    def rollout_change(self) -> float:
        """Relative change of the rollout cost over the last iteration (inf before two)."""
        if len(self.records) < 2:
            return float("inf")
        previous, now = self.records[-2][6], self.records[-1][6]
        return abs(now - previous) / max(abs(previous), 1e-300)

    def iterate(self, prior, alpha: float, controller: str, alpha_update, phase: str, ahead: bool = False):
        """One E-step and M-step (the E-step and the rollout cost requested from the driver); returns the next
        (alpha, prior). ``ahead``: another iteration is expected, so its E-step is requested now with this
        one's rollout cost (a :class:`~i2c_fg.multistart.FusedRequest`: the rollout rides along its forward
        sweep) and kept for it; the same numbers as one after the other, and one E-step wasted when the fit
        stops early instead."""
        solver, i = self.solver, len(self.records) + 1
        start = time.perf_counter()
        try:
            beta = solver.beta(i) if self.covariance else float("nan")
            computed, self.ahead = self.ahead, None
            if computed is not None and computed[0] is prior and computed[1] == alpha:
                graph, answer = computed[2], computed[3]
                if isinstance(answer, Exception):  # this iteration's E-step failed when it was computed ahead
                    raise answer
                posterior, fwd = answer
            else:
                graph = self.graph.with_prior(prior, alpha)
                if self.covariance:
                    graph = graph.with_beta(beta)
                posterior, fwd = yield EStepRequest(graph, solver.backend, solver.smoother, self.covariance)
            if not np.isfinite(posterior.total_cost):
                raise NumericalError("non-finite expected cost in the posterior")
            new_alpha = alpha_update.update(alpha, posterior)
            new_prior = CONTROLLERS[controller](posterior, prior)
            kl = terminal_kl(self.task, posterior.policy(), solver.backend) if self.covariance else float("nan")
            monitor = RolloutRequest(self.task, posterior.policy(), _rollout_cost)
            if ahead and not self.covariance:
                following = graph.with_prior(new_prior, new_alpha)
                answer, achieved = yield FusedRequest(EStepRequest(following, solver.backend, solver.smoother),
                                                      monitor)
                self.ahead = (new_prior, new_alpha, following, answer)
            else:
                achieved = yield monitor
        except _NUMERICAL as error:
            raise _located(error, i, self.best, phase) from error
        except Exception as error:
            self.note(error, fit_location(i, phase))
            raise
        self._record(i, graph, posterior, fwd, alpha, new_alpha, new_prior, beta, kl, achieved,
                     time.perf_counter() - start, phase)
        return new_alpha, new_prior

    def polish(self, iterations: int, alpha: float) -> None:
        """The convergence phase (``i2c_fg.converge``): kept only when it lowers the rollout cost; skipped
        when the rollout it would start from diverges (EM's monitor gives inf: nothing to polish about)."""
        if not np.isfinite(self.last_rollout()):
            return
        solver, i = self.solver, len(self.records) + 1
        start = time.perf_counter()
        try:
            polished = self.polished = polish_plan(self.task, self.result.policy, iterations=iterations)
            if not polished.cost < self.last_rollout():
                return
            graph = self.graph.with_prior(polished.prior, alpha)
            posterior, fwd = yield EStepRequest(graph, solver.backend, solver.smoother)
            achieved = yield RolloutRequest(self.task, posterior.policy(), _rollout_cost)
        except _NUMERICAL as error:
            raise _located(error, i, self.best, "polish") from error
        except Exception as error:
            self.note(error, fit_location(i, "polish"))
            raise
        if not achieved < self.last_rollout():
            return
        self._record(i, graph, posterior, fwd, alpha, alpha, posterior.policy(), float("nan"), float("nan"),
                     achieved, time.perf_counter() - start, "polish")

    def note(self, error: Exception, where: str) -> None:
        """Say where in the fit an error that is not numerical (the user's f or h raised, say) happened, as a
        note on the error itself: its type stays the user's to catch."""
        tag = f" ({self.tag.strip()})" if self.tag else ""  # a multi-start's "start b/B"
        error.add_note(f"(raised in I2C.fit{tag}, {where})")

    def _record(self, i, graph, posterior, fwd, alpha, new_alpha, new_prior, beta, kl, achieved, elapsed,
                phase) -> None:
        self.graph = graph
        self.records.append((alpha, posterior.total_cost, posterior.log_likelihood, elapsed, beta, kl, achieved))
        self.phases.append(phase)
        kept = graph.without_terminal_distribution() if self.covariance else graph
        # the history is formed when a result is handed out (result, best): forming it here made an iteration O(i)
        self._latest = (I2CResult(posterior.policy(), posterior, None, new_alpha, new_prior, kept, fwd.linearization),
                        len(self.records))
        if self._best is None or not posterior.log_likelihood <= self._best[0].posterior.log_likelihood:
            self._best = self._latest
        if self.progress:
            extra = f"  beta {beta:8.4g}  KL(x_T) {kl:10.4g}" if self.covariance else ""
            phase_tag = "" if phase == "em" else f" {phase}"
            print(f"{self.tag}iter {i:4d}/{self.total}  cost {posterior.total_cost:12.6g}  rollout {achieved:12.6g}  "
                  f"alpha {alpha:10.4g}  log p(z*) {posterior.log_likelihood:12.6g}{extra}  "
                  f"{1e3 * elapsed:8.2f} ms{phase_tag}", file=sys.stderr)
        if self.callback is not None:
            self.callback(i, posterior, alpha)


def _rollout_cost(task: Task, policy) -> float:
    """Noise-free rollout cost of the policy's mean; inf when the rollout overflows (a policy that falls over
    is a bad policy, not a numerical failure of the E-step)."""
    with np.errstate(over="ignore", invalid="ignore"):
        cost = rollout_cost(task, policy)
    return cost if np.isfinite(cost) else float("inf")


def _warn_if_plan_disagrees(result, cut_off: bool) -> None:
    """Warn when the final planned and rollout costs differ by more than PLAN_ROLLOUT_FACTOR, saying why: a fit
    that max_time cut off (``cut_off``) stopped before its plan settled; otherwise the usual cause is a risk
    seeking stochastic posterior."""
    if result is None:
        return
    planned, achieved = result.posterior.total_cost, result.history.rollout_cost[-1]
    if planned > 0 and achieved > 0 and max(planned / achieved, achieved / planned) > PLAN_ROLLOUT_FACTOR:
        if cut_off:
            why = (f"max_time cut the fit off after {result.history.iterations} iterations, before the plan "
                   "settled (give it more time)")
        else:
            why = ("with process noise and a large alpha the stochastic posterior is risk seeking; plan "
                   "certainty-equivalent with stochastic=False, or lower alpha")
        warnings.warn(f"the planned cost {planned:.4g} and the noise-free rollout cost {achieved:.4g} of the "
                      f"policy differ by more than {PLAN_ROLLOUT_FACTOR:g}x: the plan is no estimate of what the "
                      f"policy achieves ({why})", RuntimeWarning, stacklevel=3)


def _located(error: Exception, iteration: int, best, phase: str | None = None) -> NumericalError:
    """Any numerical failure inside fit as a NumericalError at its (1-based) iteration of ``phase``, carrying
    ``best``."""
    if isinstance(error, NumericalError):
        return error.at_iteration(iteration, best, phase)
    return NumericalError(f"{type(error).__name__}: {error}").at_iteration(iteration, best, phase)


def default_beta(task: Task) -> BetaSchedule:
    """The terminal distribution's schedule when none is given: beta = 0 (the target itself) when the
    dynamics are affine without action limits, since the E-step is then exact and EM only has to repeat it
    until both boundaries hold; otherwise the harmonic annealing beta_i = 1 / i (the robust choice of
    measured: beta = 0 at once diverges on the pendulum)."""
    exact = task.dynamics.affine(task.horizon) is not None and task.action_limits is None
    return FixedBeta(0.0) if exact else HarmonicBeta()


def initial_prior(task, control_prior) -> LinearGaussianPolicy:
    """The control prior over the whole task (T steps) from None (N(0, I)), a Gaussian N(mu_u, Sigma_u) or a
    LinearGaussianPolicy of the task's horizon and dimensions (validated)."""
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    if control_prior is None:
        return LinearGaussianPolicy.open_loop(np.zeros(du), np.eye(du), T, dx)
    if isinstance(control_prior, Gaussian):
        if control_prior.dim != du:
            raise ValueError(f"control_prior must have dimension du = {du}, got {control_prior.dim}")
        _checks.symmetric_psd("control_prior cov", control_prior.cov, definite=True)
        return LinearGaussianPolicy.open_loop(control_prior.mean, control_prior.cov, T, dx)
    if isinstance(control_prior, LinearGaussianPolicy):
        if (control_prior.horizon, control_prior.dim_u, control_prior.dim_x) != (T, du, dx):
            raise ValueError(f"control_prior must have horizon {T}, dim_u {du}, dim_x {dx}, got "
                             f"{control_prior.horizon}, {control_prior.dim_u}, {control_prior.dim_x}")
        return control_prior
    raise ValueError(f"control_prior must be a Gaussian or a LinearGaussianPolicy, got {type(control_prior).__name__}")
