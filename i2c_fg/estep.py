"""The E-step: a forward filter over the factor graph, then a backward pass that keeps full precision.

Forward, t = 0..T, over the families with a factor at t (graph order), from the prediction N(m_t, P_t)
of x_t (x_0: its prior). Three typed steps, each exact for a linear Gaussian factor and moment-matched
(statistically linearised) by the backend otherwise:

1. condition on a prior (control u = K x + k + eps, eps ~ N(0, Sigma_pi)): the joint of tau_t
       mu = [m; K m + k],   C = [[P, P K^T], [K P, K P K^T + Sigma_pi]]
2. condition on a measurement y* = g(v) + N(0, R) (costs: whitened y*_t, R = I / alpha), with moments
   (mu_y, S_y, C_vy) of g under the belief:
       S = S_y + R,   G = C_vy S^-1,   mu <- mu + G (y* - mu_y),   C <- C - G S G^T
3. predict through the dynamics x_{t+1} = f(tau) + N(0, Sigma_eta):
       m_{t+1} = mu_y,   P_{t+1} = S_y + Sigma_eta,   Cov(x_{t+1}, tau_t) = C_vy^T

The forward pass fixes the linearisation points (and the expert prior's weights) and gives
log p(y* | alpha) of the linearised graph from the innovations. Every factor's linear form
(H, b, Omega) = statistical linearisation of its moments (exact for affine factors) makes the
:class:`~i2c_fg.graph.Linearization` of this E-step.

Backward (default, ``smoother="information"``): the exact posterior of that linear Gaussian graph by
square-root information elimination, x_T, u_{T-1}, x_{T-1}, ... as GTSAM eliminates it, with no
cancelling subtraction. With the message R' x_{t+1} = d' (whitened rows: the value function's square
root) and Sigma_eta + Omega = L_q L_q^T, write x_{t+1} = F tau_t + c + L_q w, w ~ N(0, I), and
triangularise (QR) the whitened rows over [w, u_t, x_t | rhs]:

    [R' L_q, R' F_u, R' F_x | d' - R' c]      (the message through the dynamics)
    [I,      0,      0      | 0          ]    (w's prior)
    [0,      W H_u,  W H_x  | W (y* - b) ]    (each measurement at t, W = chol(Omega + R)^-1)
    [0,      W_pi,  -W_pi K | W_pi k     ]    (the control prior, W_pi = chol(Sigma_pi)^-1)
      -> [[R_ww, R_wu, R_wx | d_w], [0, R_uu, R_ux | d_u], [0, 0, R_xx | d_x]]

which gives the posterior controller p(u_t | x_t): K_t = -R_uu^-1 R_ux, k_t = R_uu^-1 d_u,
Sigma_pi,t = R_uu^-1 R_uu^-T, the conditional of x_{t+1} given tau_t, and the message (R_xx, d_x) to x_t.
Combined with x_0's prior it gives the smoothed x_0; the marginals then follow forward, each a sum of
PSD terms: Sigma_tau = [[S, S K^T], [K S, K S K^T + Sigma_pi]], S_{t+1} = G Sigma_tau G^T + Sigma_w.
Where the forward sweep runs compiled with a dynamics function (the standard graph of a nonlinear task,
its costs affine, compiled or a user's numpy functions), this backward pass and the compiled costs'
expected values follow in the same compiled call, the same kernels on the same arrays (bit for bit
:func:`information_smoother`'s and the posterior's; anything they cannot finish is left to them, which
say why).

``smoother="rts"`` is the paper's covariance-form RTS sweep on tau (J_t = C_C,t F^T P_{t+1}^-1,
mean_t = mu_C,t + J_t (s_{t+1} - m_{t+1}), cov_t = C_C,t + J_t (S_{t+1} - P_{t+1}) J_t^T); it loses
digits when the predicted covariances are ill-conditioned. ``smoother="gtsam"`` eliminates the same
linear graph in GTSAM and sweeps its Bayes net forward. All three agree to round-off on
well-conditioned problems.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from gtsam.symbol_shorthand import U, X

from . import kernels
from .gaussian import (
    Gaussian,
    LinearGaussian,
    NotPositiveDefinite,
    NumericalError,
    symmetrize,
)
from .graph import ControlGraph, Linearization
from .inference.quadrature import sqrt_cov
from .policy import ExpertPolicy, LinearGaussianPolicy

_LOG_2PI = math.log(2.0 * math.pi)
SMOOTHERS = ("information", "rts", "gtsam")


class Posterior(NamedTuple):
    """Smoothed marginals of one E-step (time first).

    mean: [T, dx+du] and cov: [T, dx+du, dx+du] of tau_t = [x_t; u_t];
    terminal: Gaussian of x_T; expected_cost: [T+1] E_q[C_t], the last entry the
    terminal cost (cost units, no 1/2); log_likelihood: log p(z* | alpha) of the
    (linearised) graph; cost_rank: the number of cost dimensions over the whole
    horizon (sum of rank Theta_t, terminal included); controller: the posterior
    conditional p(u_t | x_t) (see :meth:`policy`).
    """

    mean: np.ndarray
    cov: np.ndarray
    terminal: Gaussian
    expected_cost: np.ndarray
    log_likelihood: float
    cost_rank: int
    controller: LinearGaussianPolicy

    @property
    def dim_x(self) -> int:
        return self.terminal.dim

    @property
    def horizon(self) -> int:
        return self.mean.shape[0]

    @property
    def state_mean(self) -> np.ndarray:
        """[T+1, dx]: smoothed x_0..x_T."""
        return np.vstack([self.mean[:, : self.dim_x], self.terminal.mean])

    @property
    def state_cov(self) -> np.ndarray:
        """[T+1, dx, dx]."""
        dx = self.dim_x
        return np.concatenate([self.cov[:, :dx, :dx], self.terminal.cov[None]])

    @property
    def action_mean(self) -> np.ndarray:
        """[T, du]."""
        return self.mean[:, self.dim_x:]

    @property
    def action_cov(self) -> np.ndarray:
        """[T, du, du]."""
        return self.cov[:, self.dim_x:, self.dim_x:]

    @property
    def total_cost(self) -> float:
        """Expected cost of the whole trajectory under the posterior."""
        return float(self.expected_cost.sum())

    def policy(self) -> LinearGaussianPolicy:
        """The posterior controller p(u_t | x_t): K_t = Sigma_ux Sigma_xx^-1, k_t, Sigma_pi,t (the default
        smoother reads it off the elimination, without inverting Sigma_xx)."""
        return self.controller


class Forward(NamedTuple):
    """The forward sweep's messages (time first); internal to the E-step, but returned for study.

    prior_mean/prior_cov: tau_t after the control prior [T, d], [T, d, d];
    filtered_mean/filtered_cov: tau_t after the measurements at t;
    predicted_mean/predicted_cov: x_t before them [T+1, dx], [T+1, dx, dx];
    cross: Cov(x_{t+1}, tau_t) [T, dx, d];
    terminal_mean/terminal_cov: x_T after the measurements at T; log_likelihood; linearization;
    rollout: (states [T+1, dx], commanded actions [T, du]) of the noise-free rollout that rode along the
    compiled sweep's calls of f (:func:`forward`'s ``rollout``), None when none did.
    """

    prior_mean: np.ndarray
    prior_cov: np.ndarray
    filtered_mean: np.ndarray
    filtered_cov: np.ndarray
    predicted_mean: np.ndarray
    predicted_cov: np.ndarray
    cross: np.ndarray
    terminal_mean: np.ndarray
    terminal_cov: np.ndarray
    log_likelihood: float
    linearization: Linearization
    rollout: tuple | None = None


class _Swept(Forward):
    """The Forward of a compiled sweep that ran the E-step's backward pass too, which it carries in
    ``_smoothed`` (internal: :func:`_posterior_of_sweep`)."""


# --- the typed steps (compiled: i2c_fg.kernels; the sweeps below call them) -----------------------

def condition_on_measurement(mu: np.ndarray, C: np.ndarray, moments, target: np.ndarray, R: np.ndarray, t: int,
                             what: str):
    """Kalman update of N(mu, C) on target = g(v) + N(0, R) with moments (mu_y, S_y, C_vy) of g.

    Returns (mu', C', innovation v, lower Cholesky factor of S = S_y + R).
    """
    mu_y, S_y, C_vy = moments
    mu, C, v, L, info = kernels.condition_on_measurement(mu, C, mu_y, S_y, C_vy, target, R)
    if info != 0:
        raise _not_pd(f"{what} innovation covariance", S_y + R, t)
    return mu, C, v, L


def predict(moments, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x' = g(tau) + N(0, Q) with moments (mu_y, S_y, C_tau_y): (m', P', Cov(x', tau)); P' is checked
    for positive definiteness by the caller (``info`` of :func:`i2c_fg.kernels.predict`)."""
    return kernels.predict(*moments, Q)[:3]


def _not_pd(what: str, M: np.ndarray, t: int) -> NumericalError:
    if not np.all(np.isfinite(M)):
        return NumericalError(f"non-finite values in the {what}", time_step=t)
    eig = float(np.min(np.linalg.eigvalsh(symmetrize(M))))
    return NumericalError(f"the {what} lost positive definiteness (min eigenvalue {eig:.3g})", time_step=t)


# --- the forward sweep ----------------------------------------------------------------------------

def forward(graph: ControlGraph, backend=None, condition: bool = True, rollout=None) -> Forward:
    """The forward sweep (module docstring). ``condition=False`` skips the measurements, giving the
    prior (simulated) beliefs of the control prior. rollout: (x0 [dx], K [T, du, dx], k [T, du]) of a linear
    controller u_t = K_t x_t + k_t whose noise-free rollout rides along a compiled sweep with a dynamics
    function, one more row in each call of f (``Forward.rollout``; None when the sweep is not such a one:
    the caller rolls out on its own). EM monitors its controllers this way, at no extra calls of f.

    Graphs of the standard shape (initial, control, stage and terminal cost, dynamics) with a point-set
    backend sweep in one compiled call (:func:`i2c_fg.kernels.run_forward_sweep`): numba model functions
    (``compiled``) are called directly, a user's numpy ones (``model``) are called back through
    :func:`i2c_fg.kernels.python_functions` (what they raise propagates; a wrong shape is a NumericalError at
    its time step; a belief the compiled sweep cannot factor reruns the Python-stepped sweep, which takes
    eigen-roots). Every other graph steps in Python around the user's batched
    functions, one call per factor and step, with the same compiled kernels for the algebra
    (:func:`forward_batch` sweeps several graphs of either kind side by side).

    Overflow is not warned about but detected: a non-finite or indefinite covariance raises
    NumericalError at its time step.
    """
    return _forward(graph, backend, condition, rollout)


def _forward(graph: ControlGraph, backend, condition: bool, rollout, smooth: bool = False) -> Forward:
    """:func:`forward`; ``smooth``: a compiled sweep runs the backward pass too (:class:`_Swept`)."""
    with np.errstate(over="ignore", invalid="ignore"):
        plan = _compiled_plan(graph, backend)
        if plan is not None:
            return _compiled_forward(graph, plan, condition, backend, rollout, smooth)
        return _evaluate(_forward_steps(graph, backend, condition))


def _evaluate(sweep):
    """Run a Python-stepped sweep (a coroutine that yields ``(key, g, X)`` for every call of a model
    function g on points X and is sent g(X) back) to its end; returns its result."""
    try:
        request = next(sweep)
        while True:
            _, g, X = request
            request = sweep.send(g(X))
    except StopIteration as stop:
        return stop.value


class _ControlArrays(NamedTuple):
    """A control prior as stacked arrays for the kernels: the affine (K, k, Sigma) when ``expert`` is
    False, else the expert mixture's parts (closed loop K, k, Sigma_pi; open loop mu_u, Sigma_u; the
    planned state marginal and its whitening)."""

    expert: bool
    K: np.ndarray
    k: np.ndarray
    S: np.ndarray
    mu_ol: np.ndarray
    S_ol: np.ndarray
    state_mean: np.ndarray
    whiten: np.ndarray


def _control_arrays(family) -> _ControlArrays | None:
    """The control family's stacked arrays, or None for a prior the kernels do not know (formed in Python)."""
    if family.affine is not None:
        K, k, S = kernels.readable(*family.affine)
        T, du, dx = K.shape
        return _ControlArrays(False, K, k, S, k, S, np.zeros((T, dx)), np.zeros((T, dx, dx)))
    policy = family.policy
    if isinstance(policy, ExpertPolicy):
        cl, ol = policy.closed_loop, policy.open_loop
        return _ControlArrays(True, *kernels.readable(cl.K, cl.k, cl.cov, ol.k, ol.cov, policy.state_mean,
                                                      policy._whiten))
    return None


def _control_at(arrays: _ControlArrays | None, family, t: int, mu: np.ndarray):
    if arrays is None:
        return tuple(family.linear_at(t, mu))
    if arrays.expert:
        return kernels.expert_gaussian(mu, arrays.K[t], arrays.k[t], arrays.S[t], arrays.mu_ol[t], arrays.S_ol[t],
                                       arrays.state_mean[t], arrays.whiten[t])
    return arrays.K[t], arrays.k[t], arrays.S[t]


def _point_moments(g, mean: np.ndarray, cov: np.ndarray, rule, dim_y: int, what: str, t: int, key=None):
    """Moments of g under N(mean, cov) from a point-set rule, streamed through the compiled kernel.

    A coroutine: it yields ``(key, g, X)`` for the one call of g on the points and is sent g(X)
    (:func:`_evaluate` makes the call; :func:`forward_batch` stacks the calls of several sweeps)."""
    xi, w_m, w_c = rule
    R, info = kernels.cholesky(cov)
    if info != 0:
        try:
            R = np.ascontiguousarray(sqrt_cov(cov))
        except NumericalError as error:
            raise NumericalError(f"{what} factor: {error.detail}", time_step=t) from None
    X = kernels.points_from_root(mean, R, xi)
    Y = yield key, g, X
    if not (isinstance(Y, np.ndarray) and Y.dtype == np.float64 and Y.flags.c_contiguous):
        Y = np.ascontiguousarray(Y, dtype=np.float64)
    if Y.shape != (X.shape[0], dim_y):
        raise NumericalError(f"{what} factor: function returned shape {list(Y.shape)} for {X.shape[0]} points, "
                             f"expected [{X.shape[0]}, {dim_y}]", time_step=t)
    mu_y, S_y, C_vy, finite = kernels.weighted_moments(R, xi, Y, w_m, w_c)
    if not finite:
        bad = int(np.sum(~np.isfinite(Y).all(1)))
        raise NumericalError(f"{what} factor: function returned non-finite values at {bad} of {X.shape[0]} points"
                             if bad else f"{what} factor: the mean of the function's values overflows", time_step=t)
    return mu_y, S_y, C_vy


def _forward_steps(graph: ControlGraph, backend, condition: bool):
    """The Python-stepped forward sweep, as a coroutine over its calls of the model functions (yielded by
    :func:`_point_moments` with the key (t, family index)); returns the Forward."""
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    d = dx + du
    alpha = graph.alpha
    prior_mean, prior_cov = np.empty((T, d)), np.empty((T, d, d))
    filt_mean, filt_cov = np.empty((T, d)), np.empty((T, d, d))
    pred_mean, pred_cov = np.empty((T + 1, dx)), np.empty((T + 1, dx, dx))
    cross = np.empty((T, dx, d))
    # per nonlinear family: its moments and input beliefs at each step, linearised in one batch afterwards
    records: dict[int, list] = {i: [] for i, f in enumerate(graph.factors) if f.affine is None}
    stacked = {i: kernels.contiguous(*f.affine) for i, f in enumerate(graph.factors) if f.affine is not None}
    rules = {} if backend is None else {n: rule if rule is None else kernels.contiguous(*rule)
                                        for n in (dx, d) for rule in (backend.rule(n),)}
    control = {i: _control_arrays(f) for i, f in enumerate(graph.factors) if f.kind == "control"}
    noises = {i: kernels.contiguous(f.noise(f.steps[0], alpha))[0] for i, f in enumerate(graph.factors)
              if f.kind == "measurement"}  # the cost's I / alpha is the same at every step
    log_lik = 0.0
    initial = graph.initial
    mu, C = kernels.contiguous(initial.target(0), initial.noise(0, alpha))
    for t in range(T + 1):
        pred_mean[t], pred_cov[t] = mu, C
        for i in graph.at(t):
            family = graph.factors[i]
            kind = family.kind
            if kind == "control":
                lin = _control_at(control[i], family, t, mu)
                if i in records:
                    records[i].append(lin)
                mu, C = kernels.condition_on_prior(mu, C, *lin)
                prior_mean[t], prior_cov[t] = mu, C
            elif kind == "measurement":
                if condition:
                    mu, C, v, L = yield from _measure(family, i, t, mu, C, dx, stacked, rules, backend, records,
                                                      noises[i] if family.is_cost
                                                      else family.noise(t, alpha))
                    log_lik += kernels.innovation_log_density(v, L)
            elif kind == "dynamics":
                filt_mean[t], filt_cov[t] = mu, C
                if i in stacked:
                    H, b, Omega = stacked[i]
                    moments = kernels.affine_moments(H[t], b[t], Omega[t], mu, C)
                elif rules.get(d) is not None:
                    moments = yield from _point_moments(family.function(t), mu, C, rules[d], dx, "dynamics", t,
                                                        (t, i))
                    records[i].append((*moments, mu, C))
                else:
                    moments = family.moments(t, mu, C, backend)
                    records[i].append((*moments, mu, C))
                mu, C, cross[t], info = kernels.predict(*kernels.contiguous(*moments), family.noise(t, alpha))
                if info != 0:
                    raise _not_pd("predicted state covariance", C, t + 1)
    _check_finite(("predicted state covariance", pred_cov), ("predicted mean", pred_mean),
                  ("filtered mean", filt_mean))
    if condition:
        log_lik += sum(f.log_normalizer(alpha) for f in graph.costs)
    else:
        log_lik = float("nan")
    lin = Linearization()
    for i, family in enumerate(graph.factors):
        if family.affine is not None:
            lin[i] = family.affine
        elif family.kind == "control":
            lin[i] = LinearGaussian(*(np.stack(p) for p in zip(*records[i])))
        elif not records[i]:  # a measurement not conditioned on (prior simulation): no linearisation exists
            lin[i] = None
        else:
            lin[i] = _linearize_records(family, [np.stack(p) for p in zip(*records[i])])
    return Forward(prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, cross, mu, C,
                   float(log_lik), lin)


def _measure(family, i, t, mu, C, dx, stacked, rules, backend, records, noise):
    """Condition the belief (tau_t, or x_T at the end) on one measurement family's factor at t (a coroutine
    over the call of its function, as :func:`_point_moments`)."""
    n = mu.shape[0]
    sub = family.on_state and n > dx  # a measurement of x_t while the belief is over tau_t
    mean_in, cov_in = (mu[:dx], np.ascontiguousarray(C[:dx, :dx])) if sub else (mu, C)
    if i in stacked:
        j = t - family.steps[0]
        H, b, Omega = stacked[i]
        moments = kernels.affine_moments(H[j], b[j], Omega[j], mean_in, cov_in)
    else:
        rule = rules.get(mean_in.shape[0])
        if rule is not None and family.is_cost:
            moments = yield from _point_moments(family.function(t), mean_in, cov_in, rule, family.measurement.rows,
                                                family.name, t, (t, i))
        else:
            moments = kernels.contiguous(*family.moments(t, mean_in, cov_in, backend))
        records[i].append((*moments, mean_in, cov_in))
    if sub:  # Cov(tau, y) = C_tau,x P_x^-1 C_x,y (exact under the statistical linearisation)
        mu_y, S_y, C_xy = moments
        C_vy, info = kernels.state_cross(C, cov_in, C_xy)
        if info != 0:
            raise NumericalError(f"{family.name} factor: the belief covariance is not positive definite",
                                 time_step=t)
        moments = (mu_y, S_y, C_vy)
    return condition_on_measurement(mu, C, moments, kernels.contiguous(family.target(t))[0], noise, t, family.name)


def _linearize_records(family, stacked) -> LinearGaussian:
    """The statistical linearisations of all steps of a nonlinear family, in one batch:
    stacked = (mu_y [S, dy], S_y, C_vy, mean [S, n], cov [S, n, n])."""
    H, b, Omega, info = kernels.linear_from_moments(*kernels.contiguous(*stacked))
    if info != 0:
        raise NumericalError(f"{family.kind} factor: the belief covariance is not positive definite",
                             time_step=family.steps[info - 1])
    return LinearGaussian(H, b, Omega)


def _check_finite(*named: tuple[str, np.ndarray]) -> None:
    for name, value in named:
        if math.isfinite(float(value.sum())):
            continue
        finite = np.all(np.isfinite(value.reshape(value.shape[0], -1)), axis=1)
        if not finite.all():
            raise NumericalError(f"non-finite values in the {name}", time_step=int(np.argmin(finite)))


# --- the compiled sweep ---------------------------------------------------------------------------

class _Plan(NamedTuple):
    """What the compiled sweep needs of a standard graph: the family indices and the compiled functions
    (None for an affine family, or a cost family that is absent), and the backend's rules."""

    control: int
    stage: int | None
    dynamics: int
    terminal: int | None
    f: object
    h: object
    h_T: object
    rule_tau: tuple
    rule_x: tuple
    python: tuple | None = None  # (f, h, h_T) as (function, output width) or None: Python models called back
    fixed: tuple = ()  # the sweep's inputs of the dynamics and cost families: (Q, F, c, low, high, E, y*, E_T, y_T)


def _is_steps(steps, these: range) -> bool:
    """A family's steps are exactly ``these`` (O(1) for a range: EM asks every iteration)."""
    return steps == these if isinstance(steps, range) else tuple(steps) == tuple(these)


def _compiled_plan(graph: ControlGraph, backend) -> _Plan | None:
    """A plan for the compiled sweep, or None when a family is neither affine nor compiled, when the
    graph has families beyond initial, control, dynamics and one stage and one terminal cost, when the
    control prior is neither affine nor an expert mixture, or when the backend is not a point-set rule.
    What depends on the other families and the backend is formed once per graph and backend and kept with
    the graph, so that the graphs EM makes of it (:meth:`ControlGraph.with_prior`) find it."""
    kept = graph.__dict__.get("_compiled_plan")
    if kept is None or kept[0] is not backend:
        kept = (backend, _form_plan(graph, backend))
        graph.__dict__["_compiled_plan"] = kept  # (a frozen dataclass: as functools.cached_property stores)
    plan = kept[1]
    if plan is None:
        return None
    control = graph.factors[plan.control]
    if control.affine is None and not isinstance(control.policy, ExpertPolicy):  # no _control_arrays
        return None
    return plan


def _form_plan(graph: ControlGraph, backend) -> _Plan | None:
    """:func:`_compiled_plan` but for the control prior's kind."""
    index = {"control": None, "dynamics": None, "stage": None, "terminal": None}
    for i, f in enumerate(graph.factors):
        if f.kind in ("control", "dynamics"):
            index[f.kind] = i
        elif f.kind == "measurement":
            where = "terminal" if _is_steps(f.steps, range(graph.horizon, graph.horizon + 1)) and f.on_state \
                else "stage"
            if where == "stage" and (f.on_state or not _is_steps(f.steps, range(graph.horizon))):
                return None
            if index[where] is not None or not f.is_cost:
                return None
            index[where] = i
    funcs, python = {}, {}
    for where in ("dynamics", "stage", "terminal"):
        i = index[where]
        family = None if i is None else graph.factors[i]
        funcs[where] = python[where] = None
        if family is None or family.affine is not None:
            continue
        if family.compiled is not None:
            funcs[where] = family.compiled
        elif family.model is not None:  # a Python function: the compiled sweep calls it back
            width = graph.dim_x if where == "dynamics" else family.measurement.E.shape[-1]
            python[where] = (family.model, width)
        else:
            return None
    if any(f is not None for f in (*funcs.values(), *python.values())):
        rule_tau = None if backend is None else backend.rule(graph.dim_x + graph.dim_u)
        rule_x = None if backend is None else backend.rule(graph.dim_x)
        if rule_tau is None or rule_x is None:
            return None
    else:  # an affine graph: the rules are not used
        rule_tau = (np.zeros((1, graph.dim_x + graph.dim_u)), np.ones(1), np.ones(1))
        rule_x = (np.zeros((1, graph.dim_x)), np.ones(1), np.ones(1))
    models = (python["dynamics"], python["stage"], python["terminal"])
    plan = _Plan(index["control"], index["stage"], index["dynamics"], index["terminal"], funcs["dynamics"],
                 funcs["stage"], funcs["terminal"], kernels.readable(*rule_tau), kernels.readable(*rule_x),
                 models if any(m is not None for m in models) else None)
    return plan._replace(fixed=_fixed_inputs(graph, plan))


def _fixed_inputs(graph: ControlGraph, plan: _Plan) -> tuple:
    """The compiled sweep's inputs of the dynamics and cost families (the same for every control prior)."""
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    dyn = graph.factors[plan.dynamics]
    Q = kernels.readable(dyn.noise_cov)[0]
    if dyn.affine is not None:
        F, c, _ = kernels.readable(*dyn.affine)
        low = high = np.zeros(du)
    else:
        F, c = np.zeros((T, dx, dx + du)), np.zeros((T, dx))
        low, high = ((np.full(du, -np.inf), np.full(du, np.inf)) if dyn.limits is None
                     else kernels.readable(*dyn.limits))
    stage = None if plan.stage is None else graph.factors[plan.stage]
    terminal = None if plan.terminal is None else graph.factors[plan.terminal]
    E = np.zeros((T, 0, dx + du)) if stage is None else kernels.readable(stage.measurement.E)[0]
    y_star = np.zeros((T, 0)) if stage is None else kernels.readable(stage.measurement.target)[0]
    E_T = np.zeros((0, dx)) if terminal is None else kernels.readable(terminal.measurement.E[0])[0]
    y_T = np.zeros(0) if terminal is None else kernels.readable(terminal.measurement.target[0])[0]
    return Q, F, c, low, high, E, y_star, E_T, y_T


def _compiled_forward(graph: ControlGraph, plan: _Plan, condition: bool, backend, rollout=None,
                      smooth: bool = False) -> Forward:
    """One graph's compiled sweep (:func:`_compiled_forwards` of one): its Forward, or what it raised."""
    out = _compiled_forwards([graph], plan, condition, backend, [rollout], smooth)[0]
    if isinstance(out, Exception):
        raise out
    return out


def _compiled_forwards(graphs, plan: _Plan, condition: bool, backend, rollouts, smooth: bool = False) -> list:
    """The compiled sweeps of graphs of one task that differ only in x_0's prior, the control prior and alpha,
    side by side (one call of each model function per step on every graph's points, a numpy model's
    included: :func:`i2c_fg.kernels.run_forward_sweep`): for each graph its Forward or the exception its
    sweep raised. rollouts: for each graph None or (x0, K, k) of a controller whose rollout rides along
    (:func:`forward`; all None or none). When a stacked call of a model function raises (or a numba one
    returns the wrong shape, its way of raising), each graph is swept on its own, so that a failure is its
    own graph's. ``smooth``: each graph's backward pass follows in the same call where the kernel can run it
    (:class:`_Swept`; :func:`i2c_fg.kernels.run_forward_sweep`)."""
    graph = graphs[0]
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    B = len(graphs)
    Q, F, c, low, high, E, y_star, E_T, y_T = plan.fixed  # (the sweep reads its inputs, writes none)
    alphas = np.array([float(g.alpha) for g in graphs])
    starts = [kernels.readable(g.initial.target(0), g.initial.noise(0, g.alpha)) for g in graphs]
    controls = [_control_arrays(g.factors[plan.control]) for g in graphs]
    stacked = [_stack(column) for column in zip(*(a[1:] for a in controls))]
    arguments = (_stack([m for m, _ in starts]), _stack([P for _, P in starts]), Q, F, c, low, high,
                 np.array([a.expert for a in controls]), *stacked, E, y_star, E_T, y_T, alphas, *plan.rule_tau,
                 *plan.rule_x, bool(condition))
    rolled = None
    if rollouts[0] is not None:
        rolled = [kernels.readable(*rollout) for rollout in rollouts]
        for rollout in rolled:
            if (rollout[0].shape, rollout[1].shape, rollout[2].shape) != ((dx,), (T, du, dx), (T, du)):
                raise ValueError(f"rollout must be (x0 [{dx}], K [{T}, {du}, {dx}], k [{T}, {du}]), got shapes "
                                 f"{[list(a.shape) for a in rollout]}")
        rolled = tuple(_stack(column) for column in zip(*rolled))
    x0_whitened = None  # x_0's whitened priors, for the backward passes in the sweep's call
    if smooth and condition:
        whitened = [g.initial.whitened for g in graphs]
        if all(w is not None for w in whitened):
            x0_whitened = (_stack([W for W, _ in whitened]), _stack([w for _, w in whitened]))
    names = ("dynamics", "cost", "terminal cost")
    if plan.python is None:
        out = kernels.run_forward_sweep(plan.f, plan.h, plan.h_T, *arguments, rollout=rolled, smooth=x0_whitened)
    else:
        python = tuple(m is not None for m in plan.python)
        try:
            with kernels.python_functions(*plan.python):
                out = kernels.run_forward_sweep(plan.f, plan.h, plan.h_T, *arguments, python=python, rollout=rolled,
                                                smooth=x0_whitened)
        except kernels.ShapeError as error:
            if B > 1:
                return [_attempt_forward(g, plan, condition, backend, r, smooth) for g, r in zip(graphs, rollouts)]
            raise NumericalError(f"{names[error.slot]} factor: function returned shape {list(error.shape)} for "
                                 f"{error.expected[0]} points, expected {list(error.expected)}",
                                 time_step=error.t) from None
        except Exception:
            if B > 1:
                return [_attempt_forward(g, plan, condition, backend, r, smooth) for g, r in zip(graphs, rollouts)]
            raise
    messages, rec, (x_r, u_r), log_lik, status, step, backward = out
    *smoothed, expected, ran, costed = backward
    results: list = []
    for b, g in enumerate(graphs):
        if B > 1 and status[b] in (8, 9):  # a model function raised (numba) or returned a wrong shape for the
            results.append(_attempt_forward(g, plan, condition, backend, rollouts[b], smooth))  # each on its own
        elif status[b] == 5:  # a belief the compiled sweep cannot factor (a singular one):
            results.append(_attempt(lambda g=g: _evaluate(_forward_steps(g, backend, condition))))  # eigen-roots
        elif status[b] != 0:
            results.append(_sweep_failure(status[b], step[b], T))
        else:
            done = tuple(g.factors[i] for i, c in ((plan.stage, costed[b, 0]), (plan.terminal, costed[b, 1]))
                         if i is not None and c)  # the cost families whose expected costs are in
            results.append(_attempt(lambda b=b, g=g, done=done: _forward_of(
                g, plan, condition, [a[b] for a in messages], [a[b] for a in rec],
                (x_r[b], u_r[b]) if x_r.shape[1] else None, log_lik[b],  # affine dynamics: no rollout rode
                (*(a[b] for a in smoothed), expected[b], done) if ran[b] else None)))
    return results


def _stack(arrays) -> np.ndarray:
    """C-contiguous arrays stacked on a new leading axis (a single one: a view of it with that axis; the
    compiled sweep reads its inputs and writes none of them)."""
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)


def _attempt_forward(graph, plan, condition, backend, rollout, smooth=False):
    return _attempt(lambda: _compiled_forward(graph, plan, condition, backend, rollout, smooth))


def _attempt(compute):
    try:
        return compute()
    except Exception as error:  # this graph's failure; the caller decides what it means
        return error


def _forward_of(graph, plan, condition, messages, rec, rollout, log_lik, smoothed=None) -> Forward:
    """One graph's Forward from its rows of the compiled sweeps' results."""
    prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, cross, mu, C = messages
    lin_K, lin_k, lin_S, st_H, st_b, st_O, dyn_H, dyn_b, dyn_O, tm_H, tm_b, tm_O = rec
    lin = Linearization()  # (the sweep checked its messages finite: status 10-12)
    for i, family in enumerate(graph.factors):
        if family.affine is not None:
            lin[i] = family.affine
        elif i == plan.control:
            lin[i] = LinearGaussian(lin_K, lin_k, lin_S)
        elif i == plan.dynamics:
            lin[i] = LinearGaussian(dyn_H, dyn_b, dyn_O)
        elif not condition:
            lin[i] = None
        elif i == plan.stage:
            lin[i] = LinearGaussian(st_H, st_b, st_O)
        else:
            lin[i] = LinearGaussian(tm_H, tm_b, tm_O)
    if condition:
        log_lik += sum(f.log_normalizer(graph.alpha) for f in graph.costs)
    else:
        log_lik = float("nan")
    fwd = Forward(prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, cross, mu, C, float(log_lik),
                  lin, rollout)
    if smoothed is None:
        return fwd
    swept = _Swept(*fwd)
    swept._smoothed = smoothed
    return swept


_SWEEP_FAILURES = {1: "dynamics factor: function returned non-finite values",
                   2: "{cost} factor: function returned non-finite values",
                   3: "the cost innovation covariance lost positive definiteness",
                   4: "the predicted state covariance lost positive definiteness",
                   5: "the belief covariance is not positive definite",
                   6: "non-finite values in the cost innovation covariance",
                   7: "non-finite values in the predicted state covariance",
                   8: "{cost} factor: function returned an array of the wrong shape (or raised inside numba)",
                   9: "dynamics factor: function returned an array of the wrong shape (or raised inside numba)",
                   10: "non-finite values in the predicted state covariance",
                   11: "non-finite values in the predicted mean",
                   12: "non-finite values in the filtered mean"}


def _sweep_failure(status: int, step: int, horizon: int) -> NumericalError:
    cost = "terminal cost" if step == horizon else "cost"
    return NumericalError(_SWEEP_FAILURES[int(status)].format(cost=cost), time_step=int(step))


# --- the backward passes --------------------------------------------------------------------------

class Smoothed(NamedTuple):
    """A backward pass's result: tau marginals [T, d], [T, d, d], x_T, and the posterior controller."""

    mean: np.ndarray
    cov: np.ndarray
    terminal: Gaussian
    controller: LinearGaussianPolicy


def information_smoother(graph: ControlGraph, lin: Linearization) -> Smoothed:
    """The exact posterior of the linear graph ``lin`` by square-root information elimination (module
    docstring): the posterior controller from the triangular factors, then the marginals forward
    (:func:`i2c_fg.kernels.information_backward`)."""
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    alpha = graph.alpha
    measured = []  # (family, its linear form, its step times, a stage step, the terminal step)
    control = dynamics = None
    for i, family in enumerate(graph.factors):
        if family.kind == "measurement" and lin[i] is not None:
            measured.append((family, lin[i], *_step_split(_hashable(family.steps), T)))
        elif family.kind == "control":
            control = lin[i]
        elif family.kind == "dynamics":
            dynamics = (family, lin[i])
    rows = sum(form.H.shape[1] for _, form, _, stage, _ in measured if len(stage))
    rows_T = sum(form.H.shape[1] for _, form, _, _, terminal in measured if terminal)
    A, r = np.zeros((T, rows, dx + du)), np.zeros((T, rows))
    A_T, r_T = np.zeros((rows_T, dx)), np.zeros(rows_T)
    col = col_T = 0
    for family, (H, b, Omega), steps, stage, terminal in measured:
        if family.is_cost:  # y* = E h + N(0, I / alpha), the targets stacked already
            noise, target = (np.eye(Omega.shape[-1]) / alpha)[None], family.measurement.target
        else:
            noise = np.stack([family.noise(t, alpha) for t in steps])
            target = np.stack([family.target(t) for t in steps])
        S, m, n = H.shape
        if (b.shape, Omega.shape, target.shape, noise.shape[1:]) != ((S, m), (S, m, m), (S, m), (m, m)) or \
                len(steps) != S or noise.shape[0] not in (1, S) or n not in (dx, dx + du):
            raise ValueError(f"the {family.name} factor's linear form does not fit its {len(steps)} steps: H "
                             f"{list(H.shape)}, b {list(b.shape)}, Omega {list(Omega.shape)}, target "
                             f"{list(target.shape)}, noise {list(noise.shape)}")
        info = kernels.whitened_rows_into(*kernels.contiguous(H, target, b, Omega, noise), steps, A, r, col, A_T,
                                          r_T, col_T)
        if info != 0:
            raise _not_pd(f"{family.name} factor covariance", Omega[info - 1] + noise[min(info - 1, len(noise) - 1)],
                          int(steps[info - 1]))
        col, col_T = col + H.shape[1] * (len(stage) > 0), col_T + H.shape[1] * terminal
    dfam, dlin = dynamics
    Q = dlin.Omega + dfam.noise_cov
    if graph.initial.whitened is None:
        raise _not_pd("initial state factor covariance", graph.initial.prior.cov, 0)
    W0, w0 = graph.initial.whitened
    mean, cov, s, S, K, k, Spi, info = kernels.information_backward(*kernels.contiguous(
        dlin.H, dlin.b, Q, control.H, control.b, control.Omega), A, r, A_T, r_T, W0, w0)
    if info > 0:
        raise _not_pd("control prior factor covariance", control.Omega[info - 1], info - 1)
    if info < 0:
        raise NumericalError("the smoothed initial state is not determined (singular information)", time_step=0)
    _check_finite(("smoothed covariance", cov), ("smoothed mean", mean))
    return Smoothed(mean, cov, Gaussian._of(s, S), _policy(K, k, Spi))


def _hashable(steps):
    """A family's steps as the cache key of :func:`_step_split` (a range or a tuple; anything else a tuple)."""
    return steps if isinstance(steps, (range, tuple)) else tuple(int(t) for t in steps)


@functools.lru_cache(maxsize=64)
def _step_split(steps, horizon: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """A family's steps (a range or a tuple) as an index array, its stage steps (< T) and whether T is one of
    them (formed once per family and horizon)."""
    array = np.asarray(steps, dtype=np.int64)
    stage = array[array < horizon]
    for a in (array, stage):
        a.setflags(write=False)
    return array, stage, bool((array == horizon).any())


def _policy(K, k, Spi) -> LinearGaussianPolicy:
    """The posterior controller of a backward pass's fresh arrays (checked: :meth:`LinearGaussianPolicy._of`)."""
    try:
        return LinearGaussianPolicy._of(*kernels.contiguous(K, k, Spi))
    except ValueError as error:  # a posterior conditional covariance that is not positive definite
        raise NumericalError(f"the posterior controller is not valid: {error}") from None


def rts(fwd: Forward) -> tuple[np.ndarray, np.ndarray]:
    """The covariance-form RTS sweep on tau: smoothed means [T, d] and covariances [T, d, d].

    Nothing in the backward conditional tau_t | x_{t+1} = N(G_t x_{t+1} + g_t, Lambda_t),
    G_t = J_t, g_t = mu_C,t - J_t m_{t+1}, Lambda_t = C_C,t - J_t P_{t+1} J_t^T, depends on the
    smoothed beliefs, so it is formed for all t at once (J_t^T = P_{t+1}^-1 F C_C,t); the sequential
    sweep is then mean_t = G_t s_{t+1} + g_t, cov_t = Lambda_t + G_t S_{t+1} G_t^T.
    """
    T, dx = fwd.cross.shape[0], fwd.cross.shape[1]
    L = np.linalg.cholesky(fwd.predicted_cov[1:])
    JT = np.linalg.solve(np.swapaxes(L, 1, 2), np.linalg.solve(L, fwd.cross))
    G = np.swapaxes(JT, 1, 2)
    g = fwd.filtered_mean - np.einsum("tdx,tx->td", G, fwd.predicted_mean[1:])
    Lam = fwd.filtered_cov - G @ fwd.cross  # J P J^T = C_C F^T P^-1 F C_C = G (F C_C)
    mean, cov = np.empty_like(fwd.filtered_mean), np.empty_like(fwd.filtered_cov)
    s, S = fwd.terminal_mean, fwd.terminal_cov
    for t in range(T - 1, -1, -1):
        Gt = G[t]
        mean_t = Gt @ s + g[t]
        cov_t = Lam[t] + Gt @ S @ Gt.T
        mean[t] = mean_t
        cov[t] = cov_t
        s, S = mean_t[:dx], cov_t[:dx, :dx]
    return mean, symmetrize(cov)


def gtsam_marginals(graph: ControlGraph, lin: Linearization) -> Smoothed:
    """Eliminate the linear graph in GTSAM and sweep its Bayes net forward for the marginals; the
    posterior controller is the elimination's conditional R u + S x = d (K = -R^-1 S, k = R^-1 d)."""
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    d = dx + du
    bayes_net = graph.gaussian_factor_graph(lin).eliminateSequential(graph.ordering())
    solution = bayes_net.optimize()
    dims = graph.dims
    conditionals = {}
    for i in range(bayes_net.size()):
        cond = bayes_net.at(i)
        keys = list(cond.keys())
        R, S = cond.R(), cond.S()
        model = cond.get_model()
        sigmas = np.ones(R.shape[0]) if model is None else np.asarray(model.sigmas())
        Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
        gains, col = {}, 0
        for key in keys[1:]:
            gains[key] = -Rinv @ S[:, col: col + dims[key]]
            col += dims[key]
        conditionals[keys[0]] = (gains, symmetrize((Rinv * sigmas**2) @ Rinv.T))

    def propagate(key: int, parents: list[int], joint: np.ndarray):
        gains, Sigma = conditionals[key]
        Gk = np.hstack([gains.get(p, np.zeros((dims[key], dims[p]))) for p in parents])
        return symmetrize(Gk @ joint @ Gk.T + Sigma), Gk @ joint

    mean, cov = np.empty((T, d)), np.empty((T, d, d))
    K, Spi = np.empty((T, du, dx)), np.empty((T, du, du))
    _, Pxx = conditionals[X(0)]
    for t in range(T):
        mean[t, :dx], mean[t, dx:] = solution.at(X(t)), solution.at(U(t))
        Puu, Pux = propagate(U(t), [X(t)], Pxx)
        cov[t, :dx, :dx], cov[t, dx:, :dx], cov[t, :dx, dx:], cov[t, dx:, dx:] = Pxx, Pux, Pux.T, Puu
        K[t], Spi[t] = conditionals[U(t)][0].get(X(t), np.zeros((du, dx))), conditionals[U(t)][1]
        Pxx, _ = propagate(X(t + 1), [X(t), U(t)], cov[t])
    k = mean[:, dx:] - np.einsum("tux,tx->tu", K, mean[:, :dx])
    return Smoothed(mean, cov, Gaussian(np.asarray(solution.at(X(T))), Pxx), _policy(K, k, Spi))


# --- one E-step -----------------------------------------------------------------------------------

def estep(graph: ControlGraph, backend=None, smoother: str = "information",
          rollout=None) -> tuple[Posterior, Forward]:
    """One E-step: forward sweep, then the backward pass ``smoother`` ("information", "rts" or "gtsam").

    backend: the moment-matching backend for nonlinear factors (unused when all are affine); rollout: a
    controller whose noise-free rollout rides along the forward sweep (:func:`forward`).
    Returns the posterior and the forward messages (with the linearisation).
    """
    if smoother not in SMOOTHERS:
        raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
    return _backward(graph, backend, smoother, _forward(graph, backend, True, rollout, smoother == "information"))


def _backward(graph: ControlGraph, backend, smoother: str, fwd: Forward, given=None) -> tuple[Posterior, Forward]:
    """The E-step after its forward sweep: the backward pass and the posterior's expected costs (``given``:
    those a compiled sweep left, computed with a batch's others, see :func:`_posterior`)."""
    if smoother == "information" and getattr(fwd, "_smoothed", None) is not None:
        return _posterior_of_sweep(graph, backend, fwd, given), fwd
    if smoother == "information":
        smoothed = information_smoother(graph, fwd.linearization)
    elif smoother == "gtsam":
        smoothed = gtsam_marginals(graph, fwd.linearization)
    else:
        mean, cov = rts(fwd)
        smoothed = Smoothed(mean, cov, Gaussian(fwd.terminal_mean, fwd.terminal_cov),
                            _policy(*_conditional(mean, cov, graph.dim_x)))
    return _posterior(graph, backend, smoothed, fwd.log_likelihood), fwd


def estep_batch(graphs, backend=None, smoother: str = "information", rollouts=None) -> list:
    """E-steps of several graphs of one task (the same families but for the control prior and alpha), the
    forward sweeps side by side (:func:`forward_batch`): for each graph, (posterior, forward messages)
    equal to :func:`estep`'s, or the exception its E-step raised (the others go on). rollouts: None or one
    controller (or None) per graph to ride along its sweep (:func:`forward`)."""
    if smoother not in SMOOTHERS:
        raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
    out = []
    fwds = _forward_batch(graphs, backend, rollouts, smoother == "information")
    given = _stacked_expected_costs(graphs, backend, fwds) if smoother == "information" else {}
    for j, (graph, fwd) in enumerate(zip(graphs, fwds)):
        if isinstance(fwd, Exception):
            out.append(fwd)
            continue
        try:
            out.append(_backward(graph, backend, smoother, fwd, given.get(j)))
        except Exception as error:  # this graph's failure; the caller decides what it means
            out.append(error)
    return out


def forward_batch(graphs, backend=None, rollouts=None) -> list:
    """The forward sweeps of several graphs of one task side by side: a step's call of a model function is
    made once on the stacked points of every sweep at that call (the function is batched over rows, so
    each sweep sees the rows it would get on its own): in one compiled call for the graphs that sweep
    compiled (:func:`_compiled_forwards`; each rollout of ``rollouts`` rides along its graph's sweep), the
    others stepped in Python. For each graph its Forward, or the exception its sweep raised (the others go
    on). When a stacked call raises, or returns no array of the stacked rows, each sweep's call is made on
    its own, so that a failure is its own sweep's."""
    return _forward_batch(graphs, backend, rollouts)


def _forward_batch(graphs, backend, rollouts, smooth: bool = False) -> list:
    """:func:`forward_batch`; ``smooth``: the compiled sweeps run the backward passes too (:class:`_Swept`)."""
    out: list = [None] * len(graphs)
    rollouts = [None] * len(graphs) if rollouts is None else list(rollouts)
    sweeps, requests = {}, {}
    groups: dict[tuple, tuple] = {}

    def advance(j: int, Y=None, error: Exception | None = None, first: bool = False) -> None:
        sweep = sweeps[j]
        try:
            if first:
                requests[j] = next(sweep)
            elif error is not None:
                requests[j] = sweep.throw(error)
            else:
                requests[j] = sweep.send(Y)
        except StopIteration as stop:
            out[j] = stop.value
        except Exception as failure:  # this sweep's; the others go on
            out[j] = failure

    with np.errstate(over="ignore", invalid="ignore"):
        for j, graph in enumerate(graphs):
            plan = _compiled_plan(graph, backend)
            if plan is not None:  # graphs sharing every family but the control prior sweep together
                key = (tuple(id(f) for i, f in enumerate(graph.factors) if i != plan.control),
                       rollouts[j] is None)
                groups.setdefault(key, (plan, []))[1].append(j)
            else:
                sweeps[j] = _forward_steps(graph, backend, True)
                advance(j, first=True)
        for plan, members in groups.values():
            try:
                swept = _compiled_forwards([graphs[j] for j in members], plan, True, backend,
                                           [rollouts[j] for j in members], smooth)
            except Exception:  # one member's (a rollout of the wrong shape): each on its own
                swept = [_attempt_forward(graphs[j], plan, True, backend, rollouts[j], smooth) for j in members]
            for j, answer in zip(members, swept):
                out[j] = answer
        while requests:
            calls: dict[tuple, list[int]] = {}
            for j in sorted(requests):
                key, _, points = requests[j]
                calls.setdefault((key, points.shape), []).append(j)
            now = {j: requests.pop(j) for j in list(requests)}
            for members in calls.values():
                for j, (Y, error) in zip(members, _stacked_call([now[j] for j in members])):
                    advance(j, Y, error)
    return out


def _stacked_call(requests) -> list[tuple]:
    """(g(X), None) or (None, error) for each request (key, g, X) of one family's call at one step: one call
    of the first request's g on the stacked X's, or one call each when that fails."""
    g, n = requests[0][1], requests[0][2].shape[0]
    if len(requests) > 1:
        try:
            Y = g(np.concatenate([points for _, _, points in requests]))
        except Exception:
            Y = None
        if isinstance(Y, np.ndarray) and Y.ndim == 2 and Y.shape[0] == n * len(requests):
            return [(Y[k * n:(k + 1) * n], None) for k in range(len(requests))]
    answers = []
    for _, g_k, points in requests:
        try:
            answers.append((g_k(points), None))
        except Exception as error:
            answers.append((None, error))
    return answers


def _conditional(mean: np.ndarray, cov: np.ndarray, dx: int):
    """(K, k, Sigma_pi) of p(u_t | x_t) from joint marginals of tau_t (Schur complement)."""
    from_joint = LinearGaussianPolicy.conditional_of_joint
    try:
        return from_joint(mean, cov, dx)
    except NotPositiveDefinite as error:
        raise NumericalError("the smoothed state covariance is not positive definite",
                             time_step=getattr(error, "index", None)) from None


def prior_marginals(graph: ControlGraph, backend=None) -> Posterior:
    """The beliefs of tau_t under the control prior alone (no cost conditioning), with
    the expected cost under them: the 'simulated prior' used to calibrate alpha."""
    fwd = forward(graph, backend, condition=False)
    terminal = Gaussian(fwd.predicted_mean[-1], fwd.predicted_cov[-1])
    policy = _policy(*_conditional(fwd.filtered_mean, fwd.filtered_cov, graph.dim_x))
    return _posterior(graph, backend, Smoothed(fwd.filtered_mean, fwd.filtered_cov, terminal, policy),
                      float("nan"))


def _posterior_of_sweep(graph: ControlGraph, backend, fwd: Forward, given=None) -> Posterior:
    """The posterior from the backward pass that followed the compiled sweep (``fwd._smoothed``: the
    marginals, x_T's, the posterior controller's arrays, the expected costs and the cost families they
    include): what :func:`information_smoother` and :func:`_posterior` give, from the same kernels."""
    mean, cov, s, S, K, k, Spi, expected, done = fwd._smoothed
    return _posterior(graph, backend, Smoothed(mean, cov, Gaussian._of(s, S), _policy(K, k, Spi)),
                      fwd.log_likelihood, expected, done, given)


def _posterior(graph: ControlGraph, backend, smoothed: Smoothed, log_lik: float, expected=None,
               done=(), given=None) -> Posterior:
    """The Posterior of a backward pass, the expected costs of the cost families summed in (``expected``
    [T + 1]: those of the families in ``done``, already computed; ``given``: the others', computed with
    other graphs' (:func:`_stacked_expected_costs`), in the order of :func:`_cost_parts`)."""
    T = graph.horizon
    expected = np.zeros(T + 1) if expected is None else expected
    parts = _cost_parts(graph, smoothed.mean, smoothed.cov, smoothed.terminal.mean, smoothed.terminal.cov, done)
    for i, (family, steps, where, mean, cov) in enumerate(parts):
        expected[where] += given[i] if given is not None else _expected_cost(family, steps, mean, cov, backend)
    return Posterior(smoothed.mean, smoothed.cov, smoothed.terminal, expected, log_lik, graph.cost_rank,
                     smoothed.controller)


def _cost_parts(graph: ControlGraph, mean, cov, terminal_mean, terminal_cov, done=()):
    """The expected costs a posterior with marginals (mean [T, d], cov [T, d, d]) and x_T's still needs:
    (family, steps, where in ``expected`` they go, the marginals of its input there) for each cost family
    not in ``done``, at its stage steps and then at T, in the order :func:`_posterior` sums them."""
    T, dx = graph.horizon, graph.dim_x
    done = {id(f) for f in done}
    for family in graph.costs:
        if id(family) in done:
            continue
        _, stage, terminal = _step_split(_hashable(family.steps), T)
        if len(stage):
            every = _is_steps(family.steps, range(T))  # the marginals as they are (no copy)
            m, P = (mean, cov) if every else (mean[stage], cov[stage])
            yield (family, stage, stage, *((m[:, :dx], P[:, :dx, :dx]) if family.on_state else (m, P)))
        if terminal:
            yield family, (T,), slice(T, T + 1), terminal_mean[None], terminal_cov[None]


def _stacked_expected_costs(graphs, backend, fwds) -> dict[int, list]:
    """The expected costs that the compiled sweeps of a batch left to Python (a numpy cost's), each cost
    family's for every sweep in one call of its h on all their points (h is batched over rows, so each
    sweep's costs are its own, to round-off): {sweep: its values in the order of :func:`_cost_parts`}, for
    the sweeps that ran their backward passes and share their families with another. A family that would
    stream stays one call per sweep; when a stacked call fails (a sweep's non-finite costs) the group is left
    to :func:`_posterior`, whose own calls say which sweep and step."""
    if backend is None:
        return {}
    groups: dict[tuple, list] = {}
    for j, (graph, fwd) in enumerate(zip(graphs, fwds)):
        smoothed = getattr(fwd, "_smoothed", None)
        if smoothed is not None:
            mean, cov, s, S, *_, done = smoothed
            parts = list(_cost_parts(graph, mean, cov, s, S, done))
            if parts:
                groups.setdefault(tuple(id(part[0]) for part in parts), []).append((j, parts))
    given: dict[int, list] = {}
    for members in groups.values():
        if len(members) < 2:
            continue
        try:
            columns = [_stacked_expected_cost(backend, [parts[i] for _, parts in members])
                       for i in range(len(members[0][1]))]
        except Exception:
            continue
        for b, (j, _) in enumerate(members):
            given[j] = [column[b] for column in columns]
    return given


def _stacked_expected_cost(backend, parts) -> list:
    """One family's expected costs at its steps under each sweep's marginals (``parts``: one (family, steps,
    where, mean, cov) each): in one call of h where that is what :func:`_expected_cost` would make per sweep."""
    family, steps, _, mean, _ = parts[0]
    rule = None if family.affine is not None else backend.rule(mean.shape[-1])
    if rule is None or family.compiled is not None or len(parts) * len(steps) * rule[0].size > STREAM_BUDGET:
        return [_expected_cost(family, steps, mean, cov, backend) for _, steps, _, mean, cov in parts]
    return list(family.expected_cost(np.stack([part[3] for part in parts]), np.stack([part[4] for part in parts]),
                                     backend))


#: Above this many points x dimensions over a cost family's steps, its expected cost is streamed step by
#: step through the compiled moments (memory O(points x d)) instead of one batched call of h.
STREAM_BUDGET = 1 << 22


def _expected_cost(family, steps, mean: np.ndarray, cov: np.ndarray, backend) -> np.ndarray:
    """E_q[C_t] = |y*_t - mu_t|^2 + tr S_t of a cost family at its steps under N(mean_i, cov_i)."""
    rule = None if backend is None or family.affine is not None else backend.rule(mean.shape[1])
    if rule is not None and family.compiled is not None:
        m = family.measurement
        out, info = kernels.expected_costs(family.compiled, family.on_state, family.dim_x,
                                           *kernels.readable(m.E, m.target, mean, cov, *rule))
        if info < 0:
            raise NumericalError(f"{family.name} factor: function returned non-finite values at the smoothed "
                                 f"belief", time_step=int(steps[-info - 1]))
        if info == 0:
            return out
    if rule is None or len(steps) * rule[0].size <= STREAM_BUDGET:
        return family.expected_cost(mean, cov, backend)
    rule = kernels.contiguous(*rule)
    out = np.empty(len(steps))
    for i, t in enumerate(steps):
        m, P = kernels.contiguous(mean[i], cov[i])
        mu_y, S_y, _ = _evaluate(_point_moments(family.function(int(t)), m, P, rule, family.measurement.rows,
                                                family.name, int(t)))
        e = family.target(int(t)) - mu_y
        out[i] = e @ e + np.trace(S_y)
    return out
