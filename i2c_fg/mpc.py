"""Receding-horizon i2c (and iLQR) with state estimation: the paper's partially observed MPC.

A task of horizon T is controlled one step at a time by re-planning over a window of H <= T steps.
The window at control step t is the task of horizon H

    stage factors   z*_{t+j} = z*[min(t+j, T-1)],  Theta[min(t+j, T-1)]          j = 0..H-1
    terminal factor on the window's last state x_{t+H}: target x*[min(t+H, T-1)], weight Theta_T
    initial factor  x_t ~ N(m_t, P_t), the current belief

where x*[s] is the state part of the stage target z*[s] (the reference moves with the window), or the
task's terminal target when t + H >= T or when the features are not z = [x; u]. Its dynamics are the task's
(time-invariant) dynamics, its cost factors all carry the window's one alpha.

i2c (the paper's MPC section, the research code's schedule). Start (t = 0): alpha_0 = closed form under
the simulated prior (the control prior propagated through the model without the cost); W EM iterations at
alpha_0 (E-step, then the prior update: open loop keeps the posterior u-marginals, feedback the posterior
conditionals p(u_t | x_t)); then
alpha = closed form under the propagation of the prior W iterations produced (for open loop a joint with
Cov(x, u) = 0, consistent and PSD), frozen from then on. Every step t:

1. the belief N(m_t, P_t) of x_t (the filter of :mod:`i2c_fg.estimation`, or the true state when fully observed);
2. n sweeps (E-step + prior update, alpha fixed);
3. apply the posterior mean action of the window's first step given the belief, clipped:
   u_t = sat(K_0 m_t + k_0) = sat(mu_u,0 + K_0 (m_t - mu_x,0)) (``applied="smoothed"`` applies mu_u,0, the
   original code's choice; they differ when a wide P_t lets the cost move the smoothed x_0);
4. shift: drop cell 0, keep the others' priors, append the task's control prior at step t+H (clamped to T-1),
   rebuild the targets for the window at t+1 (the terminal factor moves to the new last state).

The prior's covariance (``prior_covariance``). "posterior" (the paper's): the prior update keeps the
posterior's covariance, as EM does. A cell is swept once per control step while it travels
through the window, so by the time it is applied it has been through up to W + n H sweeps, and posterior policy
iteration with a shrinking prior covariance is a proximal step of shrinking size: each sweep moves the plan by
a factor ~1/n of a Newton step (converge.py: the gap falls like 1 / iteration). On a 10-step window this is
harmless; on the cart-pole's long window the plan freezes far from its window's optimum (measured, the
swing-up window H = 400 from hanging after the warm start: 114,216 against 76,457 for box-DDP on the same
window; W = 30: 118,921) and the episode on the PyBullet plant does not swing up (114,608). "task": the prior
update keeps the posterior's controller K_t x + k_t but the covariance is the task's control prior Sigma_u at
the cell's time: a fixed step size (at a fixed point the gains are still the local Riccati gains,
K = -Q_uu^-1 Q_ux, whatever Sigma_u), and the plan follows its window's optimum (same windows: 82,395 and
81,437; closed loop 76,784). "task" is the default for both tasks: on the quadcopter it measured lower on
every cell of the table (seeds 0 - 3: FB 19.4 - 19.7 against 24.3 - 24.7 at both sensor noises, FF 22.0 -
26.4 against 34.8 - 47.9, and FF completes the flip; ``benchmarks/results/mpc`` has the 50-seed table).

iLQR-MPC (the baseline, same window, filter and evaluation): box-DDP (:func:`i2c_fg.baselines.ilqr`) on the
window task from x_0 = m_t with the weights scaled by ``ilqr_cost_scale`` (the original's / 1e3), W iterations
at the start and n per step, warm-started from the previous window's controller shifted like i2c's prior and
rolled out from m_t: open loop replays the nominal actions ubar_{1:}, feedback u = ubar + K (x - xbar) (the
same u = K x + k policy type). Applied: sat(ubar_0 + K_0 (m_t - xbar_0)) = sat(ubar_0).

Quirks of the original code avoided, each tested in tests/test_mpc.py: appended cells used the
uncalibrated alpha (here the window has one alpha); the terminal cost stayed on the first window's last
cell (here it is rebuilt at the window's end every step); the terminal target was the final goal, not
the reference; the fully observed MPC was broken (``observation="full"`` works); the filter had no Joseph
form or symmetrisation (see estimation); the sensor's right-end velocity (see tasks.quadcopter); the open
loop calibration propagated an inconsistent joint covariance.

The filter is kept separate from the plan's graph (a fixed-lag graph of past measurement factors needs
past actions as constants and a backward pass that stops at x_t, which the E-step does not offer); it is
built from the same typed steps, and with L = 0 lags the one-graph design is exactly this filter.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import _checks, tasks
from .baselines import ilqr
from .em import CONTROLLERS as PRIOR_UPDATES
from .em import CalibratedAlpha, initial_prior
from .estep import Posterior, estep
from .estimation import KalmanFilter, check_sensor
from .gaussian import Gaussian, NumericalError, psd_root
from .graph import ControlGraph
from .inference import resolve
from .output import OutputDir, OutputError, UsageError
from .plant import make_plant
from .plotting import gif
from .policy import LinearGaussianPolicy
from .problem import QuadraticCost, Task
from .tasks import cartpole, quadcopter

Array = np.ndarray

METHODS = ("i2c", "ilqr")
CONTROLLERS = ("open_loop", "feedback")
OBSERVATIONS = ("partial", "full")
APPLIED = ("conditional", "smoothed")
PLANTS = ("model", "pybullet")
CALIBRATIONS = ("closed_form", "none")
PRIOR_COVARIANCES = ("posterior", "task")

#: Window H, sweeps per step n, warm-start iterations W, the alpha calibration and the prior covariance by task
#: name (the quadcopter: the research code's configuration; the cart-pole: ours). The quadcopter keeps its
#: alpha = 1: the closed-form calibration (measured: 0.0066 under the simulated prior, 0.085 after the warm start)
#: is dominated by the first window's unavoidable tracking error and leaves the plan at the tight hover prior
#: (Sigma_u = 0.01 I): the episode costs 39,000 and never flips.
#: The cart-pole's window must hold the swing-up: the whole-task plan pumps at the force limit until step 211 and
#: is within 8 degrees of upright from step 319 (1.28 s). Shorter windows plan for a window, not for the task: the
#: optimum of the window from hanging (box-DDP) ends at cos theta = 0.25 for H = 250, 0.65 for H = 300, 0.94 for
#: H = 400; with H = 100 and the "posterior" covariance the plan stays at the symmetric stationary point u = 0 below
#: the pivot for the whole episode; near upright the window's own optimum lets the pole fall for H <= 100 (0.2 rad:
#: first action 0.47 N for H = 50, 1.49 N for H = 100, 4.2 N for H = 200), because the angle cost
#: sin^2 + 100 (1 - cos)^2 ~ theta^2 is as cheap as the force's u^2 and the terminal factor carries one step's
#: weight. Measured on the PyBullet plant with the push (seed 0, "task" covariance): H = 200 117,364 (falls),
#: 250 77,360, 300 80,255, 400 76,784 (76,856 and 76,790 with W = 50 and 200; H = 250 with W = 200: 118,973,
#: H = 500: 102,148). Both tasks plan with the "task" covariance (the module docstring).
DEFAULTS: Mapping[str, Mapping[str, int | str]] = {
    "quadcopter": {**quadcopter.MPC, "calibration": "none", "prior_covariance": "task"},
    "cartpole": {"window": 400, "sweeps": 1, "warm_start": 100, "prior_covariance": "task"},
}
#: The quadcopter's iLQR weights were the task's / 1e3 (the research code's iLQR-MPC).
ILQR_COST_SCALE = 1e-3


class Window(NamedTuple):
    """The planner's state between control steps: the window's first step ``start`` (task time), its frozen
    ``alpha`` (nan for iLQR) and the control ``prior`` u_j ~ N(K_j x + k_j, Sigma_j), j = 0..H-1 (for iLQR:
    the warm-start controller)."""

    start: int
    alpha: float
    prior: LinearGaussianPolicy


class Plan(NamedTuple):
    """One control step's plan: the action to apply (saturated) [du], the window after the sweeps (prior
    updated, not yet shifted), the i2c posterior (None for iLQR) and the iLQR result (None for i2c)."""

    action: Array
    window: Window
    posterior: Posterior | None
    baseline: object | None


class Episode(NamedTuple):
    """A closed-loop episode (time first).

    states [T+1, dx] (true); actions [T, du] (applied, saturated); belief_mean [T, dx], belief_cov [T, dx, dx]
    (the plans' x_t priors); measurements [T, dim_y] or None (fully observed); cost: the task's score of
    (states, actions); success: the task's episode criterion (None when it has none); step_time [T]: wall
    seconds of each control step's planning (filter excluded; step 0 excludes the warm start);
    warm_start_time; alpha: the frozen alpha (nan for iLQR).
    """

    states: Array
    actions: Array
    belief_mean: Array
    belief_cov: Array
    measurements: Array | None
    cost: float
    success: bool | None
    step_time: Array
    warm_start_time: float
    alpha: float


def _scores(task: Task) -> tuple[Callable[[Array, Array], float], Callable[[Array], bool | None], bool]:
    """The task's episode score, success criterion and whether the score is defined for a partial episode: the
    quadcopter's own (evaluation_cost over the steps run, episode_success); otherwise the total trajectory cost
    (whole episodes only) with the cart-pole's :func:`~i2c_fg.tasks.cartpole.episode_success` (upright over the
    last 100 states) or ``task.success`` at the final state."""
    if isinstance(task.params, quadcopter.QuadcopterParams):
        return quadcopter.evaluation_cost, quadcopter.episode_success, True

    def cost(x: Array, u: Array) -> float:
        return float(task.trajectory_cost(x, u).sum())

    def success(x: Array) -> bool | None:
        if task.name == "cartpole":
            return cartpole.episode_success(x)
        return None if task.success is None else bool(task.success(x[-1]))

    return cost, success, False


def _steps(policy: LinearGaussianPolicy, index: Array) -> LinearGaussianPolicy:
    return LinearGaussianPolicy(policy.K[index], policy.k[index], policy.cov[index])


def _choice(name: str, value, options: tuple[str, ...]) -> str:
    if value not in options:
        raise ValueError(f"{name} must be one of {', '.join(options)}, got {value!r}")
    return value


@dataclass(frozen=True)
class MPC:
    """Receding-horizon control of ``task`` with ``method`` "i2c" or "ilqr" (module docstring).

    window, sweeps and warm_start left None come from :data:`DEFAULTS` for the tasks it holds (the quadcopter,
    the cart-pole) and must be given for any other task (ValueError otherwise); inference, alpha and
    control_prior left None come from ``task.settings``. controller: "feedback" or "open_loop"; window: H
    (1..T); sweeps: n >= 1 per control step; warm_start: W >= 0 iterations at the start; observation: "partial"
    (filter over ``sensor``, default ``task.measurement``) or "full" (the belief is N(x_t, state_cov), state_cov
    default ``task.x0.cov``); applied: "conditional" (K_0 m + k_0) or "smoothed" (mu_u,0); stochastic: plan with
    Sigma_eta; filter_backend: the filter's moment matching (default: ``inference``); prior_covariance:
    "posterior" or "task", the covariance the prior update keeps (module docstring; default from
    :data:`DEFAULTS`, else "posterior"); ilqr_cost_scale: the factor on iLQR's weights; ilqr_options: more
    keyword arguments of :func:`i2c_fg.baselines.ilqr`.

    Construction validates everything (ValueError) before any work; the object holds configuration only,
    the state between steps is a :class:`Window`.
    """

    task: Task
    method: str = "i2c"
    controller: str = "feedback"
    window: int | None = None
    sweeps: int | None = None
    warm_start: int | None = None
    inference: str | object | None = None
    alpha: float | None = None
    control_prior: Gaussian | LinearGaussianPolicy | None = None
    observation: str = "partial"
    sensor: object | None = None
    state_cov: Array | None = None
    applied: str = "conditional"
    calibration: str | None = None
    stochastic: bool = True
    filter_backend: str | object | None = None
    prior_covariance: str | None = None
    ilqr_cost_scale: float = ILQR_COST_SCALE
    ilqr_options: Mapping | None = None

    def __post_init__(self) -> None:
        task = self.task
        if not isinstance(task, Task):
            raise ValueError(f"task must be an i2c_fg.Task, got {type(task).__name__}")
        _choice("method", self.method, METHODS)
        _choice("controller", self.controller, CONTROLLERS)
        _choice("observation", self.observation, OBSERVATIONS)
        _choice("applied", self.applied, APPLIED)
        defaults = DEFAULTS.get(task.name, {})
        object.__setattr__(self, "calibration", _choice(
            "calibration", defaults.get("calibration", "closed_form") if self.calibration is None else self.calibration,
            CALIBRATIONS))
        object.__setattr__(self, "prior_covariance", _choice(
            "prior_covariance", defaults.get("prior_covariance", "posterior") if self.prior_covariance is None
            else self.prior_covariance, PRIOR_COVARIANCES))
        settings = task.settings
        for name, minimum in (("window", 1), ("sweeps", 1), ("warm_start", 0)):
            value = getattr(self, name)
            if value is None:
                if name not in defaults:
                    raise ValueError(f"{name} must be given for task {task.name!r} (no MPC defaults for it)")
                value = defaults[name]
            object.__setattr__(self, name, _checks.positive_int(name, value, minimum=minimum))
        if self.window > task.horizon:
            raise ValueError(f"window must be at most the task's horizon {task.horizon}, got {self.window}")
        if task.dynamics.horizon is not None:
            raise ValueError("MPC needs time-invariant dynamics (the window slides over time); the task's dynamics "
                             f"have {task.dynamics.horizon} time-varying steps")
        if not isinstance(self.stochastic, bool):
            raise ValueError(f"stochastic must be True or False, got {self.stochastic!r}")
        inference = settings.inference if self.inference is None else self.inference
        object.__setattr__(self, "inference", resolve(inference))
        object.__setattr__(self, "alpha", _checks.positive_float(
            "alpha", settings.alpha if self.alpha is None else self.alpha))
        prior = settings.control_prior if self.control_prior is None else self.control_prior
        object.__setattr__(self, "control_prior", initial_prior(task, prior))
        object.__setattr__(self, "ilqr_cost_scale", _checks.positive_float("ilqr_cost_scale", self.ilqr_cost_scale))
        object.__setattr__(self, "ilqr_options", dict(self.ilqr_options or {}))
        if self.observation == "partial":
            sensor = task.measurement if self.sensor is None else self.sensor
            if sensor is None:
                raise ValueError(f"task {task.name!r} has no measurement model: pass sensor= or observation='full'")
            check_sensor(sensor, task.dim_x, task.x0.mean)
            object.__setattr__(self, "sensor", sensor)
            backend = self.inference if self.filter_backend is None else self.filter_backend
            object.__setattr__(self, "filter_backend", resolve(backend))
        cov = task.x0.cov if self.state_cov is None else _checks.as_float_array("state_cov", self.state_cov)
        if cov.shape != (task.dim_x, task.dim_x):
            raise ValueError(f"state_cov must have shape [{task.dim_x}, {task.dim_x}], got shape {list(cov.shape)}")
        _checks.symmetric_psd("state_cov", cov, definite=True)
        object.__setattr__(self, "state_cov", cov)
        Z, Theta = task.cost.targets(task.horizon)
        object.__setattr__(self, "_targets", (np.asarray(Z), np.asarray(Theta)))

    # ---- the window --------------------------------------------------------------------------------------

    def window_cost(self, start: int, scale: float = 1.0) -> QuadraticCost:
        """The window's cost (module docstring), weights times ``scale``."""
        task, H = self.task, self.window
        T, dx = task.horizon, task.dim_x
        Z, Theta = self._targets
        index = np.minimum(start + np.arange(H), T - 1)
        cost = task.cost
        terminal_target = terminal_weight = None
        if cost.has_terminal:
            end = start + H
            moving = cost.h is None and cost.terminal_h is None and end < T
            terminal_target = Z[end, :dx] if moving else cost.terminal_target
            terminal_weight = scale * cost.terminal_weight
        return QuadraticCost(Z[index], scale * Theta[index], cost.h, terminal_target, terminal_weight,
                             cost.terminal_h)

    def window_task(self, start: int, belief: Gaussian, scale: float = 1.0) -> Task:
        """The window at ``start`` as a task of horizon H from the belief of x_start."""
        return dataclasses.replace(self.task, cost=self.window_cost(start, scale), x0=belief, horizon=self.window)

    def graph(self, window: Window, belief: Gaussian) -> ControlGraph:
        """The i2c factor graph of a window at a belief."""
        return ControlGraph.from_task(self.window_task(window.start, belief), window.prior, window.alpha,
                                      stochastic=self.stochastic)

    def fresh(self, start: int, alpha: float) -> Window:
        """A window of the task's control prior at ``start``."""
        index = np.minimum(start + np.arange(self.window), self.task.horizon - 1)
        return Window(start, alpha, _steps(self.control_prior, index))

    def shift(self, window: Window) -> Window:
        """Drop cell 0, keep the others' priors, append the task's control prior at start + H."""
        last = min(window.start + self.window, self.task.horizon - 1)
        prior = window.prior
        keep = np.arange(1, self.window)
        cell = self.control_prior
        return Window(window.start + 1, window.alpha, LinearGaussianPolicy(
            np.concatenate([prior.K[keep], cell.K[last][None]]), np.concatenate([prior.k[keep], cell.k[last][None]]),
            np.concatenate([prior.cov[keep], cell.cov[last][None]])))

    # ---- planning ----------------------------------------------------------------------------------------

    def start(self, belief: Gaussian) -> Window:
        """The window at t = 0 after the warm start (i2c: with the calibrated, frozen alpha)."""
        if self.method == "ilqr":
            window = self.fresh(0, float("nan"))
            return self._ilqr(window, belief, self.warm_start).window if self.warm_start else window
        window = self.fresh(0, self.alpha)
        if self.calibration == "none":
            return self._sweeps(window, belief, self.warm_start)[0] if self.warm_start else window
        graph = self.graph(window, belief)
        alpha = CalibratedAlpha().start(self.alpha, graph, self.inference)  # under the simulated prior
        window = window._replace(alpha=alpha)
        if self.warm_start:
            window = self._sweeps(window, belief, self.warm_start)[0]
        # under the propagation of the prior the warm start produced (open loop: Cov(x, u) = 0, PSD)
        return window._replace(alpha=CalibratedAlpha().start(alpha, graph.with_prior(window.prior, alpha),
                                                              self.inference))

    def _sweeps(self, window: Window, belief: Gaussian, count: int) -> tuple[Window, Posterior]:
        """``count`` E-steps at the window's alpha, each followed by the prior update (with the task's control
        prior covariance when ``prior_covariance`` is "task")."""
        graph = self.graph(window, belief)
        prior, update = window.prior, PRIOR_UPDATES[self.controller]
        cov = None
        if self.prior_covariance == "task":
            cov = self.control_prior.cov[np.minimum(window.start + np.arange(self.window), self.task.horizon - 1)]
        for _ in range(count):
            posterior, _ = estep(graph.with_prior(prior, window.alpha), self.inference)
            prior = update(posterior, prior)
            if cov is not None:
                prior = LinearGaussianPolicy(prior.K, prior.k, cov)
        return window._replace(prior=prior), posterior

    def _ilqr(self, window: Window, belief: Gaussian, iterations: int):
        task = self.window_task(window.start, belief, self.ilqr_cost_scale)
        result = ilqr(task, iterations=iterations, initial_actions=self.rollout_actions(window.prior, belief.mean),
                      **self.ilqr_options)
        if self.controller == "feedback":
            prior = result.policy
        else:
            prior = LinearGaussianPolicy.open_loop(result.actions, result.policy.cov, self.window, task.dim_x)
        action = self.task.saturate(result.policy(0, belief.mean[None]))[0]
        return Plan(action, window._replace(prior=prior), None, result)

    def rollout_actions(self, policy: LinearGaussianPolicy, x0: Array) -> Array:
        """The mean actions [H, du] of ``policy`` rolled out through the model from x0 [dx] (no noise)."""
        x = np.asarray(x0, dtype=np.float64)[None]
        actions = np.empty((policy.horizon, policy.dim_u))
        for j in range(policy.horizon):
            actions[j] = policy(j, x)[0]
            if not np.all(np.isfinite(actions[j])):
                raise NumericalError("the window's controller returned non-finite actions on its rollout", time_step=j)
            x = self.task.transition(x, actions[j][None], 0)
            if not np.all(np.isfinite(x)):
                raise NumericalError("the dynamics f returned non-finite values on the rollout of the window's "
                                     "controller", time_step=j)
        return actions

    def plan(self, window: Window, belief: Gaussian) -> Plan:
        """One control step's planning at the belief of x_t: n sweeps (or iLQR iterations) and the action."""
        if self.method == "ilqr":
            return self._ilqr(window, belief, self.sweeps)
        window, posterior = self._sweeps(window, belief, self.sweeps)
        if self.applied == "conditional":
            u = posterior.policy()(0, belief.mean[None])[0]
        else:
            u = posterior.action_mean[0]
        return Plan(self.task.saturate(u[None])[0], window, posterior, None)

    # ---- the closed loop ---------------------------------------------------------------------------------

    def filter(self) -> KalmanFilter | None:
        """The state estimator of partial observation (None when fully observed)."""
        if self.observation == "full":
            return None
        task = self.task
        noise = np.asarray(task.dynamics.noise(1))[0]
        jacobian = task.dynamics.jacobian
        return KalmanFilter(task.transition, noise, self.sensor, task.dim_x, self.filter_backend, task.x0.mean,
                            None if jacobian is None else (lambda x, u: jacobian(x, task.saturate(u))))

    def run(self, seed: int = 0, plant: str = "model", noise: bool = True,
            disturbance: Callable[[int], Array] | None = None, steps: int | None = None) -> Episode:
        """One seeded closed-loop episode of ``steps`` control steps (default T) from x_0 = task.x0.mean.

        plant: "model" (``task.transition``) or "pybullet" (``i2c_fg.plant.make_plant``); noise: process noise
        eta_t ~ N(0, Sigma_eta) on the plant's state after each step (the measurements always have their noise);
        disturbance(t) -> [dx]: added to the state after step t (None: none). The random draws of a step are
        zeta_t then eta_t from ``numpy.random.default_rng(seed)``, whatever the method: methods run on the
        same seed see the same noise. A numerical failure of the planning raises NumericalError at the control
        step t (``control_step``; phase "warm start" for the warm start) and its step within the window
        (``time_step``: task time t + time_step).
        """
        seed = _checks.positive_int("seed", seed, minimum=0)
        _choice("plant", plant, PLANTS)
        task = self.task
        T = task.horizon if steps is None else _checks.positive_int("steps", steps)
        if T > task.horizon:
            raise ValueError(f"steps must be at most the task's horizon {task.horizon}, got {T}")
        if disturbance is not None and not callable(disturbance):
            raise ValueError(f"disturbance must be callable disturbance(t) -> [dx] or None, got "
                             f"{type(disturbance).__name__}")
        rng = np.random.default_rng(seed)
        dx, du = task.dim_x, task.dim_u
        eta_root = psd_root(np.asarray(task.dynamics.noise(1))[0])[0]
        estimator = self.filter()
        zeta_root = None if estimator is None else psd_root(np.asarray(self.sensor.noise_cov))[0]
        sim = make_plant(task) if plant == "pybullet" else None
        x = np.array(task.x0.mean, dtype=np.float64)
        if sim is not None:
            x = sim.reset(x)
        states, actions = np.empty((T + 1, dx)), np.empty((T, du))
        means, covs = np.empty((T, dx)), np.empty((T, dx, dx))
        ys = None if estimator is None else np.empty((T, self.sensor.dim_y))
        step_time = np.empty(T)
        states[0] = x
        predicted, window, warm = task.x0, None, 0.0
        try:
            for t in range(T):
                if estimator is None:
                    belief = Gaussian(x, self.state_cov)
                else:
                    ys[t] = np.asarray(self.sensor.g(x[None]))[0] + zeta_root @ rng.standard_normal(self.sensor.dim_y)
                    belief = estimator.update(predicted, ys[t])
                means[t], covs[t] = belief.mean, belief.cov
                warming = window is None
                try:
                    if warming:
                        began = time.perf_counter()
                        window = self.start(belief)
                        warm = time.perf_counter() - began
                        warming = False  # what fails from here on is control step 0's own planning
                    began = time.perf_counter()
                    plan = self.plan(window, belief)
                except NumericalError as error:  # its time step is the window's: say the episode's too
                    raise error.at_control_step(t, "warm start" if warming else None) from error
                except ValueError as error:  # the window's task refused the model at the belief (non-finite f)
                    raise NumericalError(str(error)).at_control_step(t, "warm start" if warming else None) from error
                step_time[t] = time.perf_counter() - began
                actions[t] = plan.action
                eta = eta_root @ rng.standard_normal(dx)
                if sim is None:
                    x = task.transition(x[None], plan.action[None], t)[0]
                else:
                    x = sim.step(plan.action)
                x = x + (eta if noise else 0.0)
                if disturbance is not None:
                    x = x + _checks.vector("disturbance(t)", disturbance(t), dx)
                if sim is not None:
                    x = sim.reset(x)
                states[t + 1] = x
                if estimator is not None:
                    predicted = estimator.predict(belief, plan.action, t)
                window = self.shift(plan.window)
        finally:
            if sim is not None:
                sim.close()
        score, success, partial = _scores(task)
        cost = float(score(states, actions)) if (T == task.horizon or partial) else float("nan")
        ok = success(states) if T == task.horizon else None
        return Episode(states, actions, means, covs, ys, cost, ok, step_time, warm, float(window.alpha))


# ---- edges: plots, GIF, command line ---------------------------------------------------------------------

def percentiles(costs: Array) -> dict[str, float]:
    """The 10th, 50th and 90th percentiles of episode costs, keyed "10", "50", "90"."""
    costs = np.asarray(costs, dtype=np.float64)
    return {str(q): float(np.percentile(costs, q)) for q in (10, 50, 90)}


def plot_episode(task: Task, episode: Episode, path: Path | str, title: str = "") -> None:
    """Reference, achieved and estimated states; applied actions; belief standard deviations over time (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = episode.actions.shape[0]
    time_x = task.dt * np.arange(T + 1)
    Z, _ = task.cost.targets(task.horizon)
    names = task.state_names or tuple(f"x{i}" for i in range(task.dim_x))
    dx = task.dim_x
    fig, axes = plt.subplots(dx + 2, 1, figsize=(8, 2.0 * (dx + 2)), sharex=True)
    for i in range(dx):
        ax = axes[i]
        if task.cost.h is None:
            ax.plot(time_x[:T], np.asarray(Z)[:T, i], "k--", lw=1, label="reference")
        ax.plot(time_x, episode.states[:, i], lw=1.5, label="achieved")
        ax.plot(time_x[:T], episode.belief_mean[:, i], lw=1, alpha=0.8, label="estimated")
        ax.set_ylabel(names[i])
    axes[0].legend(loc="best", fontsize=8)
    for j in range(task.dim_u):
        label = task.action_names[j] if task.action_names else f"u{j}"
        axes[dx].step(time_x[:T], episode.actions[:, j], where="post", label=label)
    axes[dx].set_ylabel("action")
    axes[dx].legend(loc="best", fontsize=8)
    std = np.sqrt(np.maximum(np.diagonal(episode.belief_cov, axis1=1, axis2=2), 0.0))
    for i in range(dx):
        axes[dx + 1].semilogy(time_x[:T], std[:, i], label=names[i])
    axes[dx + 1].set_ylabel("belief std")
    axes[dx + 1].legend(loc="best", fontsize=7, ncol=3)
    axes[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_measured_pose(episode: Episode, path: Path | str) -> None:
    """Quadcopter: the reference path, the achieved centre and the measured end points in the plane (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = quadcopter.reference()
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax.plot(episode.states[:, 0], episode.states[:, 1], lw=1.5, label="achieved centre")
    if episode.measurements is not None:
        y = episode.measurements
        ax.plot(y[:, 0], y[:, 1], ".", ms=3, label="measured left end")
        ax.plot(y[:, 2], y[:, 3], ".", ms=3, label="measured right end")
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def episode_gif(task: Task, episode: Episode, path: Path | str, frames: int = 40) -> None:
    """A GIF of the episode's states rendered by the task's PyBullet plant (headless)."""
    sim = make_plant(task)
    try:
        steps = np.unique(np.linspace(0, episode.states.shape[0] - 1, frames).round().astype(int))
        images = []
        for k in steps:
            sim.reset(episode.states[k])
            images.append(sim.render())
    finally:
        sim.close()
    gif(images, path, 100)


def _cartpole_kick(t: int) -> Array:
    """The cart-pole example's disturbance: a 0.5 rad/s push of the pole at step 300 (1.2 s)."""
    kick = np.zeros(4)
    if t == 300:
        kick[3] = 0.5
    return kick


#: The simple example's disturbance by task name (fully observed tasks).
DISTURBANCES: Mapping[str, Callable[[int], Array]] = {"cartpole": _cartpole_kick}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="i2c-fg mpc", description="Closed-loop MPC episodes (i2c or iLQR) on a task's plant; writes plots, a GIF "
        "of the first episode and summary.json (costs, success, percentiles). The output directory appears only when "
        "every file is written.")
    parser.add_argument("task", help="quadcopter (partially observed, filter over its sensor) or cartpole "
                        "(fully observed, with process noise and a push)")
    parser.add_argument("--method", default="i2c", help="i2c or ilqr (default i2c)")
    parser.add_argument("--controller", default="feedback", help="feedback or open_loop (default feedback)")
    parser.add_argument("--noise", default=None, help="the quadcopter's sensor noise: low or high (default low); "
                        "the cart-pole is fully observed and has no sensor")
    parser.add_argument("--seeds", default="5", help="number of seeded episodes (default 5)")
    parser.add_argument("--plant", default="pybullet", help="pybullet or model (default pybullet)")
    parser.add_argument("--out", default="mpc-out", help="output directory, new or empty, or replaced with --force "
                        "(default mpc-out)")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out directory as a whole")
    return parser


def _arguments(argv: list[str]):
    parser = _parser()
    parser.error = lambda message: (_ for _ in ()).throw(UsageError(message))  # one line, no usage block
    args = parser.parse_args(argv)
    if args.task not in DEFAULTS:
        raise UsageError(f"task must be one of {', '.join(sorted(DEFAULTS))}, got {args.task!r}")
    _choice_usage("--method", args.method, METHODS)
    _choice_usage("--controller", args.controller, CONTROLLERS)
    if args.task == "quadcopter":
        args.noise = "low" if args.noise is None else args.noise
        _choice_usage("--noise", args.noise, tuple(quadcopter.MEASUREMENT_NOISE))
    elif args.noise is not None:
        raise UsageError(f"--noise is the quadcopter's sensor noise; {args.task} is fully observed (no sensor), "
                         f"got --noise {args.noise}")
    _choice_usage("--plant", args.plant, PLANTS)
    try:
        args.seeds = int(args.seeds)
    except ValueError:
        raise UsageError(f"--seeds must be an integer >= 1, got {args.seeds!r}") from None
    if args.seeds < 1:
        raise UsageError(f"--seeds must be an integer >= 1, got {args.seeds}")
    args.out = OutputDir(args.out, args.force)
    return args


def _choice_usage(flag: str, value: str, options: tuple[str, ...]) -> None:
    if value not in options:
        raise UsageError(f"{flag} must be one of {', '.join(options)}, got {value!r}")


def main(argv: list[str]) -> int:
    """``i2c-fg mpc TASK [--method i2c|ilqr] [--controller feedback|open_loop] [--noise low|high] [--seeds N]
    [--plant pybullet|model] [--out DIR [--force]]`` (argv without the ``mpc`` word). Returns the exit status,
    as ``i2c-fg solve`` (:mod:`i2c_fg.output`): 0 done, 1 an episode or the writing failed, 2 a bad argument
    (one line on stderr, before any work)."""
    try:
        args = _arguments(list(argv))
    except UsageError as error:
        print(f"i2c-fg mpc: {error}", file=sys.stderr)
        return 2
    except SystemExit as exit_:  # --help
        return int(exit_.code or 0)
    if args.task == "quadcopter":
        task = tasks.make("quadcopter", noise=args.noise)
        mpc = MPC(task, method=args.method, controller=args.controller)
        disturbance = None
    else:
        task = tasks.make(args.task)
        mpc = MPC(task, method=args.method, controller=args.controller, observation="full",
                  ilqr_cost_scale=1.0)
        disturbance = DISTURBANCES.get(args.task)
    episodes = []
    for seed in range(args.seeds):
        try:
            episode = mpc.run(seed, plant=args.plant, disturbance=disturbance)
        except NumericalError as error:
            print(f"i2c-fg mpc: the episode of seed {seed} failed: {error}; nothing written", file=sys.stderr)
            return 1
        episodes.append(episode)
        print(f"seed {seed}: cost {episode.cost:.6g}, success {episode.success}, "
              f"{1e3 * np.median(episode.step_time):.1f} ms per control step", file=sys.stderr)
    costs = [e.cost for e in episodes]
    label = f"{args.task} {args.method} {args.controller}" + (f" {args.noise} noise" if args.task == "quadcopter"
                                                                 else "")
    summary = {
        "task": args.task, "method": args.method, "controller": args.controller, "plant": args.plant,
        "noise": args.noise, "seeds": args.seeds,
        "window": mpc.window, "sweeps": mpc.sweeps, "warm_start": mpc.warm_start,
        "prior_covariance": mpc.prior_covariance if args.method == "i2c" else None,
        "costs": costs, "success": [e.success for e in episodes], "percentiles": percentiles(costs),
        "alpha": [e.alpha for e in episodes],
        "time_per_control_step": float(np.median(np.concatenate([e.step_time for e in episodes]))),
        "time_per_control_step_by_seed": [float(np.median(e.step_time)) for e in episodes],
        "time_warm_start": float(np.median([e.warm_start_time for e in episodes])),
    }

    def keep(directory: Path) -> None:
        (directory / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    def fill(staging: Path) -> None:
        plot_episode(task, episodes[0], staging / "episode.png", title=f"{label}, seed 0")
        if args.task == "quadcopter":
            plot_measured_pose(episodes[0], staging / "pose.png")
        episode_gif(task, episodes[0], staging / "episode.gif")
        keep(staging)

    try:
        names = args.out.write(fill, keep)
    except OutputError as error:
        print(f"i2c-fg mpc: {error}", file=sys.stderr)
        return 1
    print(f"wrote {', '.join(names)} to {args.out.shown}")
    return 0
