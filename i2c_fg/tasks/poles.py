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

@nb.njit(cache=True)
def _accelerations(q, qd, force, a, b, total_mass, gravity, M, rhs):
    """qddot of one state (q, qdot [n+1]) under cart force ``force`` into ``rhs`` [n+1]: M(q) qddot =
    tau - h - G by Cholesky (M [n+1, n+1] is work space: allocation-free, it runs per point and step)."""
    n = a.shape[0]
    k = n + 1
    M[0, 0] = total_mass
    rhs[0] = force
    for i in range(n):
        ci, si = np.cos(q[1 + i]), np.sin(q[1 + i])
        M[0, 1 + i] = M[1 + i, 0] = a[i] * ci
        rhs[0] += a[i] * si * qd[1 + i] ** 2
        s = 0.0
        for j in range(n):
            M[1 + i, 1 + j] = b[i, j] * np.cos(q[1 + i] - q[1 + j])
            s += b[i, j] * np.sin(q[1 + i] - q[1 + j]) * qd[1 + j] ** 2
        rhs[1 + i] = -s + a[i] * gravity * si
    for j in range(k):  # Cholesky in place (M is symmetric positive definite)
        for p in range(j):
            M[j, j] -= M[j, p] ** 2
        M[j, j] = np.sqrt(M[j, j])
        for i in range(j + 1, k):
            for p in range(j):
                M[i, j] -= M[i, p] * M[j, p]
            M[i, j] /= M[j, j]
    for i in range(k):
        for p in range(i):
            rhs[i] -= M[i, p] * rhs[p]
        rhs[i] /= M[i, i]
    for i in range(k - 1, -1, -1):
        for p in range(i + 1, k):
            rhs[i] -= M[p, i] * rhs[p]
        rhs[i] /= M[i, i]


@nb.njit(cache=True)
def chain_step(x, u, a, b, total_mass, gravity, gear, force_limit, h, substeps, rk4):
    """:meth:`PoleChainParams.step` for a batch x [N, 2(n+1)], u [N, 1] at substep h (compiled)."""
    N, dx = x.shape
    k = dx // 2
    out = np.empty((N, dx))
    M = np.empty((k, k))
    work = np.empty((11, k))  # q, qd, and RK4's stages
    q, qd, acc = work[0], work[1], work[2]
    for s in range(N):
        force = gear * min(max(u[s, 0], -force_limit), force_limit)
        for i in range(k):
            q[i] = x[s, i]
            qd[i] = x[s, k + i]
        for _ in range(substeps):
            if not rk4:
                _accelerations(q, qd, force, a, b, total_mass, gravity, M, acc)
                for i in range(k):
                    qd[i] = qd[i] + h * acc[i]
                    q[i] = q[i] + h * qd[i]
            else:
                a1, a2, a3, a4 = work[3], work[4], work[5], work[6]
                q2, qd2, q3, qd3 = work[7], work[8], work[9], work[10]
                _accelerations(q, qd, force, a, b, total_mass, gravity, M, a1)
                for i in range(k):
                    q2[i], qd2[i] = q[i] + 0.5 * h * qd[i], qd[i] + 0.5 * h * a1[i]
                _accelerations(q2, qd2, force, a, b, total_mass, gravity, M, a2)
                for i in range(k):
                    q3[i], qd3[i] = q[i] + 0.5 * h * qd2[i], qd[i] + 0.5 * h * a2[i]
                _accelerations(q3, qd3, force, a, b, total_mass, gravity, M, a3)
                for i in range(k):  # q4, qd4 overwrite q2, qd2 (no longer needed after the sum below)
                    q2[i], qd2[i] = q[i] + h * qd3[i], qd[i] + h * a3[i]
                _accelerations(q2, qd2, force, a, b, total_mass, gravity, M, a4)
                for i in range(k):
                    q[i] = q[i] + h / 6 * (qd[i] + 2 * (qd[i] + 0.5 * h * a1[i]) + 2 * qd3[i] + qd2[i])
                    qd[i] = qd[i] + h / 6 * (a1[i] + 2 * a2[i] + 2 * a3[i] + a4[i])
        for i in range(k):
            out[s, i] = q[i]
            out[s, k + i] = qd[i]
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
        for i in range(n):
            out[s, 1 + 2 * i] = np.sin(x[s, 1 + i])
            out[s, 2 + 2 * i] = np.cos(x[s, 1 + i])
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
        for i in range(n):
            out[s, 1 + 2 * i] = np.sin(x[s, 1 + i])
            out[s, 2 + 2 * i] = np.cos(x[s, 1 + i])
        for j in range(n + 1):
            out[s, 1 + 2 * n + j] = x[s, n + 1 + j]
    return out
