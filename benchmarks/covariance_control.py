"""i2c covariance control against convex covariance steering on the paper's unstable linear system.

    python benchmarks/covariance_control.py        (needs the bench extra: cvxpy)

The paper's unstable linear problem (``tasks.make("linear_covariance")``): steer x_T to N(mu*, Sigma*) with minimum
expected energy E sum_t u_t^T R u_t. The reference is the discrete-time minimum-energy covariance steering
problem with deterministic linear feedback u_t = v_t + K_t (x_t - mu_t), convex after the substitution
U_t = K_t Sigma_t (Okamoto, Goldshtein & Tsiotras, IEEE L-CSS 2018): the mean part is least norm

    min sum_t v_t^T R v_t   s.t.  mu_{t+1} = A mu_t + B v_t + a,  mu_0 = m_0,  mu_T = mu*

and the covariance part an SDP over Sigma_t, U_t, Y_t (Y_t >= U_t Sigma_t^-1 U_t^T by a Schur complement):

    min sum_t tr(R Y_t)  s.t.  [[Sigma_t, U_t^T], [U_t, Y_t]] >= 0,  Sigma_0 = P_0,  Sigma_T = Sigma* (or <=),
    Sigma_{t+1} = A Sigma_t A^T + B U_t A^T + A U_t^T B^T + B Y_t B^T + Sigma_eta,   K_t = U_t Sigma_t^-1.

Both controllers are then propagated exactly through the true dynamics with process noise
(:func:`i2c_fg.covariance.closed_loop`), and their expected energy split into the mean action, the
feedback and the injected noise (:func:`i2c_fg.covariance.control_energy`). Printed figures, no assertions.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import cvxpy as cp
import numpy as np

import i2c_fg as i2c
from i2c_fg.covariance import closed_loop, control_energy, kl_gaussian
from i2c_fg.tasks import linear_covariance as L


class Deterministic(NamedTuple):
    """u_t = K_t x_t + k_t with no injected noise (cov = 0), in the policy layout closed_loop reads."""

    K: np.ndarray
    k: np.ndarray
    cov: np.ndarray


def steering(task, equality: bool = True) -> tuple[Deterministic, float, float]:
    """The convex covariance-steering controller of a linear covariance task: (policy, SDP slack, seconds)."""
    T, dx, du = task.horizon, task.dim_x, task.dim_u
    F, c = task.dynamics.affine(T)
    A, B, a = F[0, :, :dx], F[0, :, dx:], c[0]
    noise = task.dynamics.noise(T)[0]
    R = np.eye(du) * L.R
    target = task.terminal_distribution
    start = time.perf_counter()
    # the mean part
    mu, v = cp.Variable((T + 1, dx)), cp.Variable((T, du))
    cons = [mu[0] == task.x0.mean, mu[T] == target.mean]
    cons += [mu[t + 1] == A @ mu[t] + B @ v[t] + a for t in range(T)]
    cp.Problem(cp.Minimize(cp.sum_squares(v) * L.R), cons).solve(solver=cp.CLARABEL)
    # the covariance part
    S = [cp.Variable((dx, dx), symmetric=True) for _ in range(T + 1)]
    U = [cp.Variable((du, dx)) for _ in range(T)]
    Y = [cp.Variable((du, du), symmetric=True) for _ in range(T)]
    cons = [S[0] == task.x0.cov, (S[T] == target.cov) if equality else (target.cov - S[T] >> 0)]
    for t in range(T):
        cons.append(cp.bmat([[S[t], U[t].T], [U[t], Y[t]]]) >> 0)
        cons.append(S[t + 1] == A @ S[t] @ A.T + B @ U[t] @ A.T + A @ U[t].T @ B.T + B @ Y[t] @ B.T + noise)
    cp.Problem(cp.Minimize(sum(cp.trace(R @ Y[t]) for t in range(T))), cons).solve(solver=cp.CLARABEL)
    elapsed = time.perf_counter() - start
    K = np.stack([np.linalg.solve(S[t].value, U[t].value.T).T for t in range(T)])
    k = v.value - np.einsum("tux,tx->tu", K, mu.value[:-1])
    slack = max(float(np.max(np.linalg.eigvalsh(Y[t].value - K[t] @ S[t].value @ K[t].T))) for t in range(T))
    return Deterministic(K, k, np.zeros((T, du, du))), slack, elapsed


def row(name: str, task, policy, seconds: float, iterations: str) -> str:
    law = closed_loop(task, policy)
    energy = control_energy(law, policy, np.eye(task.dim_u) * L.R)
    kl = kl_gaussian(law.terminal, task.terminal_distribution)
    return (f"| {name} | {energy.total:,.2f} | {energy.mean.sum():,.2f} | {energy.feedback.sum():,.2f} | "
            f"{energy.injected.sum():,.2f} | {kl:.1e} | {iterations} | {seconds:.3f} |")


def main() -> None:
    print("| controller | E sum u^2 | mean | feedback | injected | KL(x_T || target) | iterations | time [s] |")
    print("|---|---|---|---|---|---|---|---|")
    for label, noise in (("config noise diag(0.1, 0.01)", L.NOISE), ("caption noise diag(0.1, 0.1)", L.CAPTION_NOISE)):
        task = i2c.tasks.make("linear_covariance", noise_cov=noise)
        for equality in (True, False):
            policy, slack, seconds = steering(task, equality)
            print(row(f"SDP, Sigma_T {'=' if equality else '<='} Sigma*, {label} (slack {slack:.1g})", task, policy,
                      seconds, "-"), flush=True)
        for iterations in (15, 60):
            start = time.perf_counter()
            result = i2c.I2C(task).fit(iterations=iterations)
            seconds = time.perf_counter() - start
            print(row(f"i2c, {label}", task, result.policy, seconds, str(iterations)), flush=True)


if __name__ == "__main__":
    main()
