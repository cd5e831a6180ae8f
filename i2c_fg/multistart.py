"""Multi-start EM: B independent fits of one task in lock step, the best one kept.

Start b is the ordinary fit (:meth:`i2c_fg.I2C.fit`, every phase) from its own initial control prior:

    pi^0_t(u | x) = N(K_t x + k_t, Sigma_t)                          (the solver's control prior)
    pi^b_t(u | x) = N(K_t x + k_t + spread L_t eps^b_t, Sigma_t),    L_t L_t^T = Sigma_t,  eps^b_t ~ N(0, I)

for b = 1..B-1 (the prior means drawn from the prior itself, scaled by ``spread``; one seeded
``numpy.random.Generator`` draws eps^1, eps^2, ... in that order, so start b's prior does not depend on
B), or priors the user gives. The result is the start with the lowest final noise-free rollout cost
(``history.rollout_cost[-1]``, the measure ``fit`` itself monitors); ties go to the lower index, so the
ordinary fit (start 0) wins unless another start is strictly better.

Each start's fit is a coroutine (``I2C._phases``) that yields every E-step it needs as an
:class:`EStepRequest` and every noise-free rollout cost of its posterior controller (the monitor) as a
:class:`RolloutRequest`, or the two as one :class:`FusedRequest` when another iteration follows (the rollout
rides along the next E-step's forward sweep). :func:`drive` answers one coroutine's requests in turn (that
is the ordinary fit); :func:`fit_starts` advances all B coroutines to their next request, answers the
round's requests together, and repeats until every start has returned or failed. Answering a round together
is where the starts are batched: the forward sweeps run side by side in one compiled call, one call of
each model function per step on the stacked points of all starts, each start's monitor riding along
(:func:`i2c_fg.estep.forward_batch`; graphs of other shapes step in Python, their calls stacked the same
way), and the rollouts that do not ride along are stepped as one batch, one call of f per step on the B
states. Both give the numbers of B separate fits (the functions are batched over rows). A start whose
E-step or M-step fails numerically (NumericalError) is reported and dropped; the others go on.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Generator, Sequence
from typing import Any, NamedTuple

import numpy as np

from . import _checks
from .covariance import terminal_estep
from .estep import estep, estep_batch
from .gaussian import NumericalError, fit_location
from .graph import ControlGraph
from .policy import LinearGaussianPolicy
from .problem import Task
from .rollout import is_compiled, rollout, summed_costs

#: The default scale of the perturbation of starts 1.. (in prior standard deviations; see the module
#: docstring). Measured on the double cart-pole (``benchmarks/multistart.py``).
SPREAD = 1.0


class EStepRequest(NamedTuple):
    """One E-step a fit needs: the graph, the backend and backward pass; ``terminal`` for covariance
    control's :func:`~i2c_fg.covariance.terminal_estep` (the terminal marginal set, then RTS)."""

    graph: ControlGraph
    backend: Any
    smoother: str
    terminal: bool = False

    def compute(self):
        """(posterior, forward messages) of this E-step, computed on its own."""
        if self.terminal:
            return terminal_estep(self.graph, self.backend)
        return estep(self.graph, self.backend, self.smoother)


class RolloutRequest(NamedTuple):
    """The fit's monitor: ``measure(task, policy)``, the noise-free rollout cost of the policy's mean from the
    mean x_0 (inf when the rollout overflows)."""

    task: Task
    policy: LinearGaussianPolicy
    measure: Callable[[Task, LinearGaussianPolicy], float]

    def compute(self) -> float:
        return self.measure(self.task, self.policy)


class FusedRequest(NamedTuple):
    """The next iteration's E-step and this iteration's monitor in one forward sweep: where the sweep runs
    compiled with a dynamics function, the rollout of ``rollout.policy`` rides along it (one more row in each
    call of f, :func:`i2c_fg.estep.forward`), so the monitor costs no calls of f of its own; elsewhere the
    two are computed one after the other. The answer is (the E-step's (posterior, forward messages), or
    the exception it raised: it belongs to the next iteration; the rollout cost, as ``rollout.compute()``
    gives it, to round-off: non-finite is inf). The rollout's measure is taken to be the noise-free rollout
    cost of the policy's mean (EM's monitor): a rode-along trajectory is costed by
    :func:`~i2c_fg.rollout.summed_costs`."""

    estep: EStepRequest
    rollout: RolloutRequest

    @property
    def riding(self) -> tuple:
        """The controller whose rollout rides along the sweep: (x0, K, k)."""
        policy, task = self.rollout.policy, self.rollout.task
        return task.x0.mean, policy.K, policy.k

    def compute(self):
        request = self.estep
        try:
            answer = (request.compute() if request.terminal  # covariance control's E-step: nothing rides along
                      else estep(request.graph, request.backend, request.smoother, rollout=self.riding))
        except Exception as error:  # the next iteration's failure: it raises it there
            answer = error
        return self.finish(answer)

    def finish(self, answer):
        """The answer from the E-step's (its rode-along rollout's cost, or the rollout computed on its own)."""
        trajectory = None if isinstance(answer, Exception) else answer[1].rollout
        if trajectory is None:
            return answer, self.rollout.compute()
        with np.errstate(over="ignore", invalid="ignore"):
            cost = float(summed_costs(self.rollout.task, trajectory[0][None], trajectory[1][None])[0])
        return answer, cost if np.isfinite(cost) else float("inf")


class Starts(NamedTuple):
    """Every start of a multi-start fit, start 0 first (B entries each).

    priors: each start's initial control prior; rollout_cost [B]: the final noise-free rollout cost of
    each start's result (inf for a start that failed or ran no iteration); best: the index of the
    returned result; results: each start's I2CResult (None when it failed: see errors); errors: the
    NumericalError of each failed start (None otherwise; its ``result`` holds the start's best iterate);
    time [R] and active [R]: the wall time (s) of each lock-step round that computes E-steps (an E-step,
    M-step and rollout of every start still running: each round's rollouts ride along the next E-steps)
    and how many starts it served. (Each start's own ``history.time`` spans its iteration in lock step, the
    other starts' work in that round included.)
    """

    priors: tuple[LinearGaussianPolicy, ...]
    rollout_cost: np.ndarray
    best: int
    results: tuple
    errors: tuple[NumericalError | None, ...]
    time: np.ndarray
    active: np.ndarray

    @property
    def count(self) -> int:
        return len(self.priors)

    @property
    def failed(self) -> tuple[int, ...]:
        """The indices of the starts that failed."""
        return tuple(b for b, error in enumerate(self.errors) if error is not None)

    def __repr__(self) -> str:  # the fields hold every start's whole result: the summary instead
        costs = np.array2string(np.asarray(self.rollout_cost), precision=6)
        return f"Starts(count={self.count}, best={self.best}, rollout_cost={costs}, failed={self.failed})"


# --- the starts' priors (validated at the boundary) -------------------------------------------------

def start_priors(base: LinearGaussianPolicy, starts, seed, spread, as_prior: Callable[[Any], LinearGaussianPolicy]):
    """The initial control prior of every start, or None for the ordinary single fit (``starts`` None).

    base: the solver's prior (start 0); starts: B (an integer >= 1: starts 1..B-1 perturb base as in the
    module docstring) or a non-empty sequence of control priors for starts 1.., each made a policy by
    ``as_prior`` (which validates it); seed: an integer >= 0 or a numpy Generator (default 0), and spread
    > 0 (default SPREAD), only with an integer B. Raises ValueError naming what was wrong.
    """
    if starts is None:
        if seed is not None or spread is not None:
            raise ValueError("seed and spread draw the priors of a multi-start; pass starts=B with them "
                             f"(got starts=None, seed={seed!r}, spread={spread!r})")
        return None
    if isinstance(starts, (int, np.integer)) and not isinstance(starts, bool):
        B = _checks.positive_int("starts", starts)
        rng = _generator(seed)
        spread = SPREAD if spread is None else _checks.positive_float("spread", spread)
        L = np.linalg.cholesky(base.cov)  # base.cov is validated positive definite
        eps = rng.standard_normal((B - 1, *base.k.shape))
        return (base, *(LinearGaussianPolicy(base.K, base.k + spread * np.einsum("tij,tj->ti", L, e), base.cov)
                        for e in eps))
    if isinstance(starts, (str, bytes)) or not isinstance(starts, Sequence):
        raise ValueError(f"starts must be a positive integer B or a sequence of control priors (Gaussian or "
                         f"LinearGaussianPolicy) for starts 1.., got {type(starts).__name__}")
    if seed is not None or spread is not None:
        raise ValueError("seed and spread draw perturbed priors for starts=B; with a sequence of priors they are "
                         f"unused (got seed={seed!r}, spread={spread!r})")
    if len(starts) == 0:
        raise ValueError("starts as a sequence gives the control priors of starts 1.. (start 0 is the solver's "
                         "own prior) and must not be empty")
    priors = [base]
    for b, prior in enumerate(starts, 1):
        try:
            priors.append(as_prior(prior))
        except ValueError as error:
            raise ValueError(f"starts[{b - 1}] (the prior of start {b}): {error}") from None
    return tuple(priors)


def _generator(seed) -> np.random.Generator:
    if seed is None:
        return np.random.default_rng(0)
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0 or a numpy.random.Generator, got {seed!r}")
    return np.random.default_rng(int(seed))


# --- driving the fit coroutines ---------------------------------------------------------------------

#: A fit coroutine (``I2C._phases``): yields requests, is sent their answers, returns an I2CResult or None.
Run = Generator[EStepRequest | RolloutRequest | FusedRequest, Any, Any]


def drive(run: Run):
    """Run one fit coroutine to its end, computing each E-step and rollout it requests on its own (an error is
    thrown into the coroutine, which locates it); returns the coroutine's result."""
    try:
        request = next(run)
        while True:
            answer, error = _attempt(request.compute)
            request = run.send(answer) if error is None else run.throw(error)
    except StopIteration as stop:
        return stop.value


def _attempt(compute: Callable[[], Any]) -> tuple[Any, Exception | None]:
    try:
        return compute(), None
    except Exception as error:  # handed to the coroutine that asked, which decides what it means
        return None, error


def fit_starts(runs: Sequence[Run], priors: Sequence[LinearGaussianPolicy], batched: bool, progress: bool):
    """Run the starts' fit coroutines in lock step (module docstring) and return the best start's result
    with the report of every start as its ``starts`` (None when no start ran an iteration, as ``fit``).

    batched: answer a round's sweeps and rollouts together (:func:`answer_round`). progress:
    print a line per failed start and one per start at the end (the runs tag their own iteration lines).
    Raises NumericalError when every start fails (start 0's error, its result carrying the report).
    """
    B = len(runs)
    results: list = [None] * B
    errors: list[NumericalError | None] = [None] * B
    pending: dict[int, EStepRequest | RolloutRequest | FusedRequest] = {}

    def advance(b: int, answer=None, error: Exception | None = None, first: bool = False) -> None:
        run = runs[b]
        try:
            if first:
                request = next(run)
            elif error is not None:
                request = run.throw(error)
            else:
                request = run.send(answer)
        except StopIteration as stop:
            results[b] = stop.value
        except NumericalError as failure:
            errors[b] = failure
            if progress:
                print(f"start {b}/{B}  failed: {failure}", file=sys.stderr)
        else:
            pending[b] = request

    for b in range(B):
        advance(b, first=True)
    times, active = [], []
    while pending:
        started = time.perf_counter()
        live = sorted(pending)
        requests = [pending.pop(b) for b in live]
        estep_round = any(isinstance(r, (EStepRequest, FusedRequest)) for r in requests)
        for b, (answer, error) in zip(live, answer_round(requests, batched)):
            advance(b, answer, error)
        if estep_round or not times:  # a round of E-steps (the previous iteration's rollouts ride along them)
            times.append(0.0)
            active.append(len(live))
        times[-1] += time.perf_counter() - started
    cost = np.array([np.inf if r is None else float(r.history.rollout_cost[-1]) for r in results])
    ran = [b for b in range(B) if results[b] is not None]
    best = min(ran, key=lambda b: (cost[b], b)) if ran else 0
    report = Starts(tuple(priors), cost, best, tuple(results), tuple(errors), np.array(times),
                    np.array(active, dtype=int))
    if progress:
        for b in range(B):
            state = (f"failed at {fit_location(errors[b].iteration, errors[b].phase)}" if errors[b] is not None
                     else "ran no iteration" if results[b] is None
                     else f"final rollout {cost[b]:12.6g}  {results[b].history.iterations} iterations")
            print(f"start {b}/{B}  {state}" + ("  (best)" if ran and b == best else ""), file=sys.stderr)
    if all(error is not None for error in errors):
        first = errors[0]
        partial = None if first.result is None else first.result._replace(starts=report)
        raise NumericalError(f"every one of the {B} starts failed; start 0: {first.detail}", first.time_step,
                             first.iteration, partial, phase=first.phase)
    if not ran:
        return None
    return results[best]._replace(starts=report)


def answer_round(requests: Sequence, batched: bool) -> list[tuple[Any, Exception | None]]:
    """(answer, error) for each request of a round. Batched: E-steps (plain or fused with a rollout) on one
    backend and backward pass go through :func:`i2c_fg.estep.estep_batch` together (one compiled call of
    all the sweeps, the rollouts riding along), and rollouts of one Python-stepped task and measure through
    :func:`rollout_costs` (the same numbers as one by one, to round-off); the rest, and every request when
    not batched, are computed on their own."""
    out: list = [None] * len(requests)
    esteps: dict[tuple, list[int]] = {}
    rollouts: dict[tuple, list[int]] = {}
    separate: dict[int, Any] = {}  # fused requests whose rollout did not ride along: their E-step's answer
    for j, request in enumerate(requests):
        if batched and isinstance(request, FusedRequest) and not request.estep.terminal:
            esteps.setdefault((id(request.estep.backend), request.estep.smoother), []).append(j)
        elif batched and isinstance(request, EStepRequest) and not request.terminal:
            esteps.setdefault((id(request.backend), request.smoother), []).append(j)
        elif batched and isinstance(request, RolloutRequest) and not is_compiled(request.task):
            rollouts.setdefault((id(request.task), request.measure), []).append(j)
        else:
            out[j] = _attempt(request.compute)
    for members in esteps.values():
        if len(members) == 1:  # nothing to stack: the ordinary E-step (compiled, numpy models called back)
            out[members[0]] = _attempt(requests[members[0]].compute)
            continue
        plain = [requests[j].estep if isinstance(requests[j], FusedRequest) else requests[j] for j in members]
        riding = [requests[j].riding if isinstance(requests[j], FusedRequest) else None for j in members]
        answers = estep_batch([r.graph for r in plain], plain[0].backend, plain[0].smoother, riding)
        for j, answer in zip(members, answers):
            if not isinstance(requests[j], FusedRequest):
                out[j] = (None, answer) if isinstance(answer, Exception) else (answer, None)
            elif isinstance(answer, Exception) or answer[1].rollout is None:  # nothing rode: a rollout of its own,
                separate[j] = answer  # stepped below with the others of its task
                if not is_compiled(requests[j].rollout.task):
                    rollouts.setdefault((id(requests[j].rollout.task), requests[j].rollout.measure), []).append(j)
                else:
                    out[j] = _attempt(lambda j=j, answer=answer: requests[j].finish(answer))
            else:  # a rollout error is this iteration's, an E-step's the next
                out[j] = _attempt(lambda j=j, answer=answer: requests[j].finish(answer))
    for members in rollouts.values():
        alone = [requests[j].rollout if j in separate else requests[j] for j in members]
        for j, (cost, error) in zip(members, rollout_costs(alone)):
            out[j] = ((separate[j], cost), None) if j in separate and error is None else (cost, error)
    return out


class _Rows:
    """B policies as one batched policy: row b of the states goes through policy b (each on its own row,
    as its own rollout would call it)."""

    def __init__(self, policies: Sequence[LinearGaussianPolicy]) -> None:
        self.policies = policies

    def __call__(self, t: int, x: np.ndarray, rng=None) -> np.ndarray:
        return np.concatenate([policy(t, x[b:b + 1]) for b, policy in enumerate(self.policies)])


def rollout_costs(requests: Sequence[RolloutRequest]) -> list[tuple[float | None, Exception | None]]:
    """(cost, None) or (None, error) for rollout requests of one task: the B rollouts stepped as one batch
    (one call of f per step on the B states), each cost as the request's measure gives it (non-finite:
    inf); when the batch raises, each request is computed on its own."""
    if len(requests) == 1:
        return [_attempt(requests[0].compute)]
    task = requests[0].task
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            x, u = rollout(task, _Rows([r.policy for r in requests]), np.tile(task.x0.mean, (len(requests), 1)))
            costs = task.trajectory_cost(x, u).sum(axis=1)
    except Exception:
        return [_attempt(r.compute) for r in requests]
    return [(float(cost) if np.isfinite(cost) else float("inf"), None) for cost in costs]
