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

``smoother="rts"`` is the paper's covariance-form RTS sweep on tau (J_t = C_C,t F^T P_{t+1}^-1,
mean_t = mu_C,t + J_t (s_{t+1} - m_{t+1}), cov_t = C_C,t + J_t (S_{t+1} - P_{t+1}) J_t^T); it loses
digits when the predicted covariances are ill-conditioned. ``smoother="gtsam"`` eliminates the same
linear graph in GTSAM and sweeps its Bayes net forward. All three agree to round-off on
well-conditioned problems.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from gtsam.symbol_shorthand import U, X
from scipy.linalg import lapack

from .gaussian import (
    Gaussian,
    LinearGaussian,
    NotPositiveDefinite,
    NumericalError,
    linear_from_moments,
    psd_root,
    symmetrize,
)
from .graph import ControlGraph, Linearization
from .policy import LinearGaussianPolicy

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
        return float(np.sum(self.expected_cost))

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
    terminal_mean/terminal_cov: x_T after the measurements at T; log_likelihood; linearization.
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


# --- the typed steps ------------------------------------------------------------------------------

def condition_on_prior(m: np.ndarray, P: np.ndarray, lin: LinearGaussian) -> tuple[np.ndarray, np.ndarray]:
    """Joint of tau = [x; u] from x ~ N(m, P) and u = K x + k + N(0, Sigma): (mu [d], C [d, d])."""
    K, k, Sigma = lin
    KP = K @ P
    return np.concatenate([m, K @ m + k]), np.block([[P, KP.T], [KP, KP @ K.T + Sigma]])


def condition_on_measurement(mu: np.ndarray, C: np.ndarray, moments, target: np.ndarray, R: np.ndarray, t: int,
                             what: str):
    """Kalman update of N(mu, C) on target = g(v) + N(0, R) with moments (mu_y, S_y, C_vy) of g.

    Returns (mu', C', innovation v, lower Cholesky factor of S = S_y + R).
    """
    mu_y, S_y, C_vy = moments
    S = S_y + R
    L, info = lapack.dpotrf(S, lower=1, clean=1)
    if info != 0:
        raise _not_pd(f"{what} innovation covariance", S, t)
    v = target - mu_y
    SiCT = lapack.dpotrs(L, C_vy.T, lower=1)[0]  # S^-1 C_vy^T
    C_new = C - C_vy @ SiCT
    return mu + SiCT.T @ v, 0.5 * (C_new + C_new.T), v, L


def predict(moments, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x' = g(tau) + N(0, Q) with moments (mu_y, S_y, C_tau_y): (m', P', Cov(x', tau))."""
    mu_y, S_y, C_vy = moments
    P = S_y + Q
    return mu_y, 0.5 * (P + P.T), C_vy.T


def affine_moments(lin: LinearGaussian, mu: np.ndarray, C: np.ndarray):
    """Exact moments of y = H v + b + N(0, Omega) under N(mu, C)."""
    H, b, Omega = lin
    CH = C @ H.T
    return H @ mu + b, H @ CH + Omega, CH


def _not_pd(what: str, M: np.ndarray, t: int) -> NumericalError:
    if not np.all(np.isfinite(M)):
        return NumericalError(f"non-finite values in the {what}", time_step=t)
    eig = float(np.min(np.linalg.eigvalsh(symmetrize(M))))
    return NumericalError(f"the {what} lost positive definiteness (min eigenvalue {eig:.3g})", time_step=t)


# --- the forward sweep ----------------------------------------------------------------------------

def forward(graph: ControlGraph, backend=None, condition: bool = True) -> Forward:
    """The forward sweep (module docstring). ``condition=False`` skips the measurements, giving the
    prior (simulated) beliefs of the control prior.

    Overflow is not warned about but detected: a non-finite or indefinite covariance raises
    NumericalError at its time step.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return _forward(graph, backend, condition)


def _forward(graph: ControlGraph, backend, condition: bool) -> Forward:
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    d = dx + du
    alpha = graph.alpha
    prior_mean, prior_cov = np.empty((T, d)), np.empty((T, d, d))
    filt_mean, filt_cov = np.empty((T, d)), np.empty((T, d, d))
    pred_mean, pred_cov = np.empty((T + 1, dx)), np.empty((T + 1, dx, dx))
    cross = np.empty((T, dx, d))
    # per nonlinear family: its moments and input beliefs at each step, linearised in one batch afterwards
    records: dict[int, list] = {i: [] for i, f in enumerate(graph.factors) if f.affine is None}
    innovations: list[tuple[np.ndarray, np.ndarray]] = []
    initial = graph.initial
    mu, C = initial.target(0), initial.noise(0, alpha)
    for t in range(T + 1):
        pred_mean[t], pred_cov[t] = mu, C
        for i in graph.at(t):
            family = graph.factors[i]
            kind = family.kind
            if kind == "control":
                lin = family.linear_at(t, mu)
                if i in records:
                    records[i].append(lin)
                mu, C = condition_on_prior(mu, C, lin)
                prior_mean[t], prior_cov[t] = mu, C
            elif kind == "measurement":
                if condition:
                    mu, C, v, L = _measure(family, i, t, mu, C, dx, alpha, backend, records)
                    innovations.append((v, L))
            elif kind == "dynamics":
                filt_mean[t], filt_cov[t] = mu, C
                if family.affine is not None:
                    moments = affine_moments(_at(family.affine, t), mu, C)
                else:
                    moments = family.moments(t, mu, C, backend)
                    records[i].append((moments, mu, C))
                mu, C, cross[t] = predict(moments, family.noise(t, alpha))
                if lapack.dpotrf(C, lower=1, clean=1)[1] != 0:
                    raise _not_pd("predicted state covariance", C, t + 1)
    _check_finite(("predicted state covariance", pred_cov), ("predicted mean", pred_mean),
                  ("filtered mean", filt_mean))
    log_lik = float("nan")
    if condition:
        log_lik = sum(-0.5 * (float(w @ w) + 2.0 * float(np.log(np.diag(L)).sum()) + v.shape[0] * _LOG_2PI)
                      for v, L in innovations for w in (np.linalg.solve(L, v),))
        log_lik += sum(f.log_normalizer(alpha) for f in graph.costs)
    lin = Linearization()
    for i, family in enumerate(graph.factors):
        if family.affine is not None:
            lin[i] = family.affine
        elif family.kind == "control":
            lin[i] = LinearGaussian(*(np.stack(p) for p in zip(*records[i])))
        elif not records[i]:  # a measurement not conditioned on (prior simulation): no linearisation exists
            lin[i] = None
        else:
            lin[i] = _linearize_records(family, records[i])
    return Forward(prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, cross, mu, C,
                   float(log_lik), lin)


def _measure(family, i, t, mu, C, dx, alpha, backend, records):
    """Condition the belief (tau_t, or x_T at the end) on one measurement family's factor at t."""
    n = mu.shape[0]
    sub = family.on_state and n > dx  # a measurement of x_t while the belief is over tau_t
    mean_in, cov_in = (mu[:dx], C[:dx, :dx]) if sub else (mu, C)
    if family.affine is not None:
        moments = affine_moments(_at(family.affine, t, family), mean_in, cov_in)
    else:
        moments = family.moments(t, mean_in, cov_in, backend)
        records[i].append((moments, mean_in, cov_in))
    if sub:  # Cov(tau, y) = C_tau,x P_x^-1 C_x,y (exact under the statistical linearisation)
        mu_y, S_y, C_xy = moments
        moments = (mu_y, S_y, C[:, :dx] @ lapack.dpotrs(lapack.dpotrf(cov_in, lower=1, clean=1)[0], C_xy,
                                                         lower=1)[0])
    return condition_on_measurement(mu, C, moments, family.target(t), family.noise(t, alpha), t, family.name)


def _at(stacked: LinearGaussian, t: int, family=None) -> LinearGaussian:
    i = t if family is None else t - family.steps[0]
    return LinearGaussian(stacked.H[i], stacked.b[i], stacked.Omega[i])


def _linearize_records(family, rows) -> LinearGaussian:
    """The statistical linearisations of all steps of a nonlinear family, in one batch."""
    mu_y = np.stack([r[0][0] for r in rows])
    S_y = np.stack([r[0][1] for r in rows])
    C_vy = np.stack([r[0][2] for r in rows])
    mean, cov = np.stack([r[1] for r in rows]), np.stack([r[2] for r in rows])
    try:
        return linear_from_moments(mu_y, S_y, C_vy, mean, cov)
    except NotPositiveDefinite as error:
        t = family.steps[getattr(error, "index", 0) or 0]
        raise NumericalError(f"{family.kind} factor: the belief covariance is not positive definite",
                             time_step=t) from None


def _check_finite(*named: tuple[str, np.ndarray]) -> None:
    for name, value in named:
        finite = np.all(np.isfinite(value.reshape(value.shape[0], -1)), axis=1)
        if not finite.all():
            raise NumericalError(f"non-finite values in the {name}", time_step=int(np.argmin(finite)))


# --- the backward passes --------------------------------------------------------------------------

class Smoothed(NamedTuple):
    """A backward pass's result: tau marginals [T, d], [T, d, d], x_T, and the posterior controller."""

    mean: np.ndarray
    cov: np.ndarray
    terminal: Gaussian
    controller: LinearGaussianPolicy


def _whitened_rows(lin: LinearGaussian, target: np.ndarray, cov: np.ndarray, t: int, what: str):
    """W H and W (target - b) with W = chol(cov)^-1: a measurement's rows in square-root information form."""
    L, info = lapack.dpotrf(cov, lower=1, clean=1)
    if info != 0:
        raise _not_pd(f"{what} factor covariance", cov, t)
    # numpy's solve, not scipy's solve_triangular: per call on tiny matrices the latter costs ~30 us on one
    # BLAS thread and milliseconds with several (measured); LU of a triangular matrix is as accurate
    W = np.linalg.solve(L, np.column_stack([lin.H, target - lin.b]))
    return W[:, :-1], W[:, -1]


def information_smoother(graph: ControlGraph, lin: Linearization) -> Smoothed:
    """The exact posterior of the linear graph ``lin`` by square-root information elimination (module
    docstring): the posterior controller from the triangular factors, then the marginals forward."""
    T, dx, du = graph.horizon, graph.dim_x, graph.dim_u
    d = dx + du
    alpha = graph.alpha
    measurements = [[] for _ in range(T + 1)]  # (on_state, W H, W (y* - b)) per step
    control = dynamics = None
    for i, family in enumerate(graph.factors):
        if family.kind == "measurement":
            if lin[i] is None:
                continue
            for j, t in enumerate(family.steps):
                part = LinearGaussian(lin[i].H[j], lin[i].b[j], lin[i].Omega[j])
                cov = part.Omega + family.noise(t, alpha)
                measurements[t].append((family.on_state or t == T,
                                        *_whitened_rows(part, family.target(t), cov, t, family.name)))
        elif family.kind == "control":
            control = (family, lin[i])
        elif family.kind == "dynamics":
            dynamics = (family, lin[i])
    # message on x_T from its measurements
    rows = [(A, r) for _, A, r in measurements[T]]
    R = np.vstack([A for A, _ in rows]) if rows else np.zeros((0, dx))
    dvec = np.concatenate([r for _, r in rows]) if rows else np.zeros(0)
    K, k, Spi = np.empty((T, du, dx)), np.empty((T, du)), np.empty((T, du, du))
    G, g, Sw = np.empty((T, dx, d)), np.empty((T, dx)), np.empty((T, dx, dx))
    ncol = dx + du + dx + 1
    eye_x = np.eye(dx)
    dfam, dlin = dynamics
    cfam, clin = control
    for t in range(T - 1, -1, -1):
        F, c = dlin.H[t], dlin.b[t]
        Lq = psd_root(dlin.Omega[t] + dfam.noise(t, alpha))[0]
        blocks = [np.hstack([R @ Lq, R @ F[:, dx:], R @ F[:, :dx], (dvec - R @ c)[:, None]]),
                  np.hstack([eye_x, np.zeros((dx, d + 1))])]
        Wpi, wk = _whitened_rows(LinearGaussian(np.eye(du), np.zeros(du), clin.Omega[t]), clin.b[t],
                                 clin.Omega[t], t, "control prior")
        blocks.append(np.hstack([np.zeros((du, dx)), Wpi, -Wpi @ clin.H[t], wk[:, None]]))
        for on_state, A, r in measurements[t]:
            Au, Ax = (np.zeros((A.shape[0], du)), A) if on_state else (A[:, dx:], A[:, :dx])
            blocks.append(np.hstack([np.zeros((A.shape[0], dx)), Au, Ax, r[:, None]]))
        M = np.vstack(blocks)
        if M.shape[0] < ncol:
            M = np.vstack([M, np.zeros((ncol - M.shape[0], ncol))])
        Rt = np.linalg.qr(M, mode="r")
        Rww, Rwu, Rwx, dw = Rt[:dx, :dx], Rt[:dx, dx:d], Rt[:dx, d:d + dx], Rt[:dx, -1]
        Ruu, Rux, du_ = Rt[dx:d, dx:d], Rt[dx:d, d:d + dx], Rt[dx:d, -1]
        # the posterior controller p(u_t | x_t)
        Ruu_inv = np.linalg.solve(Ruu, np.eye(du))
        K[t], k[t] = -Ruu_inv @ Rux, Ruu_inv @ du_
        Spi[t] = Ruu_inv @ Ruu_inv.T
        # x_{t+1} | tau_t: F tau + c + L_q w with w | tau from the first block row
        LqRi = Lq @ np.linalg.solve(Rww, eye_x)
        G[t, :, :dx] = F[:, :dx] - LqRi @ Rwx
        G[t, :, dx:] = F[:, dx:] - LqRi @ Rwu
        g[t] = c + LqRi @ dw
        Sw[t] = LqRi @ LqRi.T
        R, dvec = Rt[d:d + dx, d:d + dx], Rt[d:d + dx, -1]
    # x_0: its prior and the message
    prior = graph.initial.prior
    W0, w0 = _whitened_rows(LinearGaussian(eye_x, np.zeros(dx), prior.cov), prior.mean, prior.cov, 0,
                            "initial state")
    R0 = np.linalg.qr(np.vstack([np.hstack([W0, w0[:, None]]), np.hstack([R, dvec[:, None]])]), mode="r")
    R0_inv = np.linalg.solve(R0[:dx, :dx], eye_x)
    s, S = R0_inv @ R0[:dx, -1], R0_inv @ R0_inv.T
    mean, cov = np.empty((T, d)), np.empty((T, d, d))
    for t in range(T):
        KS = K[t] @ S
        mean[t, :dx], mean[t, dx:] = s, K[t] @ s + k[t]
        cov[t, :dx, :dx], cov[t, dx:, :dx], cov[t, :dx, dx:] = S, KS, KS.T
        cov[t, dx:, dx:] = KS @ K[t].T + Spi[t]
        GC = G[t] @ cov[t]
        s, S = G[t] @ mean[t] + g[t], symmetrize(GC @ G[t].T + Sw[t])
    _check_finite(("smoothed covariance", cov), ("smoothed mean", mean))
    return Smoothed(mean, symmetrize(cov), Gaussian(s, S), _policy(K, k, symmetrize(Spi)))


def _policy(K, k, Spi) -> LinearGaussianPolicy:
    try:
        return LinearGaussianPolicy(K, k, Spi)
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

def estep(graph: ControlGraph, backend=None, smoother: str = "information") -> tuple[Posterior, Forward]:
    """One E-step: forward sweep, then the backward pass ``smoother`` ("information", "rts" or "gtsam").

    backend: the moment-matching backend for nonlinear factors (unused when all are affine).
    Returns the posterior and the forward messages (with the linearisation).
    """
    if smoother not in SMOOTHERS:
        raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
    fwd = forward(graph, backend)
    if smoother == "information":
        smoothed = information_smoother(graph, fwd.linearization)
    elif smoother == "gtsam":
        smoothed = gtsam_marginals(graph, fwd.linearization)
    else:
        mean, cov = rts(fwd)
        smoothed = Smoothed(mean, cov, Gaussian(fwd.terminal_mean, fwd.terminal_cov),
                            _policy(*_conditional(mean, cov, graph.dim_x)))
    return _posterior(graph, backend, smoothed, fwd.log_likelihood), fwd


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


def _posterior(graph: ControlGraph, backend, smoothed: Smoothed, log_lik: float) -> Posterior:
    T, dx = graph.horizon, graph.dim_x
    expected = np.zeros(T + 1)
    for family in graph.costs:
        steps = np.asarray(family.steps)
        stage = steps < T
        if stage.any():
            mean, cov = smoothed.mean[steps[stage]], smoothed.cov[steps[stage]]
            if family.on_state:
                mean, cov = mean[:, :dx], cov[:, :dx, :dx]
            expected[steps[stage]] += family.expected_cost(mean, cov, backend)
        if (~stage).any():
            expected[T] += family.expected_cost(smoothed.terminal.mean[None], smoothed.terminal.cov[None],
                                                backend)[0]
    return Posterior(smoothed.mean, smoothed.cov, smoothed.terminal, expected, log_lik, graph.cost_rank,
                     smoothed.controller)
