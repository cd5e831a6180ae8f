"""Finite-horizon, time-varying, affine LQR and its risk-sensitive variant: the exact references.

Problem (tau_t = [x_t; u_t], cost without 1/2, cross terms in W_t):

    min  sum_{t<T} (tau_t^T W_t tau_t - 2 w_t^T tau_t) + x_T^T W_T x_T - 2 w_T^T x_T
    s.t. x_{t+1} = F_t tau_t + c_t + eta_t,      F_t = [A_t B_t]

A tracking cost (tau - tau*)^T W (tau - tau*) has w = W tau*.
The value is V_t(x) = x^T P_t x - 2 p_t^T x + const, P_T = W_T, p_T = w_T, and

    P~ = P,  p~ = p                                            (risk neutral)
    P~ = (P^-1 + alpha Sigma_eta)^-1 = (I + alpha P Sigma_eta)^-1 P,
    p~ = (I + alpha P Sigma_eta)^-1 p                          (risk sensitive, exp(-alpha V / 2))
    Q_t = W_t + F_t^T P~_{t+1} F_t,   q_t = w_t + F_t^T (p~_{t+1} - P~_{t+1} c_t)
    K_t = -Q_uu^-1 Q_ux,   k_t = Q_uu^-1 q_u,   u_t = K_t x_t + k_t
    P_t = Q_xx + K_t^T Q_ux,   p_t = q_x + K_t^T q_u

The risk-sensitive form is the backward message of i2c with process noise: the
value's Gaussian message exp(-alpha V / 2) convolved with the noise (section
2.2 of the paper); it never inverts P, so a singular terminal weight is fine.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .gaussian import psd_solve, symmetrize
from .rollout import AffineModel, rollout


class LQRSolution(NamedTuple):
    """K [T, du, dx], k [T, du]: the affine feedback u_t = K_t x_t + k_t;
    P [T+1, dx, dx], p [T+1, dx]: the value V_t(x) = x^T P_t x - 2 p_t^T x + const;
    F [T, dx, dx+du], c [T, dx]: the dynamics (for rollouts)."""

    K: np.ndarray
    k: np.ndarray
    P: np.ndarray
    p: np.ndarray
    F: np.ndarray
    c: np.ndarray

    def rollout(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The noiseless closed-loop trajectory from x0 [dx]: x [T+1, dx], u [T, du] (x0 [N, dx]: a batch,
        x [N, T+1, dx], u [N, T, du]); without action limits, as the Riccati recursion assumes."""

        def feedback(t: int, x: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
            return x @ self.K[t].T + self.k[t]

        return rollout(AffineModel(self.F, self.c), feedback, x0)


def solve_lqr(F: np.ndarray, c: np.ndarray, W: np.ndarray, w: np.ndarray, W_T: np.ndarray, w_T: np.ndarray,
              alpha: float = 1.0, noise_cov: np.ndarray | None = None) -> LQRSolution:
    """The backward Riccati recursion above.

    F [T, dx, d], c [T, dx], W [T, d, d], w [T, d], W_T [dx, dx], w_T [dx].
    noise_cov [T, dx, dx] or [dx, dx] (None: risk neutral) with alpha: the
    risk-sensitive regularisation P~ = (P^-1 + alpha Sigma_eta)^-1.
    """
    T, dx, d = F.shape
    du = d - dx
    if noise_cov is not None:
        noise_cov = np.broadcast_to(noise_cov, (T, dx, dx))
    K, k = np.empty((T, du, dx)), np.empty((T, du))
    P, p = np.empty((T + 1, dx, dx)), np.empty((T + 1, dx))
    P[T], p[T] = symmetrize(W_T), w_T
    eye = np.eye(dx)
    for t in range(T - 1, -1, -1):
        Pn, pn = P[t + 1], p[t + 1]
        if noise_cov is not None:
            M = eye + alpha * Pn @ noise_cov[t]  # P~ = M^-1 P, p~ = M^-1 p
            Pn = symmetrize(np.linalg.solve(M, Pn))
            pn = np.linalg.solve(M, pn)
        Q = symmetrize(W[t] + F[t].T @ Pn @ F[t])
        q = w[t] + F[t].T @ (pn - Pn @ c[t])
        Quu, Qux = Q[dx:, dx:], Q[dx:, :dx]
        K[t] = -psd_solve(Quu, Qux)
        k[t] = psd_solve(Quu, q[dx:])
        P[t] = symmetrize(Q[:dx, :dx] + K[t].T @ Qux)
        p[t] = q[:dx] + K[t].T @ q[dx:]
    return LQRSolution(K, k, P, p, np.ascontiguousarray(F), np.ascontiguousarray(c))


def task_lqr(task, control_prior=None, alpha: float = 1.0, risk_sensitive: bool = False) -> LQRSolution:
    """LQR for a linear task with z = [x; u] (h = None) and its own weights.

    control_prior: an optional LinearGaussianPolicy N(K' x + k', Sigma) whose
    log-density, scaled to cost units, is added: (u - K' x - k')^T (alpha Sigma)^-1 (...).
    For an open-loop prior this is the control weight R + (alpha Sigma_u)^-1
    pulling u towards mu_u. risk_sensitive: regularise with the task's process
    noise and alpha.
    """
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    affine = task.dynamics.affine(T)
    if affine is None or task.cost.h is not None or (task.cost.has_terminal and task.cost.terminal_h is not None):
        raise ValueError("task_lqr needs LinearDynamics and a cost with h = None (z = [x; u])")
    F, c = affine
    targets, weights = task.cost.targets(T)
    W = np.array(weights)
    w = np.einsum("tij,tj->ti", weights, targets)
    if control_prior is not None:
        D = np.concatenate([-control_prior.K, np.broadcast_to(np.eye(du), (T, du, du))], axis=2)  # D tau = u - K'x
        M = np.linalg.inv(alpha * control_prior.cov)  # outside any recursion: a reference only
        W = W + np.swapaxes(D, 1, 2) @ M @ D
        w = w + np.einsum("tdi,tij,tj->td", np.swapaxes(D, 1, 2), M, control_prior.k)
    if task.cost.has_terminal:
        W_T, w_T = task.cost.terminal_weight, task.cost.terminal_weight @ task.cost.terminal_target
    else:
        W_T, w_T = np.zeros((dx, dx)), np.zeros(dx)
    noise = task.dynamics.noise(T) if risk_sensitive else None
    return solve_lqr(F, c, W, w, W_T, w_T, alpha=alpha, noise_cov=noise)
