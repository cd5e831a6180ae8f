"""The E-step: a forward filter over the factor graph and a backward RTS sweep on tau.

Forward, t = 0..T-1, from the prediction N(m_t, P_t) of x_t (x_0: its prior):

1. control prior u = K x + k + eps, eps ~ N(0, Sigma_pi), gives the joint of tau_t
       mu = [m; K m + k],   C = [[P, P K^T], [K P, K P K^T + Sigma_pi]]
2. cost innovation with the (whitened) pseudo-measurement y*_t = H tau + b + N(0, Omega + I/alpha)
       S = H C H^T + Omega + I/alpha,   G = C H^T S^-1
       mu_C = mu + G (y* - H mu - b),   C_C = C - G S G^T
3. dynamics prediction x_{t+1} = F tau + c + N(0, Omega + Sigma_eta)
       m_{t+1} = F mu_C + c,   P_{t+1} = F C_C F^T + Omega + Sigma_eta

The terminal cost is a measurement update of N(m_T, P_T); that updated belief is
the smoothed x_T. Backward, t = T-1..0, with J_t = C_C,t F^T P_{t+1}^-1:

    mean_t = mu_C,t + J_t (s_{t+1} - m_{t+1}),   cov_t = C_C,t + J_t (S_{t+1} - P_{t+1}) J_t^T

For affine factors this is the exact posterior of the linear Gaussian graph;
for nonlinear ones each factor is first linearised statistically at the forward
belief (H, b, Omega), and the sweep is exact for that linearised graph. The
innovations also give log p(y* | alpha) of that graph.

``smoother="gtsam"`` replaces the backward sweep: GTSAM eliminates the same
linear graph (x_T, u_{T-1}, x_{T-1}, ..., x_0) into a Bayes net whose
conditionals are then swept forward to recover the same marginals.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from gtsam.symbol_shorthand import U, X
from scipy.linalg import lapack, solve_triangular

from .factors import LinearGaussian
from .gaussian import Gaussian, NumericalError, symmetrize
from .graph import ControlGraph, Linearization
from .policy import ExpertPolicy, LinearGaussianPolicy

_LOG_2PI = math.log(2.0 * math.pi)
SMOOTHERS = ("rts", "gtsam")


class Posterior(NamedTuple):
    """Smoothed marginals of one E-step (time first).

    mean: [T, dx+du] and cov: [T, dx+du, dx+du] of tau_t = [x_t; u_t];
    terminal: Gaussian of x_T; expected_cost: [T+1] E_q[C_t], the last entry the
    terminal cost (cost units, no 1/2); log_likelihood: log p(z* | alpha) of the
    (linearised) graph; cost_rank: the number of cost dimensions over the whole
    horizon (sum of rank Theta_t, terminal included).
    """

    mean: np.ndarray
    cov: np.ndarray
    terminal: Gaussian
    expected_cost: np.ndarray
    log_likelihood: float
    cost_rank: int

    @property
    def dim_x(self) -> int:
        return self.terminal.dim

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
        return float(np.sum(self.expected_cost))

    def policy(self) -> LinearGaussianPolicy:
        """The posterior controller p(u_t | x_t): K_t = Sigma_ux Sigma_xx^-1, k_t, Sigma_pi,t."""
        return LinearGaussianPolicy.from_joint(self.mean, self.cov, self.dim_x)

    def open_loop_policy(self) -> LinearGaussianPolicy:
        """The posterior u-marginals N(mu_u,t, Sigma_uu,t), ignoring the state."""
        T = self.mean.shape[0]
        return LinearGaussianPolicy.open_loop(self.action_mean, self.action_cov, T, self.dim_x)

    def expert_policy(self, closed_loop: LinearGaussianPolicy | None = None) -> ExpertPolicy:
        """The expert mixture of the posterior controller (``closed_loop``, if already formed) and
        the u-marginals, weighted by the plausibility of x under the smoothed state marginals."""
        dx = self.dim_x
        closed_loop = self.policy() if closed_loop is None else closed_loop
        return ExpertPolicy(closed_loop, self.open_loop_policy(), self.mean[:, :dx], self.cov[:, :dx, :dx])


class Forward(NamedTuple):
    """The forward sweep's messages (time first); internal to the E-step, but returned for study.

    prior_mean/prior_cov: tau_t after the control prior [T, d], [T, d, d];
    filtered_mean/filtered_cov: tau_t after the cost innovation;
    predicted_mean/predicted_cov: x_t before it [T+1, dx], [T+1, dx, dx];
    predicted_chol: lower Cholesky factors of predicted_cov;
    cross: F C_C,t = Cov(x_{t+1}, tau_t) [T, dx, d];
    terminal: the belief of x_T after the terminal cost; log_likelihood; linearization.
    """

    prior_mean: np.ndarray
    prior_cov: np.ndarray
    filtered_mean: np.ndarray
    filtered_cov: np.ndarray
    predicted_mean: np.ndarray
    predicted_cov: np.ndarray
    predicted_chol: np.ndarray
    cross: np.ndarray
    terminal_mean: np.ndarray
    terminal_cov: np.ndarray
    log_likelihood: float
    linearization: Linearization


def _not_pd(what: str, M: np.ndarray, t: int) -> NumericalError:
    if not np.all(np.isfinite(M)):
        return NumericalError(f"non-finite values in the {what}", time_step=t)
    eig = float(np.min(np.linalg.eigvalsh(symmetrize(M))))
    return NumericalError(f"the {what} lost positive definiteness (min eigenvalue {eig:.3g})", time_step=t)


def forward(graph: ControlGraph, backend=None, condition: bool = True) -> Forward:
    """The forward sweep (steps 1-3 above). ``condition=False`` skips the cost and
    terminal updates, giving the prior (simulated) beliefs of the control prior.

    Overflow is not warned about but detected: a non-finite or indefinite
    covariance raises NumericalError at its time step.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return _forward(graph, backend, condition)


def _forward(graph: ControlGraph, backend, condition: bool) -> Forward:
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    d = dx + du
    control = graph.control
    control_affine = control.affine is not None
    if control_affine:
        K, k, Sigma_pi = control.affine
    else:
        K, k, Sigma_pi = np.empty((T, du, dx)), np.empty((T, du)), np.empty((T, du, du))
    cost, dyn = graph.cost, graph.dynamics
    y_star = cost.measurement.target
    r = y_star.shape[1]
    noise_z = np.eye(r) / graph.alpha

    # affine factors: everything that does not depend on the belief is formed once, vectorised
    cost_affine, dyn_affine = cost.affine is not None, dyn.affine is not None
    # nonlinear factors: the filter uses the backend's moments directly; their linear form
    # (H, b, Omega) for the record and the GTSAM graph is formed for all steps after the sweep
    if cost_affine:
        Hc, bc, Oc = cost.affine
        R_all, target_all = Oc + noise_z, y_star - bc
    else:
        cost_mu, cost_S, cost_C = np.empty((T, r)), np.empty((T, r, r)), np.empty((T, d, r))
    if dyn_affine:
        F_all, c_all, Od = dyn.affine
        Q_all = Od + dyn.noise
    else:
        dyn_mu, dyn_S, dyn_C = np.empty((T, dx)), np.empty((T, dx, dx)), np.empty((T, d, dx))

    prior_mean, prior_cov = np.empty((T, d)), np.empty((T, d, d))
    filt_mean, filt_cov = np.empty((T, d)), np.empty((T, d, d))
    pred_mean, pred_cov = np.empty((T + 1, dx)), np.empty((T + 1, dx, dx))
    pred_chol = np.empty((T + 1, dx, dx))
    cross = np.empty((T, dx, d))
    innovation, innovation_chol = np.zeros((T, r)), np.zeros((T, r, r))
    potrf, potrs = lapack.dpotrf, lapack.dpotrs

    m, P = graph.initial.prior.mean, graph.initial.prior.cov
    for t in range(T):
        pred_mean[t] = m
        pred_cov[t] = P
        # 1. control prior: joint of tau_t
        if not control_affine:
            K[t], k[t], Sigma_pi[t] = control.linearize(t, m)
        mu, C = prior_mean[t], prior_cov[t]
        Kt = K[t]
        KP = Kt @ P
        mu[:dx] = m
        mu[dx:] = Kt @ m + k[t]
        C[:dx, :dx] = P
        C[dx:, :dx] = KP
        C[:dx, dx:] = KP.T
        C[dx:, dx:] = KP @ Kt.T + Sigma_pi[t]
        # 2. cost innovation
        if condition:
            if cost_affine:
                H = Hc[t]
                HC = H @ C
                S = HC @ H.T + R_all[t]
                v = target_all[t] - H @ mu
            else:
                mu_y, S_y, C_y = cost.moments(t, mu, C, backend)
                cost_mu[t], cost_S[t], cost_C[t] = mu_y, S_y, C_y
                HC = C_y.T
                S = S_y + noise_z
                v = y_star[t] - mu_y
            L, info = potrf(S, lower=1, clean=0)
            if info != 0:
                raise _not_pd("cost innovation covariance", S, t)
            SiHC = potrs(L, HC, lower=1)[0]
            mu_C = mu + SiHC.T @ v
            C_C = C - HC.T @ SiHC
            C_C += C_C.T
            C_C *= 0.5
            innovation[t] = v
            innovation_chol[t] = L
        else:
            mu_C, C_C = mu, C
        filt_mean[t] = mu_C
        filt_cov[t] = C_C
        # 3. dynamics prediction
        if dyn_affine:
            F = F_all[t]
            FC = F @ C_C
            m = F @ mu_C + c_all[t]
            P = FC @ F.T + Q_all[t]
        else:
            m, S_x, C_x = dyn.moments(t, mu_C, C_C, backend)
            dyn_mu[t], dyn_S[t], dyn_C[t] = m, S_x, C_x
            FC = C_x.T
            P = S_x + dyn.noise[t]
        cross[t] = FC
        P += P.T
        P *= 0.5
        L, info = potrf(P, lower=1, clean=1)
        if info != 0:
            raise _not_pd("predicted state covariance", P, t + 1)
        pred_chol[t + 1] = L
    pred_mean[T], pred_cov[T] = m, P
    pred_chol[0] = np.linalg.cholesky(graph.initial.prior.cov)
    _check_finite(("predicted state covariance", pred_cov), ("predicted mean", pred_mean),
                  ("filtered mean", filt_mean))

    log_lik = float("nan")
    terminal_lin = None
    if condition:
        # log N(v_t; 0, S_t) of every innovation, from the stored Cholesky factors
        w = np.linalg.solve(np.tril(innovation_chol), innovation[:, :, None])[:, :, 0]
        log_det = 2.0 * np.log(np.diagonal(innovation_chol, axis1=1, axis2=2)).sum()
        log_lik = -0.5 * (np.einsum("ti,ti->", w, w) + log_det + T * r * _LOG_2PI)
        if graph.terminal is not None:
            terminal_lin = graph.terminal.linearize(m, P, backend)
            m, P, terminal_log_lik = _measurement_update(m, P, terminal_lin, graph.terminal.measurement.target[0],
                                                         graph.alpha, T)
            log_lik += terminal_log_lik
        log_lik += _likelihood_correction(graph)
    if not cost_affine:
        Hc, bc, Oc = _linear_from_moments(cost_mu, cost_S, cost_C, prior_mean, prior_cov, "cost", condition)
    if not dyn_affine:
        F_all, c_all, Od = _linear_from_moments(dyn_mu, dyn_S, dyn_C, filt_mean, filt_cov, "dynamics", True)
    lin = Linearization(LinearGaussian(K, k, Sigma_pi), LinearGaussian(Hc, bc, Oc), LinearGaussian(F_all, c_all, Od),
                        terminal_lin)
    return Forward(prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, pred_chol, cross,
                   m, P, float(log_lik), lin)


def _linear_from_moments(mu, S, C, mean, cov, factor: str, formed: bool) -> LinearGaussian:
    """The statistical linearisations of all steps of a nonlinear factor family, in one batch."""
    from .inference import linear_from_moments

    if not formed:  # the cost was not conditioned on (prior simulation): no linearisation exists
        T, r, d = mu.shape[0], mu.shape[1], mean.shape[1]
        return LinearGaussian(np.full((T, r, d), np.nan), np.full((T, r), np.nan), np.full((T, r, r), np.nan))
    return linear_from_moments(mu, S, C, mean, cov, factor)


def _check_finite(*named: tuple[str, np.ndarray]) -> None:
    for name, value in named:
        finite = np.all(np.isfinite(value.reshape(value.shape[0], -1)), axis=1)
        if not finite.all():
            raise NumericalError(f"non-finite values in the {name}", time_step=int(np.argmin(finite)))


def _measurement_update(m, P, lin: LinearGaussian, target, alpha: float, t: int):
    """Condition N(m, P) on target = H x + b + N(0, Omega + I / alpha); also return log N(target)."""
    H, b, Omega = lin
    r = b.shape[0]
    HP = H @ P
    S = HP @ H.T + Omega + np.eye(r) / alpha
    L, info = lapack.dpotrf(S, lower=1, clean=1)
    if info != 0:
        raise _not_pd("terminal innovation covariance", S, t)
    v = target - H @ m - b
    SiHP = lapack.dpotrs(L, HP, lower=1)[0]
    w = solve_triangular(L, v, lower=True)
    log_lik = -0.5 * (w @ w + 2.0 * np.log(np.diag(L)).sum() + r * _LOG_2PI)
    return m + SiHP.T @ v, symmetrize(P - HP.T @ SiHP), log_lik


def _likelihood_correction(graph: ControlGraph) -> float:
    """Turn the whitened innovations' log density into log p(z* | alpha).

    Adds sum_t 0.5 log pdet(Theta_t) (the Jacobian of z -> E z) and removes the
    zero padding rows of lower-rank steps (each contributed log N(0; 0, 1/alpha)).
    """
    measurements = [graph.cost.measurement] + ([graph.terminal.measurement] if graph.terminal else [])
    correction = 0.0
    for m in measurements:
        padding = int(m.E.shape[0] * m.E.shape[1] - m.rank.sum())
        correction += float(m.log_pdet.sum()) + 0.5 * padding * (_LOG_2PI - math.log(graph.alpha))
    return correction


def _cost_rank(graph: ControlGraph) -> int:
    rank = int(graph.cost.measurement.rank.sum())
    return rank + (int(graph.terminal.measurement.rank.sum()) if graph.terminal is not None else 0)


def rts(fwd: Forward) -> tuple[np.ndarray, np.ndarray]:
    """The backward RTS sweep on tau: smoothed means [T, d] and covariances [T, d, d].

    Nothing in the backward conditional tau_t | x_{t+1} = N(G_t x_{t+1} + g_t, Lambda_t),
    G_t = J_t, g_t = mu_C,t - J_t m_{t+1}, Lambda_t = C_C,t - J_t P_{t+1} J_t^T, depends on the
    smoothed beliefs, so it is formed for all t at once (J_t^T = P_{t+1}^-1 F C_C,t from the
    stored Cholesky factors); the sequential sweep is then mean_t = G_t s_{t+1} + g_t,
    cov_t = Lambda_t + G_t S_{t+1} G_t^T.
    """
    T, dx = fwd.cross.shape[0], fwd.cross.shape[1]
    L = fwd.predicted_chol[1:]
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


def gtsam_marginals(graph: ControlGraph, lin: Linearization) -> tuple[np.ndarray, np.ndarray, Gaussian]:
    """Eliminate the linear graph in GTSAM and sweep its Bayes net forward for the marginals.

    Returns tau means [T, d], covariances [T, d, d] and the Gaussian of x_T.
    """
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    d = dx + du
    bayes_net = graph.gaussian_factor_graph(lin).eliminateSequential(graph.ordering())
    solution = bayes_net.optimize()
    dims = {X(t): dx for t in range(T + 1)} | {U(t): du for t in range(T)}
    conditionals = {}
    for i in range(bayes_net.size()):
        c = bayes_net.at(i)
        keys = list(c.keys())
        R, S = c.R(), c.S()
        model = c.get_model()
        sigmas = np.ones(R.shape[0]) if model is None else np.asarray(model.sigmas())
        Rinv = solve_triangular(R, np.eye(R.shape[0]), lower=False)
        gains, col = {}, 0
        for key in keys[1:]:
            gains[key] = -Rinv @ S[:, col: col + dims[key]]
            col += dims[key]
        conditionals[keys[0]] = (gains, symmetrize((Rinv * sigmas**2) @ Rinv.T))

    def propagate(key: int, parents: list[int], joint: np.ndarray) -> np.ndarray:
        """Cov of the frontal given the joint covariance of ``parents`` (in that order)."""
        gains, Sigma = conditionals[key]
        G = np.hstack([gains.get(p, np.zeros((dims[key], dims[p]))) for p in parents])
        return symmetrize(G @ joint @ G.T + Sigma), G @ joint

    mean, cov = np.empty((T, d)), np.empty((T, d, d))
    _, Pxx = conditionals[X(0)]
    for t in range(T):
        mean[t, :dx], mean[t, dx:] = solution.at(X(t)), solution.at(U(t))
        Puu, Pux = propagate(U(t), [X(t)], Pxx)
        cov[t, :dx, :dx], cov[t, dx:, :dx], cov[t, :dx, dx:], cov[t, dx:, dx:] = Pxx, Pux, Pux.T, Puu
        Pxx, _ = propagate(X(t + 1), [X(t), U(t)], cov[t])
    terminal = Gaussian(np.asarray(solution.at(X(T))), Pxx)
    return mean, cov, terminal


def estep(graph: ControlGraph, backend=None, smoother: str = "rts") -> tuple[Posterior, Forward]:
    """One E-step: forward sweep, then the backward pass ``smoother`` ("rts" or "gtsam").

    backend: the moment-matching backend for nonlinear factors (unused when all are affine).
    Returns the posterior and the forward messages (with the linearisation).
    """
    if smoother not in SMOOTHERS:
        raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
    fwd = forward(graph, backend)
    if smoother == "rts":
        mean, cov = rts(fwd)
        terminal = Gaussian(fwd.terminal_mean, fwd.terminal_cov)
    else:
        mean, cov, terminal = gtsam_marginals(graph, fwd.linearization)
    return _posterior(graph, backend, mean, cov, terminal, fwd.log_likelihood), fwd


def prior_marginals(graph: ControlGraph, backend=None) -> Posterior:
    """The beliefs of tau_t under the control prior alone (no cost conditioning), with
    the expected cost under them: the 'simulated prior' used to calibrate alpha."""
    fwd = forward(graph, backend, condition=False)
    terminal = Gaussian(fwd.predicted_mean[-1], fwd.predicted_cov[-1])
    return _posterior(graph, backend, fwd.filtered_mean, fwd.filtered_cov, terminal, float("nan"))


def _posterior(graph, backend, mean, cov, terminal, log_lik) -> Posterior:
    expected = np.empty(graph.horizon + 1)
    expected[:-1] = graph.cost.expected_cost(mean, cov, backend)
    expected[-1] = 0.0 if graph.terminal is None else graph.terminal.expected_cost(terminal.mean, terminal.cov,
                                                                                    backend)
    return Posterior(mean, cov, terminal, expected, log_lik, _cost_rank(graph))
