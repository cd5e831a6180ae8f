"""Independent references for the tests, written apart from the library code they check.

Everything here works on plain arrays of one linear Gaussian problem

    x_0 ~ N(m0, P0)
    u_t = K_t x_t + k_t + eps_t,          eps_t ~ N(0, Spi_t)          (control prior)
    x_{t+1} = A_t x_t + B_t u_t + c_t + eta_t,  eta_t ~ N(0, N_t)      (dynamics)
    z*_t = [x_t; u_t] + xi_t,             xi_t ~ N(0, (alpha W_t)^-1)  (stage cost)
    z*_T = x_T + xi_T,                    xi_T ~ N(0, (alpha W_T)^-1)  (terminal cost)

and solves it densely, over the stacked vector v = [x_0, u_0, x_1, u_1, ..., x_T]:
by the joint precision (every factor added as J^T Lambda J), and by the
covariance form (v affine in the independent noises, then one conditioning on
all pseudo-measurements), which also handles deterministic dynamics and gives
the exact log p(z* | alpha).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg


@dataclass
class LinearProblem:
    A: np.ndarray       # [T, dx, dx]
    B: np.ndarray       # [T, dx, du]
    c: np.ndarray       # [T, dx]
    N: np.ndarray       # [T, dx, dx] process noise (may be 0)
    m0: np.ndarray      # [dx]
    P0: np.ndarray      # [dx, dx]
    K: np.ndarray       # [T, du, dx]
    k: np.ndarray       # [T, du]
    Spi: np.ndarray     # [T, du, du]
    z: np.ndarray       # [T, dx+du]
    W: np.ndarray       # [T, dx+du, dx+du] (PSD)
    zT: np.ndarray      # [dx]
    WT: np.ndarray      # [dx, dx]
    alpha: float

    @property
    def T(self) -> int:
        return self.A.shape[0]

    @property
    def dx(self) -> int:
        return self.A.shape[1]

    @property
    def du(self) -> int:
        return self.B.shape[2]

    def index(self, t: int) -> slice:
        """Slice of tau_t (t < T) or x_T (t = T) in v."""
        d = self.dx + self.du
        return slice(t * d, t * d + (d if t < self.T else self.dx))

    @property
    def size(self) -> int:
        return self.T * (self.dx + self.du) + self.dx


class DensePosterior:
    """Marginals read off a dense joint posterior of v."""

    def __init__(self, problem: LinearProblem, mean: np.ndarray, cov: np.ndarray, log_likelihood: float = np.nan):
        self.problem, self.v_mean, self.v_cov, self.log_likelihood = problem, mean, cov, log_likelihood

    def tau(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        s = self.problem.index(t)
        return self.v_mean[s], self.v_cov[s, s]

    @property
    def mean(self) -> np.ndarray:
        return np.stack([self.tau(t)[0] for t in range(self.problem.T)])

    @property
    def cov(self) -> np.ndarray:
        return np.stack([self.tau(t)[1] for t in range(self.problem.T)])

    @property
    def terminal(self) -> tuple[np.ndarray, np.ndarray]:
        return self.tau(self.problem.T)

    def expected_costs(self) -> np.ndarray:
        """E[C_t] for t < T and E[C_T] under the dense marginals: (z - m)^T W (z - m) + tr(W S)."""
        p = self.problem
        costs = []
        for t, (z, W) in enumerate([*zip(p.z, p.W), (p.zT, p.WT)]):
            m, S = self.tau(t)
            costs.append((z - m) @ W @ (z - m) + np.trace(W @ S))
        return np.array(costs)

    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """Conditional p(u_t | x_t) of the dense marginals: K_t = S_ux S_xx^-1, k_t."""
        dx = self.problem.dx
        Ks, ks = [], []
        for t in range(self.problem.T):
            m, S = self.tau(t)
            K = np.linalg.solve(S[:dx, :dx], S[:dx, dx:]).T
            Ks.append(K)
            ks.append(m[dx:] - K @ m[:dx])
        return np.array(Ks), np.array(ks)


def dense_precision(p: LinearProblem) -> DensePosterior:
    """Posterior from the joint precision (needs positive definite process noise)."""
    n, dx, du = p.size, p.dx, p.du
    Lam, eta = np.zeros((n, n)), np.zeros(n)

    def add(rows: list[tuple[slice, np.ndarray]], e: np.ndarray, precision: np.ndarray) -> None:
        """The factor ||sum_i J_i v_i - e||^2_precision, added block by block (J is block-sparse)."""
        for si, Ji in rows:
            eta[si] += Ji.T @ precision @ e
            for sj, Jj in rows:
                Lam[si, sj] += Ji.T @ precision @ Jj

    xs = lambda t: slice(p.index(t).start, p.index(t).start + dx)  # noqa: E731
    us = lambda t: slice(p.index(t).start + dx, p.index(t).start + dx + du)  # noqa: E731
    add([(xs(0), np.eye(dx))], p.m0, np.linalg.inv(p.P0))
    for t in range(p.T):
        add([(us(t), np.eye(du)), (xs(t), -p.K[t])], p.k[t], np.linalg.inv(p.Spi[t]))
        add([(p.index(t), np.eye(dx + du))], p.z[t], p.alpha * p.W[t])
        add([(xs(t + 1), np.eye(dx)), (xs(t), -p.A[t]), (us(t), -p.B[t])], p.c[t], np.linalg.inv(p.N[t]))
    add([(xs(p.T), np.eye(dx))], p.zT, p.alpha * p.WT)
    cov = np.linalg.inv(Lam)
    return DensePosterior(p, cov @ eta, 0.5 * (cov + cov.T))


def dense_covariance(p: LinearProblem) -> DensePosterior:
    """Posterior by conditioning the prior of v on all pseudo-measurements at once.

    v = M w + n with independent noises w = [x_0 - m0, eps_0, eta_0, eps_1, eta_1, ...].
    Positive definite weights measure every component; diagonal semi-definite ones only
    the weighted components (the likelihood is then that of those components).
    """
    T, dx, du = p.T, p.dx, p.du
    nw = dx + T * (du + dx)
    M, offset = np.zeros((p.size, nw)), np.zeros(p.size)
    Sw = np.zeros((nw, nw))
    Sw[:dx, :dx] = p.P0
    x_map, x_off = np.zeros((dx, nw)), p.m0.copy()
    x_map[:, :dx] = np.eye(dx)
    col = dx
    for t in range(T):
        u_map = p.K[t] @ x_map
        u_map[:, col: col + du] += np.eye(du)
        u_off = p.K[t] @ x_off + p.k[t]
        Sw[col: col + du, col: col + du] = p.Spi[t]
        col += du
        s = p.index(t)
        M[s.start: s.start + dx], offset[s.start: s.start + dx] = x_map, x_off
        M[s.start + dx: s.stop], offset[s.start + dx: s.stop] = u_map, u_off
        x_map = p.A[t] @ x_map + p.B[t] @ u_map
        x_map[:, col: col + dx] += np.eye(dx)
        x_off = p.A[t] @ x_off + p.B[t] @ u_off + p.c[t]
        Sw[col: col + dx, col: col + dx] = p.N[t]
        col += dx
    sT = p.index(T)
    M[sT], offset[sT] = x_map, x_off
    prior_cov = M @ Sw @ M.T
    weights = [*p.W, p.WT]
    # each cost block measures its variables: all of them for a positive definite weight, only the
    # weighted components for a diagonal semi-definite one (the likelihood is then theirs)
    rows, noises, values, start = [], [], [], 0
    for W, zb in zip(weights, [*p.z, p.zT]):
        n = W.shape[0]
        if np.all(np.linalg.eigvalsh(W) > 0):
            keep, noise = np.ones(n, bool), np.linalg.inv(p.alpha * W)
        else:
            assert np.allclose(W, np.diag(np.diag(W))), "singular weights must be diagonal here"
            keep = np.diag(W) > 0
            noise = np.diag(1.0 / (p.alpha * np.diag(W)[keep]))
        rows.append(np.eye(p.size)[start: start + n][keep])
        noises.append(noise)
        values.append(zb[keep])
        start += n
    H, R, z = np.vstack(rows), scipy.linalg.block_diag(*noises), np.concatenate(values)
    S = H @ prior_cov @ H.T + R
    G = np.linalg.solve(S, H @ prior_cov).T
    innovation = z - H @ offset
    mean = offset + G @ innovation
    cov = prior_cov - G @ S @ G.T
    sign, logdet = np.linalg.slogdet(S)
    assert sign > 0
    log_lik = -0.5 * (innovation @ np.linalg.solve(S, innovation) + logdet + z.shape[0] * np.log(2 * np.pi))
    return DensePosterior(p, mean, 0.5 * (cov + cov.T), float(log_lik))


def dlqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR from SciPy's DARE solver: (K with u = K x, P)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


def random_spd(rng: np.random.Generator, n: int, scale: float = 1.0, floor: float = 0.1) -> np.ndarray:
    """A random symmetric positive definite matrix with non-zero off-diagonals."""
    G = rng.standard_normal((n, n))
    return scale * (G @ G.T / n + floor * np.eye(n))


def random_problem(rng: np.random.Generator, dx: int, du: int, T: int, noise: float | None,
                   feedback_prior: bool = False, alpha: float = 0.7) -> LinearProblem:
    """A random time-varying linear Gaussian problem; noise=None means deterministic dynamics."""
    d = dx + du
    A = np.stack([np.eye(dx) + 0.3 * rng.standard_normal((dx, dx)) / np.sqrt(dx) for _ in range(T)])
    B = rng.standard_normal((T, dx, du))
    c = 0.1 * rng.standard_normal((T, dx))
    N = np.stack([random_spd(rng, dx, noise) for _ in range(T)]) if noise else np.zeros((T, dx, dx))
    K = 0.2 * rng.standard_normal((T, du, dx)) if feedback_prior else np.zeros((T, du, dx))
    return LinearProblem(
        A=A, B=B, c=c, N=N,
        m0=rng.standard_normal(dx), P0=random_spd(rng, dx, 0.5),
        K=K, k=rng.standard_normal((T, du)), Spi=np.stack([random_spd(rng, du, 2.0) for _ in range(T)]),
        z=rng.standard_normal((T, d)), W=np.stack([random_spd(rng, d) for _ in range(T)]),
        zT=rng.standard_normal(dx), WT=random_spd(rng, dx, 3.0), alpha=alpha,
    )


# --- the paper's 2-D moment-matching example ------------------------------------------------

def paper_example_belief() -> tuple[np.ndarray, np.ndarray]:
    """x ~ N(0, R(pi/4) diag(0.5, 0.05) R(pi/4)^T)."""
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    R = np.array([[c, -s], [s, c]])
    return np.zeros(2), R @ np.diag([0.5, 0.05]) @ R.T


def paper_example_function(x: np.ndarray) -> np.ndarray:
    """g(x) = [sin(1.5 x_2 + 1) + 0.1 x_1, cos(1.5 x_2 + 1) + 0.1 x_1] for a batch [N, 2]."""
    phase = 1.5 * x[:, 1] + 1.0
    return np.stack([np.sin(phase) + 0.1 * x[:, 0], np.cos(phase) + 0.1 * x[:, 0]], axis=1)


def paper_example_exact(m: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact moments of paper_example_function under N(m, P).

    With theta = 1.5 x_2 + 1 ~ N(mu, v): E[exp(i k theta)] = exp(i k mu - k^2 v / 2), which gives
    E[sin], E[cos] and their second moments; covariances with x follow from Stein's lemma,
    Cov(x, f(x_2)) = P[:, 1] E[f'(x_2)].
    """
    a = 1.5
    mu, v = a * m[1] + 1.0, a * a * P[1, 1]
    Es, Ec = np.sin(mu) * np.exp(-v / 2), np.cos(mu) * np.exp(-v / 2)
    E2c = np.cos(2 * mu) * np.exp(-2 * v)
    E2s = np.sin(2 * mu) * np.exp(-2 * v)
    var_s, var_c = 0.5 * (1 - E2c) - Es**2, 0.5 * (1 + E2c) - Ec**2
    cov_sc = 0.5 * E2s - Es * Ec
    cov_x_s, cov_x_c = P[:, 1] * a * Ec, -P[:, 1] * a * Es   # Cov(x, sin), Cov(x, cos)
    mean = np.array([Es + 0.1 * m[0], Ec + 0.1 * m[0]])
    cov = np.array([
        [var_s + 0.2 * cov_x_s[0] + 0.01 * P[0, 0], cov_sc + 0.1 * (cov_x_c[0] + cov_x_s[0]) + 0.01 * P[0, 0]],
        [0.0, var_c + 0.2 * cov_x_c[0] + 0.01 * P[0, 0]],
    ])
    cov[1, 0] = cov[0, 1]
    cross = np.stack([cov_x_s + 0.1 * P[:, 0], cov_x_c + 0.1 * P[:, 0]], axis=1)
    return mean, cov, cross


#: Errors of the backends on the paper's example against paper_example_exact, measured:
#: (Frobenius norm of the mean error, of the covariance error), quoted to 4 digits.
PAPER_EXAMPLE_ERRORS = {
    "linearize": (0.2661, 0.2800),
    "cubature": (2.593e-2, 0.1645),
    "gauss_hermite(3)": (5.411e-4, 1.276e-2),
    "gauss_hermite(4)": (1.517e-5, 1.482e-3),
    "gauss_hermite(5)": (3.394e-7, 1.342e-4),
}


def monte_carlo_moments(g, m: np.ndarray, P: np.ndarray, samples: int, seed: int):
    """Plain (not standardised) Monte Carlo moments, in chunks to bound memory."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(P)
    xs = m + rng.standard_normal((samples, m.shape[0])) @ L.T
    ys = g(xs)
    mean = ys.mean(0)
    dy, dx = ys - mean, xs - xs.mean(0)
    return mean, dy.T @ dy / (samples - 1), dx.T @ dy / (samples - 1)


# --- the unscented transform from the textbook formulas ----------------------------------------

def unscented_textbook(g, m: np.ndarray, P: np.ndarray, alpha: float, beta: float,
                       kappa: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unscented moments (mean, cov, cross) of y = g(x), x ~ N(m, P), as Julier and Uhlmann / Wan and
    van der Merwe write them: one sigma point at a time, the mean with the mean weights W^(m) and both
    covariances with the covariance weights W^(c).

        lambda = alpha^2 (n + kappa) - n,   X_0 = m,   X_{+-i} = m +- (sqrt((n + lambda) P))_i
        W^(m)_0 = lambda / (n + lambda),    W^(c)_0 = W^(m)_0 + (1 - alpha^2 + beta),
        W_i = 1 / (2 (n + lambda)) for the 2n other points (both weights)
    """
    n = m.shape[0]
    lam = alpha**2 * (n + kappa) - n
    root = np.linalg.cholesky((n + lam) * P)          # columns are the sigma-point offsets
    points = [m] + [m + root[:, i] for i in range(n)] + [m - root[:, i] for i in range(n)]
    Wm = [lam / (n + lam)] + [1.0 / (2.0 * (n + lam))] * (2 * n)
    Wc = [lam / (n + lam) + 1.0 - alpha**2 + beta] + [1.0 / (2.0 * (n + lam))] * (2 * n)
    ys = [np.asarray(g(x[None, :]), dtype=float)[0] for x in points]
    mean = sum(wi * y for wi, y in zip(Wm, ys))
    cov = sum(wi * np.outer(y - mean, y - mean) for wi, y in zip(Wc, ys))
    cross = sum(wi * np.outer(x - m, y - mean) for wi, x, y in zip(Wc, points, ys))
    return mean, cov, cross


def quadratic_function(A: np.ndarray, b: np.ndarray, c: np.ndarray):
    """y_k = x^T A_k x + b_k^T x + c_k for a batch [N, n]: A [dy, n, n] symmetric, b [dy, n], c [dy]."""
    def g(x: np.ndarray) -> np.ndarray:
        return np.einsum("ni,kij,nj->nk", x, A, x) + x @ b.T + c
    return g


def quadratic_gaussian_moments(A: np.ndarray, b: np.ndarray, c: np.ndarray, m: np.ndarray,
                               P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact moments of quadratic_function(A, b, c) under x ~ N(m, P).

    With x = m + e, y_k = (m^T A_k m + b_k^T m + c_k) + r_k^T e + e^T A_k e, r_k = 2 A_k m + b_k:
    E[y_k] = m^T A_k m + b_k^T m + c_k + tr(A_k P); the odd moments of e vanish and
    Cov(e^T A_k e, e^T A_l e) = 2 tr(A_k P A_l P) (Isserlis), so
    Cov(y_k, y_l) = r_k^T P r_l + 2 tr(A_k P A_l P) and Cov(x, y_k) = P r_k.
    """
    r = 2.0 * np.einsum("kij,j->ki", A, m) + b
    mean = np.einsum("i,kij,j->k", m, A, m) + b @ m + c + np.einsum("kij,ji->k", A, P)
    AP = A @ P
    cov = r @ P @ r.T + 2.0 * np.einsum("kij,lji->kl", AP, AP)
    return mean, cov, P @ r.T


def unscented_quadratic_cov(A: np.ndarray, b: np.ndarray, m: np.ndarray, P: np.ndarray, alpha: float,
                            beta: float, kappa: float) -> np.ndarray:
    """The covariance the unscented transform gives for quadratic_function(A, b, c), in closed form.

    In whitened coordinates e = L xi (P = L L^T), y_k = const + g_k^T xi + xi^T D_k xi with
    g_k = L^T r_k, D_k = L^T A_k L. The sigma points xi = 0, +-s e_i (s^2 = n + lambda) give
    y - mu = -tr D at the centre and +-s g_i + s^2 D_ii - tr D at +-s e_i; summing with the
    covariance weights, the coefficients of tr D_k tr D_l add up to beta - alpha^2 and

        Cov_UT(y_k, y_l) = g_k^T g_l + s^2 sum_i D_k,ii D_l,ii + (beta - alpha^2) tr D_k tr D_l

    against the exact g_k^T g_l + 2 tr(D_k D_l). For n = 1, kappa = 0, beta = 2 they agree.
    """
    n = m.shape[0]
    s2 = alpha**2 * (n + kappa)                       # n + lambda
    L = np.linalg.cholesky(P)
    g = (2.0 * np.einsum("kij,j->ki", A, m) + b) @ L   # rows g_k^T = r_k^T L
    D = np.einsum("ia,kij,jb->kab", L, A, L)
    diag, trace = np.einsum("kii->ki", D), np.einsum("kii->k", D)
    return g @ g.T + s2 * diag @ diag.T + (beta - alpha**2) * np.outer(trace, trace)


# --- risk-sensitive LQR in homogeneous information form ------------------------------------------

def gaussian_log_expectation(S: np.ndarray, Sigma: np.ndarray, alpha: float) -> np.ndarray:
    """The risk-sensitive value of a quadratic under additive Gaussian noise, as a quadratic again.

    V(x) = [x; 1]^T S [x; 1] with S [n+1, n+1] = [[P, -p], [-p^T, s]]; eta ~ N(0, Sigma), Sigma
    positive definite. Returns S~ with [mu; 1]^T S~ [mu; 1] = -(2 / alpha) log E[exp(-alpha V(mu + eta) / 2)].

    Writing the integrand in eta, exp(-1/2 eta^T (Sigma^-1 + alpha P) eta - alpha eta^T (P mu - p))
    times exp(-alpha V(mu) / 2) / sqrt(det(2 pi Sigma)), the Gaussian integral in information form is
    det(I + alpha Sigma P)^-1/2 exp(alpha^2 / 2 (P mu - p)^T Lambda^-1 (P mu - p)), Lambda = Sigma^-1 + alpha P:

        V~(mu) = V(mu) - alpha (P mu - p)^T Lambda^-1 (P mu - p) + log det(I + alpha Sigma P) / alpha
    """
    n = Sigma.shape[0]
    P = S[:n, :n]
    Lam = np.linalg.inv(Sigma) + alpha * P
    R = np.hstack([P, S[:n, n:]])                     # P mu - p = R [mu; 1]
    out = S - alpha * R.T @ np.linalg.solve(Lam, R)
    out[n, n] += np.linalg.slogdet(np.eye(n) + alpha * Sigma @ P)[1] / alpha
    return 0.5 * (out + out.T)


def risk_sensitive_lqr_homogeneous(F: np.ndarray, c: np.ndarray, W: np.ndarray, w: np.ndarray,
                                   W_T: np.ndarray, w_T: np.ndarray, alpha: float,
                                   Sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gains and values of the risk-sensitive affine LQR by backups of homogeneous quadratic forms.

    Stage cost tau^T W tau - 2 w^T tau = [tau; 1]^T C [tau; 1], dynamics [x'; 1] = G [tau; 1] with
    G = [[F, c], [0, 1]], value [x; 1]^T S_t [x; 1]. Each step: S~ = gaussian_log_expectation(S_{t+1}),
    H = C + G^T S~ G over (x, u, 1); the minimising u = -H_uu^-1 (H_ux x + H_u1); S_t is the Schur
    complement of H_uu. Returns K [T, du, dx], k [T, du], P [T+1, dx, dx], p [T+1, dx] (P = S_xx, p = -S_x1).
    """
    T, dx, d = F.shape
    S = np.zeros((dx + 1, dx + 1))
    S[:dx, :dx], S[:dx, dx], S[dx, :dx] = W_T, -w_T, -w_T
    Ks, ks, Ss = [], [], [S]
    x_and_one = np.r_[np.arange(dx), d]               # indices of (x, 1) in (x, u, 1)
    for t in range(T - 1, -1, -1):
        C = np.zeros((d + 1, d + 1))
        C[:d, :d], C[:d, d], C[d, :d] = W[t], -w[t], -w[t]
        G = np.zeros((dx + 1, d + 1))
        G[:dx, :d], G[:dx, d], G[dx, d] = F[t], c[t], 1.0
        H = C + G.T @ gaussian_log_expectation(S, Sigma[t], alpha) @ G
        Huu = H[dx:d, dx:d]
        Hu_rest = H[dx:d][:, x_and_one]                # [du, dx+1]: (H_ux, H_u1)
        gain = -np.linalg.solve(Huu, Hu_rest)          # u = gain [x; 1]
        S = H[np.ix_(x_and_one, x_and_one)] + Hu_rest.T @ gain
        S = 0.5 * (S + S.T)
        Ks.append(gain[:, :dx])
        ks.append(gain[:, dx])
        Ss.append(S)
    Ss = Ss[::-1]
    return (np.array(Ks[::-1]), np.array(ks[::-1]), np.array([S[:dx, :dx] for S in Ss]),
            np.array([-S[:dx, dx] for S in Ss]))
