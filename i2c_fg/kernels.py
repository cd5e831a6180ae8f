"""Compiled (numba) kernels of the E-step: the small dense algebra of one time step, and whole sweeps.

Every kernel is one step of :mod:`i2c_fg.estep` (the maths is written there) on float64 C-contiguous
arrays. The compiled sweep (:func:`run_forward_sweep`: B graphs of one task side by side, f and h called
once per step on all their points) composes them with the model functions: numba ones
(the built-in tasks') called directly, a user's numpy ones called back through :func:`python_functions`;
the Python-stepped sweep of :mod:`i2c_fg.estep` (graphs of other shapes) calls the same kernels step by
step, so a step has one implementation. The step kernels write into work space (``*_into``; the
allocating names are wrappers): the sweeps allocate nothing per step but the model functions' outputs.
Failures are reported by an ``info`` code (0: fine; k > 0: the k-th leading minor of a factorisation
failed), never by an exception, so the caller names the step and the time step. The Gauss-Newton
baselines' Riccati sweep, box QP and line-search rollouts are here too.

Sizes are small (d = dx + du <= ~12), so products, Cholesky, triangular solves and the Householder QR
are written as loops: numba sends ``@`` to BLAS, whose dispatch alone costs about a microsecond.

Model functions passed to the compiled sweeps have the signatures :data:`STAGE_SIGNATURE`
f(x [N, dx], u [N, du]) -> [N, dy] and :data:`STATE_SIGNATURE` h(x [N, dx]) -> [N, dy] (numba
first-class functions, held as :class:`CompiledFunction`: one compiled sweep serves every model, and
it is cached on disk). The compiled entry points take each function's address as an int64 and rebuild
the function value inside (:func:`_function_at`), since numba unboxes a function object through two calls
back into Python.
"""

from __future__ import annotations

import contextlib
import functools
import math
import signal
import threading

import numba as nb
import numpy as np
from numba import types
from numba.core import cgutils
from numba.core.registry import CPUDispatcher as Dispatcher
from numba.core.types.function_type import WrapperAddressProtocol
from numba.experimental.function_type import _get_wrapper_address
from numba.extending import intrinsic, typeof_impl

from ._callbacks import ShapeError  # noqa: F401  (raised by the Python model functions' calls)
from ._callbacks import current as _python
from ._callbacks import stage as _stage
from ._callbacks import state as _state

#: Compiled model functions of (x, u): dynamics f(x, u) and stage features h(x, u).
STAGE_SIGNATURE = types.float64[:, ::1](types.float64[:, ::1], types.float64[:, ::1])
#: Compiled model functions of x alone: terminal features h_T(x).
STATE_SIGNATURE = types.float64[:, ::1](types.float64[:, ::1])

#: Cholesky pivots at or below this fraction of the largest diagonal entry make a dynamics noise
#: square root fall back to the eigen-root (the rank tolerance of :func:`i2c_fg.gaussian.psd_root`).
RANK_TOL = 1e-10

_jit = nb.njit(cache=True, nogil=True)
#: The sweep's small per-step kernels, inlined into it by numba (no call and no argument passing per use:
#: measured 1-5 % of an EM iteration; the cold compile unchanged).
_jit_inline = nb.njit(cache=True, nogil=True, inline="always")


def _inputs(dtype=types.float64):
    """The read-only C-contiguous array types of 1 - 4 dimensions: the explicit signatures' inputs, which take
    writeable arrays too (:func:`readable`)."""
    return tuple(types.Array(dtype, n, "C", readonly=True) for n in (1, 2, 3, 4))


#: At or above this many points, a step's products over the points go to BLAS (numba's np.dot) instead of
#: loops: a loop over a point's few entries runs at a fraction of BLAS's flop rate (measured at 16,384
#: points, d = 7: the moments 1.7 -> 0.9 ms, the points 0.48 -> 0.27 ms), while a BLAS call's dispatch
#: (~1 us) is more than the whole loop at the cubature's 2d points.
BLAS_POINTS = 512


def contiguous(*arrays):
    """float64, C-contiguous and writeable: the kernels' one array type (every other layout would be
    another compiled specialisation)."""
    out = []
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=np.float64)
        out.append(a if a.flags.writeable else a.copy())
    return tuple(out)


def readable(*arrays):
    """float64 and C-contiguous, read-only ones kept as they are (no copy): the inputs of the kernels whose
    signatures take read-only arrays (:func:`run_forward_sweep`, :func:`expected_costs`,
    :func:`affine_rollouts`), which accept writeable ones too. The library freezes
    its policies', factors' and rules' arrays; :func:`contiguous` copies those on every call."""
    return tuple(np.ascontiguousarray(a, dtype=np.float64) for a in arrays)


# --- dense building blocks ------------------------------------------------------------------------
#
# numba sends ``@`` to BLAS, whose dispatch costs about a microsecond a call; at these sizes a loop is
# ten to a hundred times faster, so every product below is one of these.

@intrinsic
def _unmanaged(typingctx, array):
    """The same array without its memory manager (meminfo and parent null): it and its views are not
    reference counted and do not keep the memory alive, so only take it of a function's argument (which
    the caller holds until the call returns) and never let it out of that call: numba frees a local array
    at its last use, which may be the call that makes the alias. The alias is typed writeable, so that a
    read-only input reaches the kernels as the one array type they are compiled for (they never write
    their inputs)."""
    def codegen(context, builder, signature, args):
        source = context.make_array(signature.args[0])(context, builder, args[0])
        alias = context.make_array(signature.return_type)(context, builder)
        for field in ("nitems", "itemsize", "data", "shape", "strides"):
            setattr(alias, field, getattr(source, field))
        alias.meminfo = cgutils.get_null_value(alias.meminfo.type)
        alias.parent = cgutils.get_null_value(alias.parent.type)
        return alias._getvalue()
    return array.copy(readonly=False)(array), codegen


@intrinsic
def _hold(typingctx, arrays):
    """Keeps a tuple of arrays alive to this point and does nothing else: after it, in a function's last
    lines, a local array may lend an unmanaged alias (:func:`_unmanaged`) to the code before it (numba
    frees a local at its last use)."""
    def codegen(context, builder, signature, args):
        return context.get_dummy_value()
    return types.none(arrays), codegen


def _function_at(signature):
    """An intrinsic making the numba first-class function of ``signature`` whose compiled (C calling
    convention) wrapper is at an int64 address: what numba's own unboxing of a :class:`CompiledFunction`
    argument builds, without its two calls back into Python per argument (~3.3 us each, measured). Only for
    addresses of CompiledFunction objects the caller holds until the call returns."""
    function_type = types.FunctionType(signature)

    @intrinsic
    def at(typingctx, address):
        def codegen(context, builder, sig, args):
            value = cgutils.create_struct_proxy(function_type)(context, builder)
            value.c_addr = builder.inttoptr(args[0], cgutils.voidptr_t)
            value.py_addr = cgutils.get_null_value(cgutils.voidptr_t)
            value.jit_addr = cgutils.get_null_value(cgutils.voidptr_t)
            return value._getvalue()
        return function_type(types.int64), codegen
    return at


_stage_at, _state_at = _function_at(STAGE_SIGNATURE), _function_at(STATE_SIGNATURE)


def _address(fn, signature) -> int:
    """The address of a CompiledFunction of ``signature`` (STAGE_SIGNATURE or STATE_SIGNATURE), checked here:
    a call through another signature would read garbage, and the compiled code cannot check it."""
    if not (isinstance(fn, CompiledFunction) and fn._signature is signature):
        what = "f(x, u) (as_stage_function)" if signature is STAGE_SIGNATURE else "h(x) (as_state_function)"
        raise TypeError(f"expected a compiled {what}, got {fn!r}")
    return fn._address


@_jit
def mm(A, B):
    """A [n, k] B [k, m]."""
    n, kk = A.shape
    m = B.shape[1]
    X = np.zeros((n, m))
    for i in range(n):
        for k in range(kk):
            a = A[i, k]
            for j in range(m):
                X[i, j] += a * B[k, j]
    return X


@_jit
def mmt(A, B):
    """A [n, k] B^T for B [m, k] (:func:`times_transpose_into`)."""
    X = np.empty((A.shape[0], B.shape[0]))
    times_transpose_into(A, 0, B, X)
    return X


@_jit
def mtm(A, B):
    """A^T B for A [k, n], B [k, m]."""
    kk, n = A.shape
    m = B.shape[1]
    X = np.zeros((n, m))
    for k in range(kk):
        for i in range(n):
            a = A[k, i]
            for j in range(m):
                X[i, j] += a * B[k, j]
    return X


@_jit
def mv(A, x):
    """A [n, k] x [k]."""
    n, kk = A.shape
    y = np.empty(n)
    for i in range(n):
        s = 0.0
        for k in range(kk):
            s += A[i, k] * x[k]
        y[i] = s
    return y


@_jit
def mtv(A, x):
    """A^T x for A [k, n]."""
    kk, n = A.shape
    y = np.zeros(n)
    for k in range(kk):
        a = x[k]
        for i in range(n):
            y[i] += A[k, i] * a
    return y


@_jit
def dot(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@_jit
def cholesky(A):
    """Lower Cholesky factor of a symmetric A [n, n] (its lower triangle is read): (L, info)."""
    L = np.zeros(A.shape)
    return L, cholesky_into(A, L, 0)


@_jit
def cholesky_into(A, L, known):
    """L L^T = A into L (lower; its strict upper triangle zeroed), reading A's lower triangle (A may be L):
    info (0, or the failing leading minor). ``known``: L's leading [known, known] block already holds the
    factor of A's (the predicted state's factor, reused for the belief over [x; u])."""
    n = A.shape[0]
    for j in range(known):  # the rows below the known block: L21 = A21 L11^-T
        inv = 1.0 / L[j, j]
        for i in range(known, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s * inv
    for j in range(known, n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # also catches NaN
            return j + 1
        d = math.sqrt(s)
        L[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s * inv
    for i in range(n):
        for j in range(i + 1, n):
            L[i, j] = 0.0
    return 0


@_jit
def solve_lower(L, B):
    """L^-1 B for lower-triangular L [n, n], B [n, m]."""
    n, m = B.shape
    X = np.empty((n, m))
    for c in range(m):
        for i in range(n):
            s = B[i, c]
            for k in range(i):
                s -= L[i, k] * X[k, c]
            X[i, c] = s / L[i, i]
    return X


@_jit
def cho_solve(L, B):
    """S^-1 B from the lower Cholesky factor L of S (L^-T L^-1 B, L^T read off L)."""
    X = solve_lower(L, B)
    n, m = X.shape
    for c in range(m):
        for i in range(n - 1, -1, -1):
            s = X[i, c]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, c]
            X[i, c] = s / L[i, i]
    return X


@_jit
def qr_r(M, lead=0, top=0):
    """The upper-triangular factor R [ncol, ncol] of M [nrow, ncol], nrow >= ncol, by Householder reflections
    (R = Q^T M; the signs of R's rows are whatever the reflections give). When the first ``lead`` columns
    of M are zero below row ``top``, their reflections skip those rows (exact: they only ever meet zeros)."""
    A = M.copy()
    qr_into(A, A.shape[0], lead, top)
    nrow, ncol = A.shape
    R = np.zeros((ncol, ncol))
    for i in range(min(nrow, ncol)):
        for c in range(i, ncol):
            R[i, c] = A[i, c]
    return R


@_jit
def qr_into(A, nrow, lead, top):
    """:func:`qr_r` in place on A's first ``nrow`` rows: R = A[:ncol] upper triangle (below it, zeros)."""
    ncol = A.shape[1]
    for j in range(min(nrow, ncol)):
        last = top if j < lead else nrow
        norm = 0.0
        for i in range(j, last):
            norm += A[i, j] * A[i, j]
        norm = math.sqrt(norm)
        if norm == 0.0:
            continue
        alpha = -norm if A[j, j] >= 0.0 else norm
        v0 = A[j, j] - alpha
        # v = [v0, A[j+1:, j]], H = I - 2 v v^T / (v^T v); v^T v = 2 norm (norm + |A_jj|) = -2 alpha v0
        vv = -2.0 * alpha * v0
        if vv == 0.0:
            continue
        for c in range(j + 1, ncol):
            s = v0 * A[j, c]
            for i in range(j + 1, last):
                s += A[i, j] * A[i, c]
            s *= 2.0 / vv
            A[j, c] -= s * v0
            for i in range(j + 1, last):
                A[i, c] -= s * A[i, j]
        A[j, j] = alpha
        for i in range(j + 1, last):
            A[i, j] = 0.0


@_jit
def symmetric_definite(S, tol):
    """One pass over a stack of square matrices S [N, n, n]: (scale, asymmetry, definite) with scale =
    max(1, max |S|), asymmetry = max |S - S^T| and definite: the asymmetry is at most tol x scale and every
    Cholesky factorisation (of the lower triangles) succeeds."""
    N, n = S.shape[0], S.shape[1]
    scale, asym = 1.0, 0.0
    for t in range(N):
        for i in range(n):
            for j in range(n):
                scale = max(scale, abs(S[t, i, j]))
                asym = max(asym, abs(S[t, i, j] - S[t, j, i]))
    if asym > tol * scale:
        return scale, asym, False
    held = np.zeros((n, n))
    S, L = _unmanaged(S), _unmanaged(held)  # no reference counts per step (held to the end by _hold)
    for t in range(N):
        if cholesky_into(S[t], L, 0) != 0:
            return scale, asym, False
    _hold((held,))
    return scale, asym, True


@_jit
def all_valid(a, b, S, tol):
    """True when every entry of the vectors a and b and of the stack S [N, n, n] is finite and S passes
    :func:`symmetric_definite`: the public constructors' checks of a policy (a = K, b = k flattened) or a
    Gaussian in one compiled pass, for results the library made itself (on False the constructor runs and
    names what is wrong)."""
    for v in a:
        if not math.isfinite(v):
            return False
    for v in b:
        if not math.isfinite(v):
            return False
    for v in S.ravel():
        if not math.isfinite(v):
            return False
    return symmetric_definite(S, tol)[2]


@_jit
def whitening_stack(S):
    """W_t = chol(S_t)^-1 (lower triangular) for a stack of symmetric matrices [T, n, n]: (W, info), info =
    1 + the first step whose S_t is not positive definite (0: none)."""
    T, n = S.shape[0], S.shape[1]
    W = np.zeros((T, n, n))
    held = np.zeros((n, n))
    S, L, W_t = _unmanaged(S), _unmanaged(held), _unmanaged(W)  # no reference counts per step
    for t in range(T):
        if cholesky_into(S[t], L, 0) != 0:
            return W, t + 1
        _lower_inverse(L, W_t[t])
    _hold((held,))
    return W, 0


@_jit
def noise_root_into(S, L):
    """A square root L L^T = S of a PSD noise covariance [n, n] into L: Cholesky when every pivot is above
    RANK_TOL x the largest diagonal entry, else the eigen-root with the directions at or below RANK_TOL
    x the largest eigenvalue zeroed (zero for a zero S)."""
    n = S.shape[0]
    info = cholesky_into(S, L, 0)
    top = 0.0
    for i in range(n):
        top = max(top, S[i, i])
    if info == 0:
        small = L[0, 0] ** 2
        for i in range(n):
            small = min(small, L[i, i] ** 2)
        if small > RANK_TOL * top:
            return
    L[:] = 0.0
    if top <= 0.0:
        return
    lam, V = np.linalg.eigh(0.5 * (S + S.T))
    cut = RANK_TOL * lam[n - 1]
    for j in range(n):
        if lam[j] > cut:
            s = math.sqrt(lam[j])
            for i in range(n):
                L[i, j] = V[i, j] * s


@_jit
def symmetrize(M):
    """(M + M^T) / 2 in place (every caller passes a temporary), returned."""
    n = M.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            a = 0.5 * (M[i, j] + M[j, i])
            M[i, j] = a
            M[j, i] = a
    return M


# --- the forward steps ----------------------------------------------------------------------------

@_jit
def condition_on_prior(m, P, K, k, Sigma):
    """tau = [x; u] from x ~ N(m, P), u = K x + k + N(0, Sigma): (mu [d], C [d, d])."""
    d = m.shape[0] + k.shape[0]
    mu, C = np.empty(d), np.empty((d, d))
    condition_on_prior_into(m, P, K, k, Sigma, mu, C)
    return mu, C


@_jit_inline
def condition_on_prior_into(m, P, K, k, Sigma, mu, C):
    """:func:`condition_on_prior` into mu [d], C [d, d]."""
    dx, du = m.shape[0], k.shape[0]
    for a in range(dx):
        mu[a] = m[a]
        for b in range(dx):
            C[a, b] = P[a, b]
    for i in range(du):
        s = k[i]
        for j in range(dx):
            s += K[i, j] * m[j]
        mu[dx + i] = s
        for j in range(dx):  # (K P)_ij
            s = 0.0
            for l in range(dx):
                s += K[i, l] * P[l, j]
            C[dx + i, j] = s
            C[j, dx + i] = s
    for i in range(du):
        for j in range(i + 1):  # K P K^T + Sigma, symmetric
            s = 0.5 * (Sigma[i, j] + Sigma[j, i])
            for l in range(dx):
                s += C[dx + i, l] * K[j, l]
            C[dx + i, dx + j] = s
            C[dx + j, dx + i] = s


@_jit
def expert_gaussian(m, K, k, S_cl, mu_u, S_ol, state_mean, whiten):
    """The expert mixture's Gaussian at x's forward mean m (:meth:`i2c_fg.policy.ExpertPolicy.gaussian_at`):
    p = exp(-|whiten (m - state_mean)|^2 / 2), (p K, p k + (1-p) mu_u, p S_cl + (1-p) S_ol + p (1-p) delta delta^T)."""
    du, dx = K.shape
    Ko, ko, So = np.empty((du, dx)), np.empty(du), np.empty((du, du))
    expert_gaussian_into(m, K, k, S_cl, mu_u, S_ol, state_mean, whiten, Ko, ko, So, np.empty(du))
    return Ko, ko, So


@_jit_inline
def expert_gaussian_into(m, K, k, S_cl, mu_u, S_ol, state_mean, whiten, Ko, ko, So, delta):
    """:func:`expert_gaussian` into Ko [du, dx], ko [du], So [du, du] (delta [du]: work space), allocating
    nothing (it runs at every step of the forward sweep)."""
    du, dx = K.shape
    q = 0.0
    for i in range(dx):  # |whiten (m - state_mean)|^2
        s = 0.0
        for j in range(dx):
            s += whiten[i, j] * (m[j] - state_mean[j])
        q += s * s
    p = math.exp(-0.5 * q)
    for i in range(du):
        s = k[i] - mu_u[i]
        for j in range(dx):
            s += K[i, j] * m[j]
            Ko[i, j] = p * K[i, j]
        delta[i] = s
        ko[i] = p * k[i] + (1.0 - p) * mu_u[i]
    for i in range(du):
        for j in range(du):
            So[i, j] = p * S_cl[i, j] + (1.0 - p) * S_ol[i, j] + p * (1.0 - p) * delta[i] * delta[j]


@_jit
def points_from_root(m, L, xi):
    """m + L xi_i for unit points xi [n, d]: [n, d]."""
    X = np.empty(xi.shape)
    points_into(m, L, xi, X, False)
    return X


@_jit
def points_into(m, L, xi, X, lower):
    """m + L xi_i into X [n, d]; ``lower``: L is lower triangular (column b has rows >= b only). The unit
    points' zero coordinates are skipped: a cubature or unscented point has one, so it costs O(d)."""
    n, d = xi.shape
    if n >= BLAS_POINTS:
        LX = np.dot(xi, np.ascontiguousarray(L.T))
        for i in range(n):
            for a in range(d):
                X[i, a] = m[a] + LX[i, a]
        return
    for i in range(n):
        for a in range(d):
            X[i, a] = m[a]
        for b in range(d):
            x = xi[i, b]
            if x != 0.0:
                for a in range(b if lower else 0, d):
                    X[i, a] += L[a, b] * x


@_jit
def times_transpose_into(Z, first, E, Y):
    """Y = Z_n E^T for the n = Y.shape[0] rows of Z [N, k] from row ``first`` on and E [r, k] into Y [n, r]
    (the cost rows of the features).

    A sparse E (at most half its entries nonzero: the whitener of a diagonal weight has one per row) is
    applied entry by entry, each of Y's columns a sum over E's nonzeros in the order of the dense product
    (the zero terms left out change no sum: bit for bit the dense result) when Z's rows are finite; with a
    non-finite entry the dense product runs, so that it spreads as it would (inf x 0 = NaN). From
    BLAS_POINTS points on, the product is BLAS's (its own order of summation). Y is C-contiguous
    (:func:`weighted_moments_into`)."""
    n, r = Y.shape
    k = Z.shape[1]
    if n >= BLAS_POINTS:  # as fast as the sparse product would be there (measured at 16,384 points)
        np.dot(Z[first:first + n], np.ascontiguousarray(E.T), Y)
        return
    nonzero = 0
    for p in range(r):
        for q in range(k):
            nonzero += E[p, q] != 0.0
    if 2 * nonzero <= r * k:
        finite = True
        for i in range(n):
            for q in range(k):
                finite &= abs(Z[first + i, q]) < math.inf
        if finite:  # column by column: independent products along the points, where the dense sums are serial
            for i in range(n):
                for p in range(r):
                    Y[i, p] = 0.0
            for p in range(r):
                for q in range(k):
                    e = E[p, q]
                    if e != 0.0:
                        for i in range(n):
                            Y[i, p] += Z[first + i, q] * e
            return
    for i in range(n):
        for p in range(r):
            acc = 0.0
            for q in range(Z.shape[1]):
                acc += Z[first + i, q] * E[p, q]
            Y[i, p] = acc


@_jit
def weighted_moments(R, xi, Y, w_m, w_c):
    """Moments of y from the images Y [n, dy] of the points x_i = m + R xi_i (R [d, d] any square root of the
    covariance, xi [n, d] the unit points), streamed point by point: mu = sum w_m y_i, S = sum w_c (y_i -
    mu)(y_i - mu)^T, C = sum w_c (x_i - m)(y_i - mu)^T = R G (:func:`weighted_moments_into`).
    Returns (mu, S, C, finite): finite is False when Y has a non-finite entry."""
    d, dy = xi.shape[1], Y.shape[1]
    mu, S, G = np.empty(dy), np.empty((dy, dy)), np.empty((d, dy))
    finite = weighted_moments_into(xi, Y, 0, w_m, w_c, mu, S, G, np.empty(dy))
    C = np.empty((d, dy))
    root_times_into(R, G, C, False)
    return mu, S, C, finite


@_jit
def weighted_moments_into(xi, Y, first, w_m, w_c, mu, S, G, e):
    """mu [dy], S [dy, dy] and G = sum w_c xi_i (y_i - mu)^T [d, dy] from the unit points xi [n, d] and
    the images Y of their points (its n rows from row ``first`` on; e [dy]: work space): finite. G is the
    cross-covariance in the root's coordinates, Cov(x, y) = R G for the points m + R xi_i whatever the root
    R; the unit points' zero coordinates are skipped (O(n dy) for cubature, not O(n d dy)). A non-finite
    y_i makes mu non-finite whatever its weight (inf x 0 = NaN): finite is mu's (False also when the mean
    overflows); from BLAS_POINTS on (BLAS's products) it is the residuals'. The outputs are C-contiguous
    (as every kernel's arrays: numba's np.dot into a strided output does not compile)."""
    n, d = xi.shape
    dy = Y.shape[1]
    if n >= BLAS_POINTS:
        Yn = Y[first:first + n]
        mu[:] = np.dot(w_m, Yn)
        Yc, Wy = np.empty((n, dy)), np.empty((n, dy))
        finite = True  # checked here, not from BLAS's mean: a BLAS may skip a point of weight zero
        for i in range(n):  # one pass: the residuals and the weighted ones
            w = w_c[i]
            for a in range(dy):
                res = Yn[i, a] - mu[a]
                finite &= abs(res) < math.inf
                Yc[i, a] = res
                Wy[i, a] = res * w
        np.dot(Wy.T, Yc, S)  # BLAS takes the transposes as they are (a copy of each cost ~40 % more)
        for a in range(dy):
            for b in range(a):
                S[a, b] = S[b, a] = 0.5 * (S[a, b] + S[b, a])
        np.dot(xi.T, Wy, G)
        return finite
    mu[:] = 0.0
    S[:] = 0.0
    G[:] = 0.0
    for i in range(n):
        for a in range(dy):
            mu[a] += w_m[i] * Y[first + i, a]
    for i in range(n):
        w = w_c[i]
        for a in range(dy):
            e[a] = Y[first + i, a] - mu[a]
        for a in range(dy):  # whole rows (a loop of fixed length vectorises; the triangle would not)
            we = w * e[a]
            for b in range(dy):
                S[a, b] += we * e[b]
        for a in range(d):
            x = xi[i, a]
            if x != 0.0:
                wx = w * x
                for b in range(dy):
                    G[a, b] += wx * e[b]
    for a in range(dy):  # the upper triangle's sums, as the triangle alone would give them
        for b in range(a):
            S[a, b] = S[b, a]
    return _finite(mu)


@_jit_inline
def _finite(v):
    """Every entry of the vector v is finite."""
    finite = True
    for a in range(v.shape[0]):
        finite &= abs(v[a]) < math.inf
    return finite


@_jit_inline
def root_times_into(R, G, C, lower):
    """C = R G (R [d, d]; ``lower``: R is lower triangular): the cross-covariance from root coordinates."""
    d, dy = G.shape
    for a in range(d):
        for p in range(dy):
            s = 0.0
            for b in range(a + 1 if lower else d):
                s += R[a, b] * G[b, p]
            C[a, p] = s


@_jit
def affine_moments(H, b, Omega, mu, C):
    """Exact moments of y = H v + b + N(0, Omega) under N(mu, C): (mu_y, S_y, C_vy)."""
    dy, d = H.shape
    mu_y, S_y, C_vy = np.empty(dy), np.empty((dy, dy)), np.empty((d, dy))
    affine_moments_into(H, b, Omega, mu, C, mu_y, S_y, C_vy)
    return mu_y, S_y, C_vy


@_jit
def affine_moments_into(H, b, Omega, mu, C, mu_y, S_y, C_vy):
    """:func:`affine_moments` into mu_y [dy], S_y [dy, dy], C_vy [d, dy]."""
    dy, d = H.shape
    for a in range(d):  # C H^T
        for p in range(dy):
            s = 0.0
            for l in range(d):
                s += C[a, l] * H[p, l]
            C_vy[a, p] = s
    for p in range(dy):
        s = b[p]
        for l in range(d):
            s += H[p, l] * mu[l]
        mu_y[p] = s
        for q in range(p + 1):  # H C H^T + Omega, symmetric
            s = 0.5 * (Omega[p, q] + Omega[q, p])
            for l in range(d):
                s += H[p, l] * C_vy[l, q]
            S_y[p, q] = s
            S_y[q, p] = s


@_jit
def condition_on_measurement(mu, C, mu_y, S_y, C_vy, target, R):
    """Kalman update on target = g(v) + N(0, R): (mu', C', innovation v, chol(S_y + R), info)."""
    dy, d = S_y.shape[0], mu.shape[0]
    mu, C = mu.copy(), C.copy()
    L = np.zeros((dy, dy))
    info, _ = condition_on_measurement_into(mu, C, mu_y, S_y, C_vy, target, R, L, np.empty(dy), np.empty((dy, d)))
    return mu, C, target - mu_y, L, info


@_jit
def condition_on_measurement_into(mu, C, mu_y, S_y, C_vy, target, R, L, w, W):
    """:func:`condition_on_measurement` in place on (mu, C), in whitened form: L = chol(S_y + R),
    W = L^-1 C_vy^T, w = L^-1 v for the innovation v = target - mu_y; mu += W^T w, C -= W^T W. L [dy, dy]
    (the factor), w [dy] and W [dy, d]: outputs and work space. Returns (info, log N(v; 0, S_y + R)); on
    info != 0, mu and C are untouched."""
    dy, d = S_y.shape[0], mu.shape[0]
    for i in range(dy):
        w[i] = target[i] - mu_y[i]
        for j in range(i + 1):
            L[i, j] = S_y[i, j] + 0.5 * (R[i, j] + R[j, i])
    info = cholesky_into(L, L, 0)
    if info != 0:
        return info, 0.0
    logdet = 0.0
    for i in range(dy):  # forward substitution a row of W at a time (row operations vectorise)
        inv = 1.0 / L[i, i]
        logdet += math.log(L[i, i])
        for c in range(d):
            W[i, c] = C_vy[c, i]
        for k in range(i):
            l = L[i, k]
            for c in range(d):
                W[i, c] -= l * W[k, c]
        for c in range(d):
            W[i, c] = W[i, c] * inv
        s = w[i]
        for k in range(i):
            s -= L[i, k] * w[k]
        w[i] = s * inv
    quad = 0.0
    for i in range(dy):
        quad += w[i] * w[i]
    for a in range(d):
        s = 0.0
        for i in range(dy):
            s += W[i, a] * w[i]
        mu[a] += s
    for a in range(d):  # C's lower triangle, both halves after it (C -= W^T W by rank-one row updates)
        for b in range(a):
            C[b, a] = C[a, b]
    for i in range(dy):
        for a in range(d):
            wa = W[i, a]
            for b in range(d):
                C[a, b] -= wa * W[i, b]
    return 0, -0.5 * (quad + 2.0 * logdet + dy * math.log(2.0 * math.pi))


@_jit
def state_cross(C, P_x, C_xy):
    """Cov(tau, y) = C_tau,x P_x^-1 C_x,y for a measurement of x while the belief is over tau: (cross, info)."""
    dx = P_x.shape[0]
    L, info = cholesky(P_x)
    if info != 0:
        return np.zeros((C.shape[0], C_xy.shape[1])), info
    return mm(C[:, :dx], cho_solve(L, C_xy)), 0


@_jit
def predict(mu_y, S_y, C_vy, Q):
    """x' = g(tau) + N(0, Q): (m', P', Cov(x', tau), info of chol(P'))."""
    d, dx = C_vy.shape
    m, P, cross, L = np.empty(dx), np.empty((dx, dx)), np.empty((dx, d)), np.empty((dx, dx))
    info = predict_into(mu_y, S_y, C_vy, Q, m, P, cross, L)
    return m, P, cross, info


@_jit_inline
def predict_into(mu_y, S_y, C_vy, Q, m, P, cross, L):
    """:func:`predict` into m [dx], P [dx, dx], cross [dx, d] and P's Cholesky factor L [dx, dx]: info."""
    d, dx = C_vy.shape
    for a in range(dx):
        m[a] = mu_y[a]
        for c in range(d):
            cross[a, c] = C_vy[c, a]
        for b in range(a + 1):
            s = 0.5 * ((S_y[a, b] + Q[a, b]) + (S_y[b, a] + Q[b, a]))
            P[a, b] = s
            P[b, a] = s
    return cholesky_into(P, L, 0)


@_jit
def innovation_log_density(v, L):
    """log N(v; 0, L L^T)."""
    w = np.ascontiguousarray(solve_lower(L, v.reshape(-1, 1))[:, 0])
    logdet = 0.0
    for i in range(L.shape[0]):
        logdet += math.log(L[i, i])
    return -0.5 * (dot(w, w) + 2.0 * logdet + v.shape[0] * math.log(2.0 * math.pi))


@_jit
def linear_form(L, m, mu_y, S_y, C_xy):
    """The statistical linearisation H = C_xy^T P^-1, b = mu_y - H m, Omega = S_y - H C_xy from the lower
    Cholesky factor L of P: (H [dy, dx], b [dy], Omega [dy, dy]) (:func:`linear_form_into` of G = L^-1 C_xy)."""
    dx, dy = C_xy.shape
    H, b, Omega = np.empty((dy, dx)), np.empty(dy), np.empty((dy, dy))
    linear_form_into(L, m, mu_y, S_y, solve_lower(L, C_xy), H, b, Omega)
    return H, b, Omega


@_jit
def linear_form_into(L, m, mu_y, S_y, G, H, b, Omega):
    """The statistical linearisation from the root coordinates G = L^-1 C_xy [dx, dy] of the
    cross-covariance (:func:`weighted_moments_into` of points m + L xi_i; L the lower Cholesky factor of
    P): H = C_xy^T P^-1 = G^T L^-1 [dy, dx], b = mu_y - H m [dy], Omega = S_y - H C_xy = S_y - G^T G
    [dy, dy] (symmetric by construction), into H, b, Omega. G is overwritten (with H^T L_ii, work space).
    The loops run along rows (rank-one updates and row operations of fixed length, which vectorise); each
    entry's sum is taken in the same order as the dot-product form would."""
    dx, dy = G.shape
    for p in range(dy):
        for q in range(dy):
            Omega[p, q] = 0.5 * (S_y[p, q] + S_y[q, p])
    for i in range(dx):  # Omega -= G_i^T G_i, row i of G at a time
        for p in range(dy):
            g = G[i, p]
            for q in range(dy):
                Omega[p, q] -= g * G[i, q]
    for i in range(dx - 1, -1, -1):  # H^T = L^-T G by back substitution, a row of H^T at a time (in G)
        for k in range(i + 1, dx):
            l = L[k, i]
            for p in range(dy):
                G[i, p] -= l * G[k, p]
        l_ii = L[i, i]
        for p in range(dy):
            G[i, p] = G[i, p] / l_ii
    for p in range(dy):
        s = mu_y[p]
        for i in range(dx):
            H[p, i] = G[i, p]
            s -= G[i, p] * m[i]
        b[p] = s


@_jit
def linear_from_moments(mu_y, S_y, C_xy, m, P):
    """:func:`linear_form` over a stack [S, ...]: (H [S, dy, dx], b [S, dy], Omega [S, dy, dy], info) with
    info = 1 + the first step whose P is not positive definite (0: none)."""
    S, dy, dx = mu_y.shape[0], mu_y.shape[1], m.shape[1]
    H = np.empty((S, dy, dx))
    b = np.empty((S, dy))
    Omega = np.empty((S, dy, dy))
    for s in range(S):
        L, info = cholesky(P[s])
        if info != 0:
            return H, b, Omega, s + 1
        H[s], b[s], Omega[s] = linear_form(L, m[s], mu_y[s], S_y[s], C_xy[s])
    return H, b, Omega, 0


@_jit
def whitened_rows_into(H, target, b, cov, noise, steps, A, r, col, A_T, r_T, col_T):
    """A measurement family's whitened rows W_s [H_s | target_s - b_s], W_s = chol(cov_s + noise_s)^-1, for
    each of its steps s (time steps[s]; noise [1, rows, rows], the same at every step, or [S, rows, rows]),
    written where the backward pass reads them: rows col.. of A[t] and r[t] when t < T = A.shape[0] (H over
    tau, or over x with the u columns left as they are, zero), rows col_T.. of A_T and r_T (over x) when
    t = T. Returns 1 + the first step index s whose covariance is not positive definite (0: none)."""
    S, m, n = H.shape
    T, dx = A.shape[0], A_T.shape[1]
    held = (np.empty((m, m)), np.zeros((m, m)), np.empty((m, n)), np.empty(m))  # to the end (_hold)
    C, L, WH, Wr = _unmanaged(held[0]), _unmanaged(held[1]), _unmanaged(held[2]), _unmanaged(held[3])
    for s in range(S):
        e = 0 if noise.shape[0] == 1 else s
        for i in range(m):
            for j in range(m):
                C[i, j] = cov[s, i, j] + noise[e, i, j]
        if cholesky_into(C, L, 0) != 0:
            return s + 1
        for i in range(m):
            inv = 1.0 / L[i, i]
            for c in range(n):
                v = H[s, i, c]
                for k in range(i):
                    v -= L[i, k] * WH[k, c]
                WH[i, c] = v * inv
            v = target[s, i] - b[s, i]
            for k in range(i):
                v -= L[i, k] * Wr[k]
            Wr[i] = v * inv
        t = steps[s]
        if t < T:
            for i in range(m):
                for c in range(n):
                    A[t, col + i, c] = WH[i, c]
                r[t, col + i] = Wr[i]
        else:
            for i in range(m):
                for c in range(dx):
                    A_T[col_T + i, c] = WH[i, c]
                r_T[col_T + i] = Wr[i]
    _hold(held)
    return 0


# --- the square-root information backward pass ----------------------------------------------------

@_jit
def information_backward(F, c, Q, Kp, kp, Sp, A, r, A_T, r_T, W0, w0):
    """The backward elimination and forward marginals of :func:`i2c_fg.estep.information_smoother`
    (:func:`information_backward_into` into fresh arrays): (mean [T, d], cov [T, d, d], terminal mean,
    terminal cov, K, k, Sigma_pi, info)."""
    T, dx, d = F.shape
    du = d - dx
    mean, cov, s, S = np.empty((T, d)), np.empty((T, d, d)), np.empty(dx), np.empty((dx, dx))
    K, k, Spi = np.empty((T, du, dx)), np.empty((T, du)), np.empty((T, du, du))
    info = information_backward_into(F, c, Q, Kp, kp, Sp, A, r, A_T, r_T, W0, w0, mean, cov, s, S, K, k, Spi)
    return mean, cov, s, S, K, k, Spi, info


@_jit
def information_backward_into(F, c, Q, Kp, kp, Sp, A, r, A_T, r_T, W0, w0, mean, cov, s, S, K, k, Spi):
    """The backward elimination and forward marginals of :func:`i2c_fg.estep.information_smoother`, into
    mean [T, d], cov [T, d, d], s [dx], S [dx, dx] (x_T's marginal), K [T, du, dx], k [T, du], Sigma_pi
    [T, du, du].

    F [T, dx, d], c [T, dx], Q [T, dx, dx] (Omega + Sigma_eta): the dynamics' linear forms; Kp [T, du, dx],
    kp [T, du], Sp [T, du, du]: the control prior's; A [T, rows, d], r [T, rows]: the whitened measurement
    rows of each step over tau_t (zero rows pad); A_T [rows_T, dx], r_T: those of x_T; W0, w0: x_0's prior
    whitened (W0 = chol(P_0)^-1, w0 = W0 m_0).
    Returns info: 1 + the step whose control prior covariance is not positive definite, or -1 when x_0's
    posterior factor is singular (0: fine; else the outputs are not all written).
    """
    T, dx, d = F.shape
    ncol = dx + d + 1
    rows = A.shape[1]
    du = d - dx
    # the arguments (held by the caller) and the work space (held to the end by _hold) as unmanaged aliases:
    # their views and the kernels' arguments cost no reference counts (numba's are atomic)
    u = _unmanaged
    F, c, Q, Kp, kp, Sp, A, r = u(F), u(c), u(Q), u(Kp), u(kp), u(Sp), u(A), u(r)
    mean, cov, s, S, K, k, Spi = u(mean), u(cov), u(s), u(S), u(K), u(k), u(Spi)
    held = (np.empty((T, dx, d)), np.empty((T, dx)), np.empty((T, dx, dx)),
            np.zeros((max(max(A_T.shape[0], dx) + dx + du + rows, ncol), ncol)))
    G, g, Sw, M = u(held[0]), u(held[1]), u(held[2]), u(held[3])
    small = (np.zeros((dx, dx)), np.zeros((du, du)), np.zeros((du, du)), np.zeros((du, du)), np.zeros((dx, dx)),
             np.empty((dx, dx)), np.empty((dx, dx)), np.empty(dx), np.empty((d, dx)))
    Lq, Lp, Wpi, Ruu_inv, Rww_inv = u(small[0]), u(small[1]), u(small[2]), u(small[3]), u(small[4])
    LqRi, R_next, dv_next, cross = u(small[5]), u(small[6]), u(small[7]), u(small[8])
    message = (A_T.copy(), r_T.copy())
    R, dv = u(message[0]), u(message[1])  # the message from x_{t+1}: R x = dv (+ noise)
    for t in range(T - 1, -1, -1):
        noise_root_into(Q[t], Lq)
        if cholesky_into(Sp[t], Lp, 0) != 0:
            return t + 1
        nm = R.shape[0]
        nrow = max(nm + dx + du + rows, ncol)
        M[:nrow] = 0.0
        Ft, ct = F[t], c[t]
        for i in range(nm):  # [R' L_q, R' F_u, R' F_x | d' - R' c]
            for j in range(dx):
                acc = 0.0
                for l in range(dx):  # L_q: a Cholesky factor or an eigen-root
                    acc += R[i, l] * Lq[l, j]
                M[i, j] = acc
            for j in range(d):
                acc = 0.0
                for l in range(dx):
                    acc += R[i, l] * Ft[l, j]
                M[i, d + j if j < dx else j] = acc
            acc = dv[i]
            for l in range(dx):
                acc -= R[i, l] * ct[l]
            M[i, ncol - 1] = acc
        for i in range(dx):  # w's prior
            M[nm + i, i] = 1.0
        o = nm + dx  # the control prior: W_pi u - W_pi K x = W_pi k, W_pi = chol(Sigma)^-1
        _lower_inverse(Lp, Wpi)
        Kt, kt = Kp[t], kp[t]
        for i in range(du):
            acc = 0.0
            for l in range(i + 1):
                M[o + i, dx + l] = Wpi[i, l]
                acc += Wpi[i, l] * kt[l]
            M[o + i, ncol - 1] = acc
            for j in range(dx):
                acc = 0.0
                for l in range(i + 1):
                    acc += Wpi[i, l] * Kt[l, j]
                M[o + i, d + j] = -acc
        o += du
        At, rt = A[t], r[t]
        for i in range(rows):
            for j in range(du):
                M[o + i, dx + j] = At[i, dx + j]
            for j in range(dx):
                M[o + i, d + j] = At[i, j]
            M[o + i, ncol - 1] = rt[i]
        qr_into(M, nrow, dx, nm + dx)  # w's columns: nonzero in the message's rows and w's prior only
        # the posterior controller p(u_t | x_t) from the u rows: Ruu u + Rux x = du
        _upper_inverse(M[dx:d, dx:d], Ruu_inv)
        for i in range(du):
            acc = 0.0
            for l in range(i, du):
                acc += Ruu_inv[i, l] * M[dx + l, ncol - 1]
            k[t, i] = acc
            for j in range(dx):
                acc = 0.0
                for l in range(i, du):
                    acc += Ruu_inv[i, l] * M[dx + l, d + j]
                K[t, i, j] = -acc
            for j in range(i + 1):
                acc = 0.0
                for l in range(i, du):
                    acc += Ruu_inv[i, l] * Ruu_inv[j, l]
                Spi[t, i, j] = acc
                Spi[t, j, i] = acc
        # x_{t+1} | tau_t: F tau + c + L_q w with w | tau from the first block row
        _upper_inverse(M[:dx, :dx], Rww_inv)
        for i in range(dx):
            for j in range(dx):
                acc = 0.0
                for l in range(j + 1):  # Rww^-1 upper triangular
                    acc += Lq[i, l] * Rww_inv[l, j]
                LqRi[i, j] = acc
        for i in range(dx):
            acc = ct[i]
            for l in range(dx):
                acc += LqRi[i, l] * M[l, ncol - 1]
            g[t, i] = acc
            for j in range(d):
                col = d + j if j < dx else j  # Rwx for x, Rwu for u
                acc = Ft[i, j]
                for l in range(dx):
                    acc -= LqRi[i, l] * M[l, col]
                G[t, i, j] = acc
            for j in range(i + 1):
                acc = 0.0
                for l in range(dx):
                    acc += LqRi[i, l] * LqRi[j, l]
                Sw[t, i, j] = acc
                Sw[t, j, i] = acc
        for i in range(dx):  # the message to x_t
            for j in range(dx):
                R_next[i, j] = M[d + i, d + j]
            dv_next[i] = M[d + i, ncol - 1]
        R, dv = R_next, dv_next
    # x_0: its prior and the message
    M0 = np.zeros((max(2 * dx, dx + 1), dx + 1))
    M0[:dx, :dx] = W0
    M0[:dx, dx] = w0
    M0[dx:2 * dx, :dx] = R
    M0[dx:2 * dx, dx] = dv
    R0 = qr_r(M0)
    for i in range(dx):
        if R0[i, i] == 0.0:
            return -1
    R0_inv = np.zeros((dx, dx))
    _upper_inverse(R0[:dx, :dx], R0_inv)
    s[:] = mv(R0_inv, R0[:dx, dx])
    S[:] = symmetrize(mmt(R0_inv, R0_inv))
    for t in range(T):  # tau_t = [x; K x + k + N(0, Sigma_pi)], x_{t+1} = G tau + g + N(0, Sw)
        condition_on_prior_into(s, S, K[t], k[t], Spi[t], mean[t], cov[t])
        affine_moments_into(G[t], g[t], Sw[t], mean[t], cov[t], s, S, cross)
    _hold((held, small, message))
    return 0


@_jit
def _lower_inverse(L, X):
    """L^-1 into X (lower triangular) for a lower-triangular L."""
    n = L.shape[0]
    for c in range(n):
        for i in range(c):
            X[i, c] = 0.0
        X[c, c] = 1.0 / L[c, c]
        for i in range(c + 1, n):
            acc = 0.0
            for l in range(c, i):
                acc += L[i, l] * X[l, c]
            X[i, c] = -acc / L[i, i]


@_jit
def _upper_inverse(R, X):
    """R^-1 into X (upper triangular) for an upper-triangular R (its strict lower triangle is not read)."""
    n = R.shape[0]
    for c in range(n):
        for i in range(c + 1, n):
            X[i, c] = 0.0
        X[c, c] = 1.0 / R[c, c]
        for i in range(c - 1, -1, -1):
            acc = 0.0
            for l in range(i + 1, c + 1):
                acc += R[i, l] * X[l, c]
            X[i, c] = -acc / R[i, i]


# --- the Gauss-Newton (box-DDP) backward pass of the baselines and the convergence phase ---------

@_jit
def _quadratic(H, g, x):
    return 0.5 * dot(x, mv(H, x)) + dot(g, x)


@_jit
def _clip(x, lower, upper):
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        out[i] = min(max(x[i], lower[i]), upper[i])
    return out


@_jit
def _clamped(x, grad, lower, upper):
    out = np.empty(x.shape[0], dtype=np.bool_)
    for i in range(x.shape[0]):
        out[i] = (x[i] <= lower[i] and grad[i] > 0.0) or (x[i] >= upper[i] and grad[i] < 0.0)
    return out


@_jit
def _block(H, rows, cols):
    out = np.empty((rows.shape[0], cols.shape[0]))
    for i in range(rows.shape[0]):
        for j in range(cols.shape[0]):
            out[i, j] = H[rows[i], cols[j]]
    return out


@_jit
def box_qp(H, g, lower, upper, x0, max_iter=100, tol_grad=1e-8, tol_improve=1e-8, armijo=0.1, backtrack=0.6,
           min_step=1e-22):
    """min_x 1/2 x^T H x + g^T x s.t. lower <= x <= upper by projected Newton (the algorithm of
    :func:`i2c_fg.baselines._common.box_qp`): (x, free, the Cholesky factor of H over the free rows ([0, 0]
    when every row is clamped), info); info = 1 when H is not positive definite on the free rows."""
    n = g.shape[0]
    none = np.zeros((0, 0))
    if n == 1:  # one action: the projected Newton step is exact, clip(-g / H)
        free = np.ones(1, dtype=np.bool_)
        if not H[0, 0] > 0.0:
            return x0.copy(), free, none, 1
        x = np.array([min(max(-g[0] / H[0, 0], lower[0]), upper[0])])
        grad = g[0] + H[0, 0] * x[0]
        free[0] = not ((x[0] <= lower[0] and grad > 0.0) or (x[0] >= upper[0] and grad < 0.0))
        return x, free, (np.sqrt(H[:1, :1]) if free[0] else none), 0
    x = _clip(x0, lower, upper)
    value = _quadratic(H, g, x)
    factored = np.zeros(n, dtype=np.bool_)
    chol = none
    have = False
    for _ in range(max_iter):
        grad = g + mv(H, x)
        clamped = _clamped(x, grad, lower, upper)
        free_idx = np.flatnonzero(~clamped)
        if free_idx.shape[0] == 0:
            return x, ~clamped, none, 0
        if not have or np.any(factored != clamped):
            chol, info = cholesky(_block(H, free_idx, free_idx))
            if info != 0:
                return x, ~clamped, none, 1
            factored, have = clamped.copy(), True
        norm = 0.0
        for i in free_idx:
            norm += grad[i] * grad[i]
        if math.sqrt(norm) < tol_grad:
            break
        clamped_idx = np.flatnonzero(clamped)
        rhs = g[free_idx] + mv(_block(H, free_idx, clamped_idx), x[clamped_idx])
        newton = cho_solve(chol, rhs.reshape(-1, 1))[:, 0]
        search = np.zeros(n)
        for j in range(free_idx.shape[0]):
            search[free_idx[j]] = -newton[j] - x[free_idx[j]]
        slope = dot(search, grad)
        if slope >= 0.0:
            break
        step = 1.0
        while True:
            candidate = _clip(x + step * search, lower, upper)
            new_value = _quadratic(H, g, candidate)
            if (new_value - value) / (step * slope) >= armijo:
                break
            step *= backtrack
            if step < min_step:
                return x, ~clamped, chol, 0
        improvement = value - new_value
        x, value = candidate, new_value
        if improvement < tol_improve * abs(value):
            break
    grad = g + mv(H, x)
    clamped = _clamped(x, grad, lower, upper)
    free_idx = np.flatnonzero(~clamped)
    if free_idx.shape[0] == 0:
        return x, ~clamped, none, 0
    if np.any(factored != clamped):
        chol, info = cholesky(_block(H, free_idx, free_idx))
        if info != 0:
            return x, ~clamped, none, 1
    return x, ~clamped, chol, 0


@_jit
def riccati(F, l, L, l_T, L_T, regularization, low, high, bounded, warm):
    """The Riccati sweep of :func:`i2c_fg.baselines._common.riccati` (its module docstring has the maths):
    F [T, dx, d], l [T, d], L [T, d, d], l_T [dx], L_T [dx, dx]; low, high [T, du] the bounds on the step
    (used when ``bounded``), warm [T, du] the box QP's start. Returns (K, k, Q~_uu, dV [2], info), info =
    1 + the step whose Q~_uu is not positive definite (0: fine)."""
    T, dx, d = F.shape
    du = d - dx
    K = np.zeros((T, du, dx))
    k = np.zeros((T, du))
    Quu_out = np.empty((T, du, du))
    dV = np.zeros(2)
    v = l_T.copy()
    V = L_T.copy()
    for t in range(T - 1, -1, -1):
        Ft = F[t]
        Q = L[t] + mtm(Ft, mm(V, Ft))
        q = l[t] + mtv(Ft, v)
        Qxx, Qux, Quu = Q[:dx, :dx], np.ascontiguousarray(Q[dx:, :dx]), np.ascontiguousarray(Q[dx:, dx:])
        qx, qu = q[:dx], np.ascontiguousarray(q[dx:])
        Quu_reg = Quu.copy()
        for i in range(du):
            Quu_reg[i, i] += regularization
        Quu_reg = symmetrize(Quu_reg)
        if not bounded:
            chol, info = cholesky(Quu_reg)
            if info != 0:
                return K, k, Quu_out, dV, t + 1
            k[t] = -cho_solve(chol, qu.reshape(-1, 1))[:, 0]
            K[t] = -cho_solve(chol, Qux)
        else:
            kt, free, chol, info = box_qp(Quu_reg, qu, low[t], high[t], warm[t])
            if info != 0:
                return K, k, Quu_out, dV, t + 1
            k[t] = kt
            if chol.shape[0] > 0:
                rows = np.flatnonzero(free)
                sol = cho_solve(chol, _block(Qux, rows, np.arange(dx)))
                for j in range(rows.shape[0]):
                    K[t, rows[j]] = -sol[j]
        Quu_out[t] = Quu_reg
        kt = k[t]
        Kt = K[t]
        dV[0] += dot(kt, qu)
        dV[1] += 0.5 * dot(kt, mv(Quu, kt))
        KQuu = mtm(Kt, Quu)
        v = qx + mv(KQuu, kt) + mtv(Kt, qu) + mtv(Qux, kt)
        V = symmetrize(Qxx + mm(KQuu, Kt) + mtm(Kt, Qux) + mtm(Qux, Kt))
    return K, k, Quu_out, dV, 0


# --- the compiled forward sweep -------------------------------------------------------------------

@_jit
def _no_stage_function(x, u):
    return np.empty((x.shape[0], 0))


@_jit
def _no_state_function(x):
    return np.empty((x.shape[0], 0))


def _forward_sweep(f_at, h_at, h_T_at, m0, P0, Q, F, c, low, high,
                   expert, Kc, kc, Sc, mu_ol, S_ol, state_mean, whiten,
                   E, y_star, E_T, y_T, alpha, xi, w_m, w_c, xi_x, w_m_x, w_c_x, condition,
                   roll, x_r0, K_r, k_r,
                   dyn_affine, stage_affine, term_affine, py_f, py_h, py_h_T, smooth, W0, w0, Xs_all, Us_all, Xd_all,
                   Ud_all):
    """The forward sweeps of :func:`i2c_fg.estep.forward` for B graphs of the standard shape that share every
    family but x_0's prior, the control prior and alpha, side by side: f and h are called once per step on
    the stacked points of every start (B = 1: one sweep; h_T once per start). Per graph: x_0's prior (m0 [B, dx],
    P0 [B, dx, dx]); the control prior (expert mixture when ``expert[b]``, else the affine (Kc, kc, Sc)
    [B, T, ...]); the stage cost y*_t = E_t h(x, u) + N(0, I / alpha[b]) (E_t tau when ``stage_affine``;
    skipped when E has no rows); the dynamics f(x, clip(u, low, high)) + N(0, Q_t) (F_t tau + c_t when
    ``dyn_affine``); the terminal cost y*_T = E_T h_T(x_T) (E_T x_T when ``term_affine``; skipped without
    rows). xi, w_m, w_c: the backend's rule in d = dx + du; xi_x, w_m_x, w_c_x: in dx (terminal cost).

    ``roll`` (with a function f): the noise-free rollout of the controller u_t = K_r[b, t] x_t + k_r[b, t]
    from x_r0[b] rides along, one more row per start in every call of f (x_{t+1} = f(x_t, clip(u_t, low,
    high))): its states [B, T+1, dx] and commanded actions [B, T, du] come back after the linearisation
    (empty without ``roll``; from a non-finite state on, NaN and no more rows: a rollout that overflows is
    the caller's to judge, not a failure of the sweep).

    Returns the Forward fields, the linearisation (the control prior's forms; the statistical
    linearisations (H, b, Omega) of the stage, dynamics and terminal factors at their beliefs), the
    rollout (states, actions), each with a leading B axis, the log-likelihoods of the innovations [B] and
    (status [B], time step [B]): status 0 fine, 1 non-finite dynamics output, 2 non-finite cost output, 3
    lost definiteness of a cost innovation covariance, 4 of the predicted state covariance, 5 of a belief
    covariance, 6 and 7: the cost innovation or predicted state covariance became non-finite, 8 and 9: a
    cost or the dynamics function returned an array of the wrong shape (a numba function that raised
    returns [0, 0]), 10, 11 and 12: non-finite predicted state covariances, predicted or filtered means (the
    first such step). A start that fails drops out of the later calls; the others go on. py_f, py_h, py_h_T:
    call the :func:`python_functions` block's Python function instead.

    ``smooth`` (with a dynamics function): each start's backward pass follows in the same call, as
    :func:`i2c_fg.estep.information_smoother` and the posterior's expected costs would run it on the
    linearisation (the same kernels on the same arrays): x_0's whitened prior (W0 [B, dx, dx], w0 [B, dx]),
    the cost rows whitened (:func:`whitened_rows_into`), :func:`information_backward_into`, then the
    expected costs of the compiled h and h_T at the smoothed marginals (a Python or an affine cost's are
    the caller's). It returns (mean, cov, terminal mean, terminal cov, K, k, Sigma_pi, expected costs
    [B, T + 1], smoothed [B], costed [B, 2]): smoothed[b] False when a step failed or the marginals are not
    finite (the caller runs the backward pass itself, which says why); costed[b]: the stage's and the
    terminal's expected costs are in (0 where not). Empty without ``smooth``.
    """
    f, h, h_T = _stage_at(f_at), _stage_at(h_at), _state_at(h_T_at)  # the model functions' addresses
    # the terminal step's read-only inputs as (writeable-typed) aliases: the kernels' one array type
    u = _unmanaged
    E_T, y_T, xi_x, w_m_x, w_c_x = u(E_T), u(y_T), u(xi_x), u(w_m_x), u(w_c_x)
    T, dx, _ = Q.shape
    B, du = kc.shape[0], kc.shape[2]
    d = dx + du
    r = E.shape[1]
    rT = E_T.shape[0]
    n = xi.shape[0]
    prior_mean = np.empty((B, T, d))
    prior_cov = np.empty((B, T, d, d))
    filt_mean = np.empty((B, T, d))
    filt_cov = np.empty((B, T, d, d))
    pred_mean = np.empty((B, T + 1, dx))
    pred_cov = np.empty((B, T + 1, dx, dx))
    cross = np.empty((B, T, dx, d))
    lin_K = np.empty((B, T, du, dx))
    lin_k = np.empty((B, T, du))
    lin_S = np.empty((B, T, du, du))
    st_H = np.empty((B, T, r, d))
    st_b = np.empty((B, T, r))
    st_O = np.empty((B, T, r, r))
    dyn_H = np.empty((B, T, dx, d))
    dyn_b = np.empty((B, T, dx))
    dyn_O = np.empty((B, T, dx, dx))
    tm_H = np.empty((B, 1, rT, dx))
    tm_b = np.empty((B, 1, rT))
    tm_O = np.empty((B, 1, rT, rT))
    roll = roll and not dyn_affine
    x_r = np.full((B, T + 1 if roll else 0, dx), np.nan)
    u_r = np.full((B, T if roll else 0, du), np.nan)
    riding = np.zeros(B, dtype=np.bool_)  # until a rollout's state is no longer finite (the rest stays NaN)
    if roll:
        for b in range(B):
            x_r[b, 0] = x_r0[b]
            riding[b] = True
    status = np.zeros(B, dtype=np.int64)
    step = np.zeros(B, dtype=np.int64)
    log_lik = np.zeros(B)
    # work space: the loop allocates nothing but the model functions' outputs (the stacked points are the caller's)
    m, P, Lp = m0.copy(), P0.copy(), np.zeros((B, dx, dx))  # the predicted states and their Cholesky factors
    mu, C, Lc = np.empty((B, d)), np.empty((B, d, d)), np.zeros((B, d, d))  # the beliefs over tau and factors
    first = np.zeros(B, dtype=np.int64)  # each start's first row in a stacked call
    Ys, mu_s, S_s, C_s, e_s = np.empty((n, r)), np.empty(r), np.empty((r, r)), np.empty((d, r)), np.empty(r)
    G_s, G_d = np.empty((d, r)), np.empty((d, dx))  # the cross-covariances in the belief's root coordinates
    L_s, w_s, W_s = np.zeros((r, r)), np.empty(r), np.empty((r, d))
    mu_d, S_d, C_d, e_d = np.empty(dx), np.empty((dx, dx)), np.empty((d, dx)), np.empty(dx)
    zero_r, zero_rr, zero_xx = np.zeros(r), np.zeros((r, r)), np.zeros((dx, dx))
    noise_y = np.empty((B, r, r))
    K_e, k_e, S_e, delta_e = np.empty((du, dx)), np.empty(du), np.empty((du, du)), np.empty(du)  # expert's Gaussian
    # Xs_all [B n, dx], Us_all [B n, du], Xd_all [B (n + 1), dx], Ud_all [B (n + 1), du]: the stacked points
    # of every start (the stage cost's; the dynamics', with a rollout's row each), the caller's arrays: the
    # model functions are called on their leading rows (work space: a function keeps no reference to them)
    Xw = np.empty((n, d))  # one start's points
    have_Lp = np.zeros(B, dtype=np.bool_)
    for b in range(B):
        noise_y[b] = np.eye(r) / alpha[b]
        have_Lp[b] = cholesky_into(P[b], Lp[b], 0) == 0
    stage_points = r > 0 and condition and not stage_affine
    _sweep_steps(f, h, py_f, py_h, T, B, n, dx, du, r, condition, stage_points, stage_affine, dyn_affine,
                 (Q, F, c, low, high, expert, Kc, kc, Sc, mu_ol, S_ol, state_mean, whiten, E, y_star, xi, w_m, w_c,
                  K_r, k_r),
                 (prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, cross, lin_K, lin_k, lin_S, st_H,
                  st_b, st_O, dyn_H, dyn_b, dyn_O, x_r, u_r),
                 (status, step, log_lik, m, P, Lp, mu, C, Lc, first, have_Lp, noise_y, riding),
                 (Xw, Ys, mu_s, S_s, C_s, e_s, G_s, G_d, L_s, w_s, W_s, mu_d, S_d, C_d, e_d, zero_r, zero_rr, zero_xx,
                  K_e, k_e, S_e, delta_e, Xs_all, Us_all, Xd_all, Ud_all))
    for b in range(B):
        if status[b] != 0:
            continue
        pred_mean[b, T] = m[b]
        pred_cov[b, T] = P[b]
        if rT > 0 and condition:
            if term_affine:
                mu_y, S_y, C_vy = affine_moments(E_T, np.zeros(rT), np.zeros((rT, rT)), m[b], P[b])
            else:
                XT = np.empty((xi_x.shape[0], dx))
                points_into(m[b], Lp[b], xi_x, XT, True)
                Z = _state(h_T, py_h_T, T, XT.shape[0], XT)
                if not _shape_ok(Z, XT.shape[0], E_T.shape[1]):
                    status[b], step[b] = 8, T
                    continue
                Y = mmt(Z, E_T)
                mu_y, S_y, G_T = np.empty(rT), np.empty((rT, rT)), np.empty((dx, rT))
                if not weighted_moments_into(xi_x, Y, 0, w_m_x, w_c_x, mu_y, S_y, G_T, np.empty(rT)):
                    status[b], step[b] = 2, T
                    continue
                C_vy = np.empty((dx, rT))
                root_times_into(Lp[b], G_T, C_vy, True)
                linear_form_into(Lp[b], m[b], mu_y, S_y, G_T, tm_H[b, 0], tm_b[b, 0], tm_O[b, 0])
            info, ll = condition_on_measurement_into(m[b], P[b], mu_y, S_y, C_vy, y_T, np.eye(rT) / alpha[b],
                                                     np.zeros((rT, rT)), np.empty(rT), np.empty((rT, dx)))
            if info != 0:
                status[b], step[b] = (3 if np.isfinite(S_y).all() else 6), T
                continue
            log_lik[b] += ll
    for b in range(B):  # what the Python sweep checks before it hands the messages on, in its order
        if status[b] == 0:
            for code, rows in ((10, _first_nonfinite(pred_cov[b].reshape(T + 1, dx * dx))),
                               (11, _first_nonfinite(pred_mean[b])), (12, _first_nonfinite(filt_mean[b]))):
                if rows >= 0:
                    status[b], step[b] = code, rows
                    break
    # the backward passes need the sweep's linearisation of every family but x_0's and the control prior's
    smooth = smooth and condition and not dyn_affine
    S = T if smooth else 0
    sm_mean, sm_cov, sm_s, sm_S = np.empty((B, S, d)), np.empty((B, S, d, d)), np.empty((B, dx)), np.empty((B, dx, dx))
    sm_K, sm_k, sm_Spi = np.empty((B, S, du, dx)), np.empty((B, S, du)), np.empty((B, S, du, du))
    expected, smoothed, costed = np.zeros((B, S + 1)), np.zeros(B, dtype=np.bool_), np.zeros((B, 2), dtype=np.bool_)
    if smooth:
        W0, w0, E, y_star, xi, w_m, w_c = u(W0), u(w0), u(E), u(y_star), u(xi), u(w_m), u(w_c)
        steps, steps_T = np.arange(T), np.full(1, T)
        for b in range(B):
            if status[b] != 0:
                continue
            A, r_A, A_T, r_T = np.zeros((T, r, d)), np.zeros((T, r)), np.zeros((rT, dx)), np.zeros(rT)
            # an affine cost's linear form is (E, 0, 0) (CostFactor.affine), the others' the sweep's
            H, b_H, O_H = (E, np.zeros((T, r)), np.zeros((T, r, r))) if stage_affine else (st_H[b], st_b[b], st_O[b])
            if whitened_rows_into(H, y_star, b_H, O_H, noise_y[b:b + 1], steps, A, r_A, 0, A_T, r_T, 0) != 0:
                continue
            H, b_H, O_H = ((E_T.reshape(1, rT, E_T.shape[1]), np.zeros((1, rT)), np.zeros((1, rT, rT))) if term_affine
                           else (tm_H[b], tm_b[b], tm_O[b]))
            noise_T = (np.eye(rT) / alpha[b]).reshape(1, rT, rT)
            if whitened_rows_into(H, y_T.reshape(1, rT), b_H, O_H, noise_T, steps_T, A, r_A, 0, A_T, r_T, 0) != 0:
                continue
            if information_backward_into(dyn_H[b], dyn_b[b], dyn_O[b] + Q, lin_K[b], lin_k[b], lin_S[b], A, r_A, A_T,
                                         r_T, W0[b], w0[b], sm_mean[b], sm_cov[b], sm_s[b], sm_S[b], sm_K[b], sm_k[b],
                                         sm_Spi[b]) != 0:
                continue
            if not (math.isfinite(np.sum(sm_cov[b])) and math.isfinite(np.sum(sm_mean[b]))):
                continue
            smoothed[b] = True
            stage_cost, terminal_cost = np.zeros(T), np.zeros(1)
            # the expected costs of the compiled cost functions (an affine or a Python cost's are the caller's)
            if r == 0 or not (py_h or stage_affine) and _expected_costs_into(
                    h, h_T, False, dx, E, y_star, sm_mean[b], sm_cov[b], xi, w_m, w_c, stage_cost) == 0:
                costed[b, 0] = True
                for t in range(T):
                    expected[b, t] += stage_cost[t]
            if rT == 0 or not (py_h_T or term_affine) and _expected_costs_into(
                    h, h_T, True, dx, E_T.reshape(1, rT, E_T.shape[1]), y_T.reshape(1, rT), sm_s[b].reshape(1, dx),
                    sm_S[b].reshape(1, dx, dx), xi_x, w_m_x, w_c_x, terminal_cost) == 0:
                costed[b, 1] = True
                expected[b, T] += terminal_cost[0]
    return ((prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, cross, m, P),
            (lin_K, lin_k, lin_S, st_H, st_b, st_O, dyn_H, dyn_b, dyn_O, tm_H, tm_b, tm_O),
            (x_r, u_r), log_lik, status, step,
            (sm_mean, sm_cov, sm_s, sm_S, sm_K, sm_k, sm_Spi, expected, smoothed, costed))


@_jit
def _sweep_steps(f, h, py_f, py_h, T, B, n, dx, du, r, condition, stage_points, stage_affine, dyn_affine, inputs,
                 outputs, state, work):
    """The time loop of :func:`_forward_sweep` (its arrays in four tuples), on unmanaged aliases of them
    (:func:`_unmanaged`), so that the views and the kernels' arguments cost no reference counts (numba's are
    atomic, ~5 ns each way: measured at ~108 per step, a third of the pendulum's sweep). The aliases are
    taken here, of arguments: the caller's tuples hold the managed arrays until this call returns. A Python
    model function gets the managed point buffers, which came from Python (:func:`run_forward_sweep`), so
    that they go back as those arrays (:func:`i2c_fg._callbacks.call_stage` slices them); a compiled one gets
    the aliases (it returns before the buffers could go)."""
    u = _unmanaged
    (Q, F, c, low, high, expert, Kc, kc, Sc, mu_ol, S_ol, state_mean, whiten, E, y_star, xi, w_m, w_c, K_r,
     k_r) = inputs
    Q, F, c, low, high, expert, Kc, kc, Sc = u(Q), u(F), u(c), u(low), u(high), u(expert), u(Kc), u(kc), u(Sc)
    mu_ol, S_ol, state_mean, whiten, E, y_star = u(mu_ol), u(S_ol), u(state_mean), u(whiten), u(E), u(y_star)
    xi, w_m, w_c, K_r, k_r = u(xi), u(w_m), u(w_c), u(K_r), u(k_r)
    (prior_mean, prior_cov, filt_mean, filt_cov, pred_mean, pred_cov, cross, lin_K, lin_k, lin_S, st_H, st_b,
     st_O, dyn_H, dyn_b, dyn_O, x_r, u_r) = outputs
    prior_mean, prior_cov, filt_mean, filt_cov = u(prior_mean), u(prior_cov), u(filt_mean), u(filt_cov)
    pred_mean, pred_cov, cross, lin_K, lin_k, lin_S = u(pred_mean), u(pred_cov), u(cross), u(lin_K), u(lin_k), u(lin_S)
    st_H, st_b, st_O, dyn_H, dyn_b, dyn_O = u(st_H), u(st_b), u(st_O), u(dyn_H), u(dyn_b), u(dyn_O)
    x_r, u_r = u(x_r), u(u_r)
    status, step, log_lik, m, P, Lp, mu, C, Lc, first, have_Lp, noise_y, riding = state
    status, step, log_lik, m, P, Lp, mu = u(status), u(step), u(log_lik), u(m), u(P), u(Lp), u(mu)
    C, Lc, first, have_Lp, noise_y, riding = u(C), u(Lc), u(first), u(have_Lp), u(noise_y), u(riding)
    (Xw, Ys, mu_s, S_s, C_s, e_s, G_s, G_d, L_s, w_s, W_s, mu_d, S_d, C_d, e_d, zero_r, zero_rr, zero_xx, K_e,
     k_e, S_e, delta_e, Xs_m, Us_m, Xd_m, Ud_m) = work
    Xw, Ys, mu_s, S_s, C_s, e_s, G_s, G_d = u(Xw), u(Ys), u(mu_s), u(S_s), u(C_s), u(e_s), u(G_s), u(G_d)
    L_s, w_s, W_s, mu_d, S_d, C_d, e_d = u(L_s), u(w_s), u(W_s), u(mu_d), u(S_d), u(C_d), u(e_d)
    zero_r, zero_rr, zero_xx = u(zero_r), u(zero_rr), u(zero_xx)
    K_e, k_e, S_e, delta_e = u(K_e), u(k_e), u(S_e), u(delta_e)
    Xs_all, Us_all, Xd_all, Ud_all = u(Xs_m), u(Us_m), u(Xd_m), u(Ud_m)
    for t in range(T):
        rows = 0
        for b in range(B):  # the control prior; the stage cost's points
            if status[b] != 0:
                continue
            mb, Pb, mub, Cb, Lcb = m[b], P[b], mu[b], C[b], Lc[b]
            _put_vector(pred_mean, b, t, mb)
            _put_matrix(pred_cov, b, t, Pb)
            if expert[b]:
                K, k, S = K_e, k_e, S_e
                expert_gaussian_into(mb, Kc[b, t], kc[b, t], Sc[b, t], mu_ol[b, t], S_ol[b, t], state_mean[b, t],
                                     whiten[b, t], K, k, S, delta_e)
            else:
                K, k, S = Kc[b, t], kc[b, t], Sc[b, t]
            _put_matrix(lin_K, b, t, K)
            _put_vector(lin_k, b, t, k)
            _put_matrix(lin_S, b, t, S)
            condition_on_prior_into(mb, Pb, K, k, S, mub, Cb)
            _put_vector(prior_mean, b, t, mub)
            _put_matrix(prior_cov, b, t, Cb)
            if stage_points:
                if _factor(Cb, Lcb, Lp[b], have_Lp[b], dx) != 0:
                    status[b], step[b] = 5, t
                    continue
                points_into(mub, Lcb, xi, Xw, True)
                _split_into(Xw, Xs_all, Us_all, rows, dx)
                first[b] = rows
                rows += n
        if stage_points and rows > 0:
            Z = _stage(h, py_h, 1, t, rows, Xs_m if py_h else Xs_all, Us_m if py_h else Us_all)
            if not _shape_ok(Z, rows, E.shape[2]):
                _fail_all(status, step, 8, t)
        rows = 0
        for b in range(B):  # the stage cost's update; the dynamics' points
            if status[b] != 0:
                continue
            mub, Cb, Lcb = mu[b], C[b], Lc[b]
            if r > 0 and condition:
                if stage_affine:
                    affine_moments_into(E[t], zero_r, zero_rr, mub, Cb, mu_s, S_s, C_s)
                else:
                    times_transpose_into(Z, first[b], E[t], Ys)
                    if not weighted_moments_into(xi, Ys, 0, w_m, w_c, mu_s, S_s, G_s, e_s):
                        status[b], step[b] = 2, t
                        continue
                    root_times_into(Lcb, G_s, C_s, True)
                    linear_form_into(Lcb, mub, mu_s, S_s, G_s, st_H[b, t], st_b[b, t], st_O[b, t])
                info, ll = condition_on_measurement_into(mub, Cb, mu_s, S_s, C_s, y_star[t], noise_y[b], L_s, w_s, W_s)
                if info != 0:
                    status[b], step[b] = (3 if np.isfinite(S_s).all() else 6), t
                    continue
                log_lik[b] += ll
            _put_vector(filt_mean, b, t, mub)
            _put_matrix(filt_cov, b, t, Cb)
            if dyn_affine:
                affine_moments_into(F[t], c[t], zero_xx, mub, Cb, mu_d, S_d, C_d)
                if predict_into(mu_d, S_d, C_d, Q[t], m[b], P[b], cross[b, t], Lp[b]) != 0:
                    status[b], step[b] = (4 if np.isfinite(P[b]).all() else 7), t + 1
                    continue
                have_Lp[b] = True
            else:
                if _factor(Cb, Lcb, Lp[b], have_Lp[b] and not (r > 0 and condition), dx) != 0:
                    status[b], step[b] = 5, t
                    continue
                points_into(mub, Lcb, xi, Xw, True)
                _split_into(Xw, Xd_all, Ud_all, rows, dx)
                first[b] = rows
                rows += n + 1 if riding[b] else n
        if dyn_affine or rows == 0:
            continue
        Xd, Ud = Xd_all[:rows], Ud_all[:rows]
        for b in range(B):
            if status[b] != 0 or not riding[b]:
                continue
            o = first[b] + n  # the rollout's row: its state and commanded action
            for i in range(du):
                acc = k_r[b, t, i]
                for j in range(dx):
                    acc += K_r[b, t, i, j] * x_r[b, t, j]
                u_r[b, t, i] = acc
                Ud[o, i] = acc
            for j in range(dx):
                Xd[o, j] = x_r[b, t, j]
        for i in range(rows):
            for j in range(du):
                Ud[i, j] = min(max(Ud[i, j], low[j]), high[j])
        Y = _stage(f, py_f, 0, t, rows, Xd_m if py_f else Xd_all, Ud_m if py_f else Ud_all)
        if not _shape_ok(Y, rows, dx):
            _fail_all(status, step, 9, t)
        for b in range(B):  # the dynamics' moments and the prediction
            if status[b] != 0:
                continue
            o = first[b]
            if riding[b]:
                for j in range(dx):
                    x_r[b, t + 1, j] = Y[o + n, j]
                    if not math.isfinite(Y[o + n, j]):
                        riding[b] = False
            if not weighted_moments_into(xi, Y, o, w_m, w_c, mu_d, S_d, G_d, e_d):  # its n points' rows
                status[b], step[b] = 1, t
                continue
            Lcb, Pb = Lc[b], P[b]
            root_times_into(Lcb, G_d, C_d, True)
            linear_form_into(Lcb, mu[b], mu_d, S_d, G_d, dyn_H[b, t], dyn_b[b, t], dyn_O[b, t])
            if predict_into(mu_d, S_d, C_d, Q[t], m[b], Pb, cross[b, t], Lp[b]) != 0:
                status[b], step[b] = (4 if np.isfinite(Pb).all() else 7), t + 1
                continue
            have_Lp[b] = True


@_jit
def _first_nonfinite(a):
    """The first row of a [S, n] with a non-finite entry (-1: none)."""
    for i in range(a.shape[0]):
        total = 0.0
        for j in range(a.shape[1]):
            total += a[i, j]
        if not math.isfinite(total):
            for j in range(a.shape[1]):
                if not math.isfinite(a[i, j]):
                    return i
    return -1


@_jit
def _fail_all(status, step, code, t):
    """Every start still running fails with ``code`` at step t (a model function's output was wrong)."""
    for b in range(status.shape[0]):
        if status[b] == 0:
            status[b], step[b] = code, t


@_jit_inline
def _factor(C, L, Lp, reuse, dx):
    """chol(C) into L: with ``reuse``, C's leading [dx, dx] block is the predicted covariance whose factor Lp
    holds (its columns are copied, the rest computed): info."""
    if reuse:
        for i in range(dx):
            for j in range(i + 1):
                L[i, j] = Lp[i, j]
        return cholesky_into(C, L, dx)
    return cholesky_into(C, L, 0)


@_jit_inline
def _split_into(X, Xx, U, first, dx):
    """Rows first.. first + n of Xx and U: the x and u parts of X [n, d]."""
    n, d = X.shape
    for i in range(n):
        for j in range(dx):
            Xx[first + i, j] = X[i, j]
        for j in range(d - dx):
            U[first + i, j] = X[i, dx + j]


@_jit_inline
def _put_vector(dst, b, t, src):
    """dst[b, t] = src, element by element (no view of dst)."""
    for i in range(src.shape[0]):
        dst[b, t, i] = src[i]


@_jit_inline
def _put_matrix(dst, b, t, src):
    """dst[b, t] = src, element by element (no view of dst)."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[b, t, i, j] = src[i, j]


@_jit
def _stack_features(x, u):
    """z = [x; u] (a cost without features)."""
    N, dx = x.shape
    out = np.empty((N, dx + u.shape[1]))
    out[:, :dx] = x
    out[:, dx:] = u
    return out


@_jit
def quadratic_costs(target, z, W):
    """sum_t (target_t - z_a,t)^T W_t (target_t - z_a,t) for trajectories of features z [n, T, p], targets
    [T, p] and weights W [T, p, p] (or [1, p, p], the same at every step): [n], each step's term summed as
    :func:`_affine_rollouts` sums it."""
    n, T, p = z.shape
    costs = np.zeros(n)
    for a in range(n):
        for t in range(T):
            w = 0 if W.shape[0] == 1 else t
            c = 0.0
            for i in range(p):
                e = target[t, i] - z[a, t, i]
                for j in range(p):
                    c += e * W[w, i, j] * (target[t, j] - z[a, t, j])
            costs[a] += c
    return costs


@_jit
def _identity_state(x):
    return x.copy()


def _affine_rollouts(f_at, h_at, h_T_at, x0, xbar, ubar, K, k, alphas, low, high, clip, Z, W, z_T, W_T, stage_costs,
                     py_f,
                     py_h, py_h_T):
    """Noise-free rollouts of the affine controllers u_t = ubar_t + a k_t + K_t (x_t - xbar_t), one per step
    size a in ``alphas`` (commanded actions clipped to [low, high] when ``clip``), from x0 through
    f(x, clip(u, low, high)), in one f call per time step for all of them, with their costs
    sum_t (z*_t - h(x_t, u_t))^T Theta_t (...) (only when ``stage_costs``: else the caller sums them from the
    trajectories, one call of a Python h on all steps) + the terminal term (z_T: [0] without one); Z [T, dz],
    W [T, dz, dz] (:meth:`i2c_fg.problem.Task.trajectory_cost`); py_*: call the :func:`python_functions`
    block's Python function instead. Returns (x [n, T+1, dx], u [n, T, du], costs [n], status, time step):
    status 0 fine, 1 f, 2 h, 3 h_T returned an array of the wrong shape."""
    f, h, h_T = _stage_at(f_at), _stage_at(h_at), _state_at(h_T_at)  # the model functions' addresses
    T, du, dx = K.shape
    n = alphas.shape[0]
    xs = np.empty((n, T + 1, dx))
    us = np.empty((n, T, du))
    costs = np.zeros(n)
    x = np.empty((n, dx))
    for a in range(n):
        x[a] = x0
    xs[:, 0] = x
    u = np.empty((n, du))
    applied = np.empty((n, du))
    dz = Z.shape[1]
    for t in range(T):
        for a in range(n):
            for i in range(du):
                s = ubar[t, i] + alphas[a] * k[t, i]
                for j in range(dx):
                    s += K[t, i, j] * (x[a, j] - xbar[t, j])
                if clip:
                    s = min(max(s, low[i]), high[i])
                u[a, i] = s
                applied[a, i] = min(max(s, low[i]), high[i])
        us[:, t] = u
        if stage_costs:
            z = _stage(h, py_h, 1, t, n, x, u)
            if not _shape_ok(z, n, dz):
                return xs, us, costs, 2, t
            for a in range(n):
                c = 0.0
                for p in range(dz):
                    e = Z[t, p] - z[a, p]
                    for q in range(dz):
                        c += e * W[t, p, q] * (Z[t, q] - z[a, q])
                costs[a] += c
        x = _stage(f, py_f, 0, t, n, x, applied)
        if not _shape_ok(x, n, dx):
            return xs, us, costs, 1, t
        xs[:, t + 1] = x
    m = z_T.shape[0]
    if m > 0:
        z = _state(h_T, py_h_T, T, n, x)
        if not _shape_ok(z, n, m):
            return xs, us, costs, 3, T
        for a in range(n):
            c = 0.0
            for p in range(m):
                e = z_T[p] - z[a, p]
                for q in range(m):
                    c += e * W_T[p, q] * (z_T[q] - z[a, q])
            costs[a] += c
    return xs, us, costs, 0, 0


@functools.cache
def _compiled_affine_rollouts():
    a1, a2, a3, _ = _inputs()
    f = g = types.int64  # the model functions' addresses (_function_at)
    b, i = types.boolean, types.int64
    out = types.Tuple((types.float64[:, :, ::1], types.float64[:, :, ::1], types.float64[::1], i, i))
    signature = out(f, f, g, a1, a2, a2, a3, a2, a1, a1, a1, b, a2, a3, a1, a2, b, b, b, b)
    return nb.njit(signature, cache=True)(_affine_rollouts)


def affine_rollouts(f, h, h_T, x0, xbar, ubar, K, k, alphas, low, high, clip, Z, W, z_T, W_T,
                    python=(False, False, False), stage_costs=True):
    """Run the compiled :func:`_affine_rollouts`; f, h, h_T are compiled model functions, h (h_T) None for
    z = [x; u] (z_T = x), or called back from the :func:`python_functions` block where ``python`` says so;
    ``stage_costs`` False: the stage costs are left out (zero) for the caller to sum."""
    py_f, py_h, py_h_T = (bool(p) for p in python)
    none_stage, none_state = _no_functions()
    f = none_stage if py_f else f
    h = none_stage if py_h else as_stage_function(_stack_features) if h is None else h
    h_T = none_state if py_h_T else as_state_function(_identity_state) if h_T is None else h_T
    return _compiled_affine_rollouts()(_address(f, STAGE_SIGNATURE), _address(h, STAGE_SIGNATURE),
                                       _address(h_T, STATE_SIGNATURE), x0, xbar, ubar, K, k, alphas, low, high,
                                       bool(clip), Z, W, z_T, W_T, bool(stage_costs), py_f, py_h, py_h_T)


def _expected_costs(h_at, h_T_at, on_state, dx, E, target, mean, cov, xi, w_m, w_c):
    """E ||y*_t - E_t h(v)||^2 = ||y*_t - mu_t||^2 + tr S_t under v ~ N(mean_t, cov_t) for a cost family's
    steps (h(x, u) of tau = [x (dx); u], or h_T(x) when ``on_state``), streamed step by step: (costs [S],
    info) with info = 1 + the first step whose cov is not positive definite (the caller takes an
    eigen-root) or -(1 + the step) whose features are not finite or of the wrong shape (0: fine). A Python
    cost's are :meth:`~i2c_fg.factors.cost.CostFactor.expected_cost`'s: one call of h on every step's points
    (:func:`marginal_points`), then :func:`point_costs`, the same per-step arithmetic (:func:`_point_cost`)."""
    h, h_T = _stage_at(h_at), _state_at(h_T_at)  # the model functions' addresses
    out = np.empty(mean.shape[0])
    info = _expected_costs_into(h, h_T, on_state, dx, E, target, mean, cov, xi, w_m, w_c, out)
    return out, info


@_jit
def _expected_costs_into(h, h_T, on_state, dx, E, target, mean, cov, xi, w_m, w_c, out):
    """:func:`_expected_costs` into out [S] (h, h_T: the model functions): info."""
    S, d = mean.shape
    n = xi.shape[0]
    r = E.shape[1]
    # the arguments (held by the caller) and the work space (held to the end by _hold) as unmanaged aliases
    u = _unmanaged
    E, target, mean, cov, xi, w_m, w_c, out = u(E), u(target), u(mean), u(cov), u(xi), u(w_m), u(w_c), u(out)
    held = (np.zeros((d, d)), np.empty((n, d)), np.empty((n, dx)), np.empty((n, d - dx)), np.empty((n, r)),
            np.empty(r))
    L, X, Xx, U, Y, mu_y = u(held[0]), u(held[1]), u(held[2]), u(held[3]), u(held[4]), u(held[5])
    for s in range(S):
        cs, ms = cov[s], mean[s]
        if cholesky_into(cs, L, 0) != 0:
            return s + 1
        points_into(ms, L, xi, X, True)
        if on_state:  # compiled functions: they get the aliases (and return before the buffers could go)
            Z = h_T(X)
        else:
            _split_into(X, Xx, U, 0, dx)
            Z = h(Xx, U)
        if not _shape_ok(Z, n, E.shape[2]):
            return -(s + 1)
        out[s], finite = _point_cost(Z, 0, E[s], target[s], w_m, w_c, Y, mu_y)
        if not finite:
            return -(s + 1)
    _hold(held)
    return 0


@_jit_inline
def _point_cost(Z, first, E, target, w_m, w_c, Y, mu_y):
    """||y* - mu||^2 + tr S of the whitened features y_i = E z_i of one step's points (Z's rows from
    ``first`` on; Y [n, r] and mu_y [r] work space) and whether the features are finite."""
    n, r = Y.shape
    times_transpose_into(Z, first, E, Y)
    mu_y[:] = 0.0
    for i in range(n):
        for a in range(r):
            mu_y[a] += w_m[i] * Y[i, a]
    if not _finite(mu_y):  # a non-finite feature makes its mean non-finite (:func:`weighted_moments_into`)
        return np.nan, False
    c = 0.0  # |y* - mu|^2 + tr S, tr S = sum_i w_c,i |y_i - mu|^2 (no S, no cross-covariance)
    for a in range(r):
        e = target[a] - mu_y[a]
        c += e * e
    for i in range(n):
        q = 0.0
        for a in range(r):
            e = Y[i, a] - mu_y[a]
            q += e * e
        c += w_c[i] * q
    return c, True


def _marginal_points(mean, cov, xi):
    """The rule's points of N(mean_s, cov_s) for S marginals, stacked step by step: (X [S n, d], info) with
    info = 1 + the first step whose cov is not positive definite (0: fine)."""
    S, d = mean.shape
    n = xi.shape[0]
    mean, cov, xi = _unmanaged(mean), _unmanaged(cov), _unmanaged(xi)  # the caller's: the kernels' array type
    X, L = np.empty((S * n, d)), np.zeros((d, d))
    for s in range(S):
        if cholesky_into(cov[s], L, 0) != 0:
            return X, s + 1
        points_into(mean[s], L, xi, X[s * n:(s + 1) * n], True)
    return X, 0


def _point_costs(Z, E, target, w_m, w_c):
    """||y*_s - mu_s||^2 + tr S_s of features Z [S n, z] at :func:`marginal_points`'s points, step s whitened
    by E[s % P] and compared with target[s % P] (E [P, r, z], target [P, r]: a family's P steps; S = B P for
    B graphs' marginals): (costs [S], info) with info = -(1 + the first step with a non-finite feature)."""
    u = _unmanaged
    Z, E, target, w_m, w_c = u(Z), u(E), u(target), u(w_m), u(w_c)
    n = w_m.shape[0]
    S, P, r = Z.shape[0] // n, E.shape[0], E.shape[1]
    out, Y, mu_y = np.empty(S), np.empty((n, r)), np.empty(r)
    for s in range(S):
        out[s], finite = _point_cost(Z, s * n, E[s % P], target[s % P], w_m, w_c, Y, mu_y)
        if not finite:
            return out, -(s + 1)
    return out, 0


@functools.cache
def _compiled_marginal_points():
    a1, a2, a3, _ = _inputs()
    return nb.njit(types.Tuple((types.float64[:, ::1], types.int64))(a2, a3, a2), cache=True)(_marginal_points)


@functools.cache
def _compiled_point_costs():
    a1, a2, a3, _ = _inputs()
    return nb.njit(types.Tuple((types.float64[::1], types.int64))(a2, a3, a2, a1, a1), cache=True)(_point_costs)


def marginal_points(mean, cov, xi):
    """:func:`_marginal_points`, compiled (mean [S, d], cov [S, d, d], xi [n, d])."""
    return _compiled_marginal_points()(*readable(mean, cov, xi))


def point_costs(Z, E, target, w_m, w_c):
    """:func:`_point_costs`, compiled (Z [S n, z] of a model function at :func:`marginal_points`'s points)."""
    return _compiled_point_costs()(*readable(Z, E, target, w_m, w_c))


@functools.cache
def _compiled_expected_costs():
    a1, a2, a3, _ = _inputs()
    f = g = types.int64  # the model functions' addresses (_function_at)
    b = types.boolean
    signature = types.Tuple((types.float64[::1], types.int64))(f, g, b, types.int64, a3, a2, a2, a3, a2, a1, a1)
    return nb.njit(signature, cache=True)(_expected_costs)


def expected_costs(h, on_state: bool, dim_x: int, E, target, mean, cov, xi, w_m, w_c):
    """Run the compiled :func:`_expected_costs` for a compiled stage h(x, u) (or terminal h_T(x) when
    ``on_state``)."""
    none_stage, none_state = _no_functions()
    stage, state = (none_stage, h) if on_state else (h, none_state)
    return _compiled_expected_costs()(_address(stage, STAGE_SIGNATURE), _address(state, STATE_SIGNATURE), on_state,
                                      dim_x, E, target, mean, cov, xi, w_m, w_c)


def _sweep_signature():
    a1, a2, a3, a4 = _inputs()
    flags = _inputs(types.boolean)[0]
    f = g = types.int64  # the model functions' addresses (_function_at)
    b = types.boolean
    w2 = types.float64[:, ::1]  # the stacked points' buffers (written)
    return (f, f, g, a2, a3, a3, a3, a2, a1, a1,
            flags, a4, a3, a4, a3, a4, a3, a4,
            a3, a2, a2, a1, a1, a2, a1, a1, a2, a1, a1, b,
            b, a2, a4, a3,
            b, b, b, b, b, b, b, a3, a2, w2, w2, w2, w2)


@functools.cache
def _compiled_sweep():
    """The compiled sweep, built on first use (one signature for every model: functions are numba
    first-class function values), cached on disk."""
    _no_functions()
    return nb.njit(_sweep_signature(), cache=True)(_forward_sweep)


@functools.cache
def _no_functions():
    """The placeholders passed for an absent (or affine, or Python) stage and state function."""
    return as_stage_function(_no_stage_function), as_state_function(_no_state_function)


def is_compiled(fn) -> bool:
    """True for a numba.njit function (a model the compiled sweep can call)."""
    return isinstance(fn, (Dispatcher, CompiledFunction))


class CompiledFunction(WrapperAddressProtocol):
    """A numba function compiled for one signature, its address looked up once (numba's own lookup,
    ``_get_wrapper_address``). The compiled sweeps, expected costs and rollouts are given ``_address`` (an
    int64, :func:`_function_at`): unboxing a function object costs ~10 us a call even through this protocol
    (~28 us for a dispatcher), against ~0.1 us for an int (measured with an empty kernel of the sweep's
    signature: 13.4 -> 2.0 us for its three functions and 37 other arguments). Passed to other numba functions as a
    function value, it goes through the protocol."""

    def __init__(self, dispatcher, signature) -> None:
        self.dispatcher, self._signature = dispatcher, signature
        self._address = _get_wrapper_address(dispatcher, signature)
        self.numba_type = types.FunctionType(signature)

    def __wrapper_address__(self) -> int:
        return self._address

    def signature(self):
        return self._signature

    def __call__(self, *args):
        return self.dispatcher(*args)

    def __reduce__(self):  # the address is this process's: another process looks it up again
        return _compiled_function, (self.dispatcher, self._signature)


@typeof_impl.register(CompiledFunction)
def _typeof_compiled_function(value: CompiledFunction, context):
    """Its numba type, made once (numba's own typing of the protocol builds it again on every call)."""
    return value.numba_type


def as_stage_function(fn) -> CompiledFunction:
    """A numba-compiled f(x, u) compiled for :data:`STAGE_SIGNATURE` (ValueError for anything else)."""
    return _as_function(fn, STAGE_SIGNATURE, "f(x, u)")


def as_state_function(fn) -> CompiledFunction:
    """A numba-compiled h(x) compiled for :data:`STATE_SIGNATURE` (ValueError for anything else)."""
    return _as_function(fn, STATE_SIGNATURE, "h(x)")


def _as_function(fn, signature, what) -> CompiledFunction:
    if isinstance(fn, CompiledFunction):
        if fn._signature is signature:  # the common case, without hashing the signature (~10 us a call)
            return fn
        fn = fn.dispatcher
    if not isinstance(fn, Dispatcher):
        raise ValueError(f"a compiled {what} must be a numba.njit function, got {type(fn).__name__}")
    return _compiled_function(fn, signature)


@functools.cache
def _compiled_function(fn, signature) -> CompiledFunction:
    if signature.args not in fn.overloads:
        fn.compile(signature.args)
    return CompiledFunction(fn, signature)


# --- Python model functions called back from the compiled sweeps ------------------------------
#
# A user's numpy f, h, h_T run inside the compiled sweeps: the sweeps call :func:`_stage` / :func:`_state`,
# which either call the compiled model function or, for a Python one, leave nopython mode (``numba.objmode``,
# ~1.4 us a call with a trivial function) to call the function of the current thread's
# :func:`python_functions` block. These are direct calls (not numba first-class function calls), so whatever
# the user's function raises propagates out of the compiled call as usual; signals are held back for the
# block (see there). They live in the small module :mod:`i2c_fg._callbacks`: numba copies a pickle with the
# source of the object-mode block's module on every entry, ~2 us a call from this one (measured).

@_jit
def _shape_ok(y, n, width):
    """A model function's output is [n, width] (a numba function that raised returns a [0, 0] array)."""
    return y.shape[0] == n and y.shape[1] == width


@contextlib.contextmanager
def python_functions(f=None, h=None, h_T=None):
    """A block in which the compiled sweeps may call Python model functions: f(x, u) -> [N, dx], h(x, u) ->
    [N, dz], h_T(x) -> [N, dzT], each given as (function, output width) or None (nested blocks and other
    threads keep their own). Pass ``python=(f is not None, h is not None, h_T is not None)`` to the sweeps."""
    previous = getattr(_python, "functions", None)
    _python.functions = tuple((None, 0) if e is None else e for e in (f, h, h_T))
    # Signals with Python handlers (Ctrl-C's KeyboardInterrupt) are held back while the compiled code runs
    # (numba turns an exception that a handler raises inside its machinery into a SystemError or a
    # TypeError): they are delivered when the block ends, and raise there.
    held = set()
    if threading.current_thread() is threading.main_thread():
        held = {s for s in _HANDLED if callable(signal.getsignal(s))}
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, held) if held else None
    try:
        yield
    finally:
        _python.functions = previous
        if mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)


#: The signals a Python program may handle (Ctrl-C, termination, timers, user signals).
_HANDLED = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGALRM", "SIGVTALRM", "SIGPROF",
                                                    "SIGUSR1", "SIGUSR2") if hasattr(signal, name))


def run_forward_sweep(f, h, h_T, m0, P0, Q, F, c, low, high, expert, Kc, kc, Sc, mu_ol, S_ol, state_mean, whiten,
                      E, y_star, E_T, y_T, alpha, xi, w_m, w_c, xi_x, w_m_x, w_c_x, condition,
                      python=(False, False, False), rollout=None, smooth=None):
    """Run the compiled sweeps of B starts side by side; f, h, h_T are compiled model functions, or None for
    an affine (or absent) family or one whose ``python`` flag is set (called back from the
    :func:`python_functions` block; see :func:`_forward_sweep` for the arguments, the per-start ones with a
    leading B axis, and the results); rollout: (x_r0 [B, dx], K_r [B, T, du, dx], k_r [B, T, du]) of the
    controllers whose noise-free rollouts ride along, or None; smooth: (W0 [B, dx, dx], w0 [B, dx]) of x_0's
    whitened priors for the backward passes to follow in the same call, or None."""
    none_stage, none_state = _no_functions()
    py_f, py_h, py_h_T = (bool(p) for p in python)
    roll = rollout is not None
    B, dx, du = m0.shape[0], Q.shape[1], kc.shape[2]
    n = xi.shape[0]  # the stacked points' buffers, allocated here: a Python model gets views of them
    points = (np.empty((B * n, dx)), np.empty((B * n, du)), np.empty((B * (n + 1), dx)), np.empty((B * (n + 1), du)))
    x_r0, K_r, k_r = ((np.zeros((B, dx)), np.zeros((B, 0, du, dx)), np.zeros((B, 0, du))) if rollout is None
                      else rollout)
    W0, w0 = (np.zeros((B, dx, dx)), np.zeros((B, dx))) if smooth is None else smooth
    return _compiled_sweep()(
        _address(none_stage if f is None else f, STAGE_SIGNATURE),
        _address(none_stage if h is None else h, STAGE_SIGNATURE),
        _address(none_state if h_T is None else h_T, STATE_SIGNATURE), m0, P0, Q, F, c, low, high, expert, Kc, kc, Sc,
        mu_ol, S_ol, state_mean, whiten, E, y_star, E_T, y_T, alpha, xi, w_m, w_c, xi_x, w_m_x, w_c_x, condition, roll,
        x_r0, K_r, k_r, f is None and not py_f, h is None and not py_h, h_T is None and not py_h_T, py_f, py_h, py_h_T,
        smooth is not None, W0, w0, *points)
