"""Carts with a chain of rigid poles: one parameter object gives both the model and the plant.

Generalised coordinates q = [x, theta_1, ..., theta_n] with *absolute* pole angles
(0 upright, positive tilting towards +x, a positive rotation about +y). Pole i
has mass m_i, length L_i, its centre of mass l_i = L_i / 2 from its lower
joint and the physical rod inertia J_i = m_i L_i^2 / 12 about it. With
a_i = m_i l_i + L_i sum_{k>i} m_k and, for i <= j,
b_ii = m_i l_i^2 + J_i + L_i^2 sum_{k>i} m_k, b_ij = L_i a_j, the Lagrangian gives

    M(q) qddot + h(q, qdot) + G(q) = [gear * clip(u, -u_max, u_max), 0, ..., 0]
    M_00 = M_c + sum_i m_i,   M_0i = a_i cos theta_i,   M_ij = b_ij cos(theta_i - theta_j)
    h_0 = -sum_i a_i sin(theta_i) thetadot_i^2,   h_i = sum_j b_ij sin(theta_i - theta_j) thetadot_j^2
    G_0 = 0,   G_i = -a_i g sin theta_i

The same parameters write the URDF that PyBullet simulates (a prismatic cart
joint and one continuous joint per pole; PyBullet's pole joints are relative,
q_rel,i = theta_i - theta_{i-1}), so model and plant cannot drift apart. The
model integrates with semi-implicit Euler at the plant's substep, as PyBullet
does (velocity first, then position with the new velocity), or with RK4.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numba as nb
import numpy as np


@dataclass(frozen=True)
class PoleChainParams:
    """Physical and numerical parameters of a cart with a chain of poles.

    cart_mass [kg]; pole_masses [kg], pole_lengths [m] (tuples, one per pole);
    gravity [m/s^2]; gear: force per unit command; force_limit: |u| <= force_limit
    (command units); dt: control step [s]; substeps: integration steps per control step.
    """

    cart_mass: float
    pole_masses: tuple[float, ...]
    pole_lengths: tuple[float, ...]
    gravity: float
    gear: float
    force_limit: float
    dt: float
    substeps: int

    def __post_init__(self) -> None:
        if len(self.pole_masses) != len(self.pole_lengths) or not self.pole_masses:
            raise ValueError("pole_masses and pole_lengths must be non-empty and of equal length")
        values = (self.cart_mass, *self.pole_masses, *self.pole_lengths, self.gravity, self.gear,
                  self.force_limit, self.dt)
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"every mass, length, gravity, gear, force limit and dt must be > 0, got {values}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        # derived once: the model is called for every point set of every time step
        object.__setattr__(self, "_ab", self._coefficients())
        object.__setattr__(self, "_total_mass", self.cart_mass + sum(self.pole_masses))

    # ---- derived constants -----------------------------------------------------------------
    @property
    def poles(self) -> int:
        return len(self.pole_masses)

    @property
    def dim_x(self) -> int:
        return 2 * (self.poles + 1)

    @property
    def com(self) -> np.ndarray:
        """l_i = L_i / 2."""
        return 0.5 * np.array(self.pole_lengths)

    @property
    def inertia(self) -> np.ndarray:
        """J_i = m_i L_i^2 / 12 (the original double cart-pole code had m L / 12)."""
        return np.array(self.pole_masses) * np.array(self.pole_lengths) ** 2 / 12.0

    def _coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        m, L, l = np.array(self.pole_masses), np.array(self.pole_lengths), self.com
        n = self.poles
        above = np.array([m[i + 1:].sum() for i in range(n)])
        a = m * l + L * above
        b = np.empty((n, n))
        for i in range(n):
            for j in range(n):
                if i == j:
                    b[i, i] = m[i] * l[i] ** 2 + self.inertia[i] + L[i] ** 2 * above[i]
                else:
                    lo, hi = min(i, j), max(i, j)
                    b[i, j] = L[lo] * a[hi]
        return a, b

    # ---- the closed form, batched ------------------------------------------------------------
    def force(self, u: np.ndarray) -> np.ndarray:
        """Applied cart force [N] of commands u [N, 1]: gear * clip(u)."""
        return self.gear * np.clip(u[:, 0], -self.force_limit, self.force_limit)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) for q [N, n+1] -> [N, n+1, n+1]."""
        a, b = self._ab
        theta = q[:, 1:]
        n = self.poles
        M = np.empty((q.shape[0], n + 1, n + 1))
        M[:, 0, 0] = self._total_mass
        M[:, 0, 1:] = a * np.cos(theta)
        M[:, 1:, 0] = M[:, 0, 1:]
        M[:, 1:, 1:] = b * np.cos(theta[:, :, None] - theta[:, None, :])
        return M

    def bias(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """h(q, qdot) + G(q): [N, n+1]."""
        a, b = self._ab
        theta, omega = q[:, 1:], qd[:, 1:]
        out = np.empty_like(q)
        out[:, 0] = -np.sum(a * np.sin(theta) * omega**2, axis=1)
        sin_diff = np.sin(theta[:, :, None] - theta[:, None, :])
        out[:, 1:] = np.einsum("ij,nij,nj->ni", b, sin_diff, omega**2) - a * self.gravity * np.sin(theta)
        return out

    def accelerations(self, q: np.ndarray, qd: np.ndarray, force: np.ndarray) -> np.ndarray:
        """qddot = M^-1 (tau - h - G), tau = [force, 0, ...]: [N, n+1]."""
        tau = -self.bias(q, qd)
        tau[:, 0] += force
        return np.linalg.solve(self.mass_matrix(q), tau[:, :, None])[:, :, 0]

    def step(self, x: np.ndarray, u: np.ndarray, integrator: str = "euler") -> np.ndarray:
        """One control step for a batch: x [N, 2(n+1)] = [q, qdot], u [N, 1] -> [N, 2(n+1)].

        "euler": semi-implicit Euler at dt / substeps (PyBullet's scheme); "rk4": classic RK4 per substep.
        Compiled (:func:`chain_step`); :meth:`accelerations` is the same closed form in numpy.
        """
        if integrator not in ("euler", "rk4"):
            raise ValueError(f"integrator must be 'euler' or 'rk4', got {integrator!r}")
        a, b = self._ab
        return chain_step(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(u, dtype=np.float64),
                          a, b, self._total_mass, self.gravity, self.gear, self.force_limit,
                          self.dt / self.substeps, self.substeps, integrator == "rk4")

    def compiled_step(self, integrator: str = "euler"):
        """:meth:`step` as a numba function f(x [N, dx], u [N, 1]) -> [N, dx] with these parameters as
        constants (for the compiled E-step sweep; cached per parameters and integrator)."""
        if integrator not in ("euler", "rk4"):
            raise ValueError(f"integrator must be 'euler' or 'rk4', got {integrator!r}")
        a, b = self._ab
        return _compiled_step(tuple(a), tuple(map(tuple, b)), self._total_mass, self.gravity, self.gear,
                              self.force_limit, self.dt / self.substeps, self.substeps, integrator == "rk4")

    # ---- the URDF ----------------------------------------------------------------------------
    def urdf(self) -> str:
        """A URDF of the same system: no collision shapes, inertias from these parameters."""
        def inertial(mass, ixx, iyy, izz, z=0.0):
            return (f'<inertial><origin xyz="0 0 {z:.17g}"/><mass value="{mass:.17g}"/>'
                    f'<inertia ixx="{ixx:.17g}" ixy="0" ixz="0" iyy="{iyy:.17g}" iyz="0" izz="{izz:.17g}"/>'
                    f'</inertial>')

        links = [f'<link name="rail">{inertial(1.0, 1.0, 1.0, 1.0)}<visual><geometry><box size="6 0.02 0.02"/>'
                 '</geometry><material name="rail"><color rgba="0.5 0.5 0.5 1"/></material></visual></link>',
                 f'<link name="cart">{inertial(self.cart_mass, 1e-3, 1e-3, 1e-3)}'
                 '<visual><geometry><box size="0.16 0.1 0.08"/></geometry>'
                 '<material name="cart"><color rgba="0.2 0.4 0.8 1"/></material></visual></link>']
        joints = ['<joint name="cart_slider" type="prismatic"><parent link="rail"/><child link="cart"/>'
                  '<axis xyz="1 0 0"/><limit lower="-1000" upper="1000" effort="1000" velocity="1000"/></joint>']
        parent, offset = "cart", 0.0
        for i, (m, L, J) in enumerate(zip(self.pole_masses, self.pole_lengths, self.inertia)):
            name = f"pole{i + 1}"
            links.append(f'<link name="{name}">{inertial(m, J, J, 1e-9, L / 2)}'
                         f'<visual><origin xyz="0 0 {L / 2:.17g}"/><geometry><cylinder radius="0.02" '
                         f'length="{L:.17g}"/></geometry><material name="pole{i}"><color rgba="0.9 0.4 0.1 1"/>'
                         f'</material></visual></link>')
            joints.append(f'<joint name="{name}_hinge" type="continuous"><parent link="{parent}"/>'
                          f'<child link="{name}"/><origin xyz="0 0 {offset:.17g}"/><axis xyz="0 1 0"/></joint>')
            parent, offset = name, L
        return '<?xml version="1.0"?>\n<robot name="cart_poles">' + "".join(links + joints) + "</robot>\n"

    # ---- coordinates ----------------------------------------------------------------------
    def to_joint(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """State [q_abs, qdot_abs] -> PyBullet joint positions and velocities (relative pole angles)."""
        k = self.poles + 1
        q, qd = np.array(x[:k], dtype=float), np.array(x[k:], dtype=float)
        q[2:] = q[2:] - q[1:-1]
        qd[2:] = qd[2:] - qd[1:-1]
        return q, qd

    def from_joint(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """PyBullet joint positions and velocities -> state with absolute pole angles."""
        q, qd = np.array(q, dtype=float), np.array(qd, dtype=float)
        q[1:] = np.cumsum(q[1:])
        qd[1:] = np.cumsum(qd[1:])
        return np.concatenate([q, qd])


# ---- the compiled closed form -------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _one_pole(theta, omega, force, a0, ag0, b00, inv_m0):
    """(xddot, thetaddot) of the cart-pole: the 2 x 2 system M qddot = tau - h - G by LDL^T.

    a0 = a_1, ag0 = a_1 g, b00 = b_11, inv_m0 = 1 / M_00; scalars only (no arrays, so nothing to
    reference-count in the point loop)."""
    c0, s0 = np.cos(theta), np.sin(theta)
    m10 = a0 * c0                               # M_10
    r0 = force + a0 * s0 * (omega * omega)      # tau_0 - h_0
    l10 = m10 * inv_m0                          # L_10; D_0 = M_00
    tdd = (ag0 * s0 - l10 * r0) / (b00 - l10 * m10)
    return r0 * inv_m0 - l10 * tdd, tdd


@nb.njit(cache=True, inline="always")
def _two_poles(theta0, theta1, omega0, omega1, force, a0, a1, ag0, ag1, b00, b01, b10, b11, inv_m0):
    """(xddot, thetaddot_1, thetaddot_2) of the double cart-pole: the 3 x 3 system by LDL^T, with
    cos/sin(theta_2 - theta_1) from one cos/sin pair per angle (scalars only, as :func:`_one_pole`)."""
    c0, s0 = np.cos(theta0), np.sin(theta0)
    c1, s1 = np.cos(theta1), np.sin(theta1)
    w0, w1 = omega0 * omega0, omega1 * omega1
    c10 = c1 * c0 + s1 * s0                     # cos(theta_2 - theta_1)
    s10 = s1 * c0 - c1 * s0                     # sin(theta_2 - theta_1) = -sin(theta_1 - theta_2)
    m10, m20, m21 = a0 * c0, a1 * c1, b10 * c10
    r0 = force + a0 * s0 * w0 + a1 * s1 * w1    # tau - h - G
    r1 = ag0 * s0 + b01 * s10 * w1
    r2 = ag1 * s1 - b10 * s10 * w0
    l10, l20 = m10 * inv_m0, m20 * inv_m0       # column 0 of L (D_0 = M_00)
    d1 = b00 - l10 * m10
    inv1 = 1.0 / d1
    m21 = m21 - l10 * m20
    l21 = m21 * inv1
    d2 = b11 - l20 * m20 - l21 * m21
    y1 = r1 - l10 * r0                          # L y = r (y_0 = r_0)
    t2 = (r2 - l20 * r0 - l21 * y1) / d2        # L^T qddot = D^-1 y
    t1 = y1 * inv1 - l21 * t2
    return r0 * inv_m0 - l10 * t1 - l20 * t2, t1, t2


@nb.njit(cache=True)
def _accelerations(e, force, a, b, inv_m0, gravity, M, cs, K, g):
    """Any number of poles: qddot of the state e = [q, qdot] [2(n+1)] into K[g, n+1:] by LDL^T of M(q)
    (only its lower triangle is formed; M [>= n+1, >= n+1] and cs [2, >= n] are work space, so the point
    loop allocates nothing). One cos/sin pair per pole; cos/sin(theta_i - theta_j) by the difference
    identities, the diagonal (cos 0 = 1, sin 0 = 0) left out."""
    n = a.shape[0]
    k = n + 1
    for i in range(n):
        th = e[1 + i]
        ci, si = np.cos(th), np.sin(th)  # one sincos
        cs[0, i] = ci
        cs[1, i] = si
    r0 = force
    for i in range(n):
        ci, si = cs[0, i], cs[1, i]
        wi = e[k + 1 + i] * e[k + 1 + i]
        M[1 + i, 0] = a[i] * ci
        M[1 + i, 1 + i] = b[i, i]
        r0 += a[i] * si * wi
        K[g, k + 1 + i] = a[i] * gravity * si
        for j in range(i):  # j < i: h_i += b_ij sin(q_i - q_j) w_j, h_j += b_ji sin(q_j - q_i) w_i
            cij = ci * cs[0, j] + si * cs[1, j]
            sij = si * cs[0, j] - ci * cs[1, j]
            M[1 + i, 1 + j] = b[i, j] * cij
            K[g, k + 1 + i] -= b[i, j] * sij * (e[k + 1 + j] * e[k + 1 + j])
            K[g, k + 1 + j] += b[j, i] * sij * wi
    K[g, k] = r0
    for j in range(k):  # right-looking LDL^T in place: L below the diagonal, 1 / D on it
        inv = inv_m0 if j == 0 else 1.0 / M[j, j]
        for i in range(j + 1, k):
            l = M[i, j] * inv
            for m in range(j + 1, i + 1):
                M[i, m] -= l * M[m, j]
        for i in range(j + 1, k):
            M[i, j] *= inv
        M[j, j] = inv
    for i in range(1, k):  # L y = r
        v = K[g, k + i]
        for j in range(i):
            v -= M[i, j] * K[g, k + j]
        K[g, k + i] = v
    for i in range(k - 1, -1, -1):  # L^T qddot = D^-1 y
        v = K[g, k + i] * M[i, i]
        for j in range(i + 1, k):
            v -= M[j, i] * K[g, k + j]
        K[g, k + i] = v


@nb.njit(cache=True)
def chain_step(x, u, a, b, total_mass, gravity, gear, force_limit, h, substeps, rk4):
    """:meth:`PoleChainParams.step` for a batch x [N, 2(n+1)], u [N, 1] at substep h (compiled).

    The point loop allocates nothing and, for one and two poles, passes no arrays to functions (numba
    reference-counts array arguments, which costs more than the maths here): these use the scalar closed
    forms :func:`_one_pole` / :func:`_two_poles`, about 2x (Euler) and 2.5-3x (RK4) faster than the
    general :func:`_accelerations` (measured), which serves more poles. Each integrator stage g evaluates
    the state ev and stores its derivative [qdot, qddot] in K[g]; semi-implicit Euler is one stage, RK4
    four."""
    N, dx = x.shape
    k = dx // 2
    n = k - 1
    out = np.empty((N, dx))
    work = np.empty((8 + k, max(dx, 1)))
    st, ev = work[0], work[1]   # the state at the start of the substep, the state a stage is evaluated at
    K = work[2:6]               # stage derivatives [qdot, qddot]
    M = work[6:6 + k]           # M(q) and its LDL^T (general loop)
    cs = work[6 + k:]           # cos, sin of the pole angles (general loop)
    hh, h6 = 0.5 * h, h / 6
    inv_m0 = 1.0 / total_mass
    a0 = a[0] if n >= 1 else 0.0
    a1 = a[1] if n >= 2 else 0.0
    ag0, ag1 = a0 * gravity, a1 * gravity
    b00 = b[0, 0] if n >= 1 else 0.0
    b01, b10, b11 = (b[0, 1], b[1, 0], b[1, 1]) if n >= 2 else (0.0, 0.0, 0.0)
    stages = 4 if rk4 else 1
    for p in range(N):
        force = gear * min(max(u[p, 0], -force_limit), force_limit)
        for i in range(dx):
            st[i] = x[p, i]
        for _ in range(substeps):
            for g in range(stages):
                if g == 0:
                    for i in range(dx):
                        ev[i] = st[i]
                else:  # RK4: q + h/2 k1, q + h/2 k2, q + h k3
                    w = hh if g < 3 else h
                    for i in range(dx):
                        ev[i] = st[i] + w * K[g - 1, i]
                if n == 1:
                    K[g, 2], K[g, 3] = _one_pole(ev[1], ev[3], force, a0, ag0, b00, inv_m0)
                elif n == 2:
                    K[g, 3], K[g, 4], K[g, 5] = _two_poles(ev[1], ev[2], ev[4], ev[5], force, a0, a1, ag0, ag1,
                                                           b00, b01, b10, b11, inv_m0)
                else:
                    _accelerations(ev, force, a, b, inv_m0, gravity, M, cs, K, g)
                for i in range(k):
                    K[g, i] = ev[k + i]
            if rk4:
                for i in range(dx):
                    st[i] = st[i] + h6 * (K[0, i] + 2 * K[1, i] + 2 * K[2, i] + K[3, i])
            else:  # semi-implicit Euler: velocity first, then position with the new velocity
                for i in range(k):
                    st[k + i] = st[k + i] + h * K[0, k + i]
                    st[i] = st[i] + h * st[k + i]
        for i in range(dx):
            out[p, i] = st[i]
    return out


@cache
def _compiled_step(a, b, total_mass, gravity, gear, force_limit, h, substeps, rk4):
    a_, b_ = np.array(a), np.array(b)

    @nb.njit(cache=True)
    def step(x, u):
        return chain_step(x, u, a_, b_, total_mass, gravity, gear, force_limit, h, substeps, rk4)

    return step


@nb.njit(cache=True)
def chain_features(x, u):
    """The cart-pole chains' cost features z = [x, (sin theta_i, cos theta_i)_i, qdot, u]: x [N, 2(n+1)],
    u [N, 1] -> [N, 3n + 3] (the cart-pole's and the double cart-pole's ``features``, compiled)."""
    N, dx = x.shape
    n = dx // 2 - 1
    out = np.empty((N, 3 * n + 3))
    for s in range(N):
        out[s, 0] = x[s, 0]
        for i in range(n):  # the angle read once: one sincos (a store to out between two reads of x prevents it)
            theta = x[s, 1 + i]
            out[s, 1 + 2 * i] = np.sin(theta)
            out[s, 2 + 2 * i] = np.cos(theta)
        for j in range(n + 1):
            out[s, 1 + 2 * n + j] = x[s, n + 1 + j]
        out[s, 3 * n + 2] = u[s, 0]
    return out


@nb.njit(cache=True)
def chain_terminal_features(x):
    """z_T = [x, (sin theta_i, cos theta_i)_i, qdot]: [N, 3n + 2] (compiled)."""
    N, dx = x.shape
    n = dx // 2 - 1
    out = np.empty((N, 3 * n + 2))
    for s in range(N):
        out[s, 0] = x[s, 0]
        for i in range(n):  # the angle read once: one sincos (a store to out between two reads of x prevents it)
            theta = x[s, 1 + i]
            out[s, 1 + 2 * i] = np.sin(theta)
            out[s, 2 + 2 * i] = np.cos(theta)
        for j in range(n + 1):
            out[s, 1 + 2 * n + j] = x[s, n + 1 + j]
    return out
