"""The planar (2-D) quadcopter: track a path with a 360 degree flip (the paper's MPC task).

A rigid box (1.6 m x 0.2667 m, density 5, as the original's Box2D body) with a
thruster at each end pushing along the body's up axis. One parameter object,
:class:`QuadcopterParams`, writes the closed form below, its Jacobian, the sensor
model and the URDF that :class:`~i2c_fg.plant.QuadcopterPlant` simulates, so
model and plant cannot drift apart.

| index | name | unit |
|---|---|---|
| 0 | p_x (horizontal position of the centre) | m |
| 1 | p_y (height of the centre, up) | m |
| 2 | psi (body angle, counter-clockwise, unwrapped) | rad |
| 3 | v_x | m/s |
| 4 | v_y | m/s |
| 5 | omega (psi rate) | rad/s |

Action: u = [u_1, u_2], the left and right thrusts [N], saturated to
ū = clip(u, 0, 30) inside the dynamics (the cost sees the commanded u).

Dynamics (source: Newton-Euler for a planar rigid body, with Box2D's angular
damping; m = 2.1333 kg, I = m (1.6^2 + 0.2667^2) / 12 = 0.4678 kg m^2, arm
l = 0.8 m, g = 9.81 m/s^2, damping c = 0.5 1/s). With F = ū_1 + ū_2, semi-implicit
Euler at dt = 0.1 s (velocities first, positions with the new velocities):

    v_x'   = v_x - dt F sin(psi) / m
    v_y'   = v_y + dt (F cos(psi) / m - g)
    omega' = (omega + dt l (ū_2 - ū_1) / I) / (1 + c dt)       (Box2D's implicit damping)
    [p_x', p_y', psi'] = [p_x, p_y, psi] + dt [v_x', v_y', omega']

Unlike the original's Box2D world there are no walls, ground or velocity caps;
:func:`episode_success` fails an episode that leaves the original world
[0, 20] x [0, 13.33] m. The Jacobian of the clip is taken as 1 strictly inside
(0, 30) and 0 elsewhere.

Start: x_0 = [5, 20/3, 0, 0, 0, 0], belief N(x_0, 1e-5 I). Process noise per step
Sigma_eta = diag(1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4).

Measurement (the ends of the body, e = (cos psi, sin psi), n = (-sin psi, cos psi)):

    y = [p - l e, p + l e, v - l omega n, v + l omega n] + zeta,   zeta ~ N(0, Sigma_zeta)

The original code read the right end's velocity as (v_x + l) - omega sin(psi),
(v_y + l) + omega cos(psi), a precedence slip (``v + l * omega * n`` written
without the product grouped) in its simulator and filter alike; here it is the
rigid-body velocity v + l omega n. Sigma_zeta is :data:`MEASUREMENT_NOISE`:
"low" = 1e-6 I_8, "high" = diag(1e-6, 1e-6, 5e-5, 5e-5, 1, 1, 1, 1) (the paper
describes the right position as masked; 5e-5 is what the original coded).

Reference (:func:`reference`, N = 100 points, s = i / (N - 1)):
p_x* = 5 + 10 s, p_y* = 20/3 + (10/3) sin(2 pi s), psi* = 0 for i < N/2 and
2 pi after (the flip), velocity and thrust targets 0. The task of horizon T has
stage targets z*_t = ref[min(t, N - 1)] on z = [x; u] and a terminal target
ref[min(T, N - 1)] on x (for T = 100 the reference's last state
[15, 20/3, 2 pi, 0, 0, 0]), the rule an MPC window uses (:func:`window_targets`).
Weights Q = diag(1e3, 1e3, 1e3, 1, 1, 1), R = diag(1e-3, 1e-3), Q_T = Q / 1e3.

Score (:func:`evaluation_cost`): sum_{t<T} (tau_t - z*_t)^T W (tau_t - z*_t) with
tau_t = [x_t; u_t], W = diag(1, 1, 1, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6).
Success (:func:`episode_success`): the flip is completed (psi reached
2 pi - 0.3 and ends within 0.3 rad of 2 pi), the centre stayed within
:data:`POSITION_TOL` = 1 m of the reference point at every step and inside the
world box. ``task.success(x_T)`` checks the end only: psi_T within 0.3 of the
terminal target's angle and p_T within 1 m of its position.

Recommended planning settings (the original's MPC configuration): cubature
moment matching, alpha = 1 before calibration, a control prior around hover,
mu_u = m g / 2 = 10.46 N per thruster with Sigma_u = 0.01 I
(:data:`SIGMA_U`, :func:`control_prior`); MPC window H = 10, 2 sweeps per step,
25 warm-start iterations (:data:`MPC`). For planning the whole horizon at once
(no MPC, no filter) the task's settings add the closed-form alpha update and the
expert controller for 600 iterations: measured on the model with process noise,
50 rollouts, score 10th / 50th / 90th percentiles 30.4 / 32.2 / 38.0, 94 % of
episodes successful, 15 s (after 300 iterations 35.5 / 41.6 / 65.9, 56 %; the
open-loop controller after 300: 55 / 141 / 410, 4 %). The largest position
error of those plans is at the flip (0.7 - 0.9 m).

Example::

    import numpy as np
    import i2c_fg as i2c
    from i2c_fg.tasks import quadcopter

    task = i2c.tasks.make("quadcopter", noise="low")
    hover = np.full((1, 2), quadcopter.PARAMS.hover_thrust)
    x = task.x0.mean[None]
    for t in range(task.horizon):
        x = task.transition(x, hover, t)          # stays level at x_0
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache, partial
from types import MappingProxyType

import numba as nb
import numpy as np

from .. import _checks
from ..gaussian import Gaussian
from ..policy import LinearGaussianPolicy
from ..problem import FunctionDynamics, MeasurementModel, QuadraticCost, Settings, Task

Array = np.ndarray


@dataclass(frozen=True)
class QuadcopterParams:
    """Physical and numerical parameters of the planar quadcopter.

    mass m [kg]; arm l [m] (thrusters at -/+ l along the body axis); gravity g [m/s^2];
    dt [s]; angular_damping c [1/s] (Box2D form omega' = omega_pred / (1 + c dt));
    thrust_limits (low, high) [N] per thruster; box (length, height, depth) [m] of the
    uniform body: it gives the inertia and the drawing. One integration step per dt.
    """

    mass: float = 2.1333
    arm: float = 0.8
    gravity: float = 9.81
    dt: float = 0.1
    angular_damping: float = 0.5
    thrust_limits: tuple[float, float] = (0.0, 30.0)
    box: tuple[float, float, float] = (1.6, 0.2667, 0.2)

    def __post_init__(self) -> None:
        values = (self.mass, self.arm, self.gravity, self.dt, *self.box)
        if len(self.box) != 3 or not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"mass, arm, gravity, dt and the three box sizes must be finite and > 0, got {values}")
        if not (np.isfinite(self.angular_damping) and self.angular_damping >= 0):
            raise ValueError(f"angular_damping must be finite and >= 0, got {self.angular_damping!r}")
        low, high = self.thrust_limits
        if not (np.isfinite(low) and np.isfinite(high) and low < high):
            raise ValueError(f"thrust_limits must be finite (low, high) with low < high, got {self.thrust_limits!r}")

    # ---- derived constants -----------------------------------------------------------------
    @property
    def inertia(self) -> float:
        """I = m (length^2 + height^2) / 12, the uniform box about its centre."""
        return self.mass * (self.box[0] ** 2 + self.box[1] ** 2) / 12.0

    @property
    def hover_thrust(self) -> float:
        """m g / 2: each thruster's share of the weight."""
        return 0.5 * self.mass * self.gravity

    @property
    def dim_x(self) -> int:
        return 6

    # ---- the closed form, batched ------------------------------------------------------------
    def saturate(self, u: Array) -> Array:
        """ū = clip(u, low, high) for thrusts u [N, 2]."""
        return np.clip(u, self.thrust_limits[0], self.thrust_limits[1])

    def velocities(self, x: Array, u: Array) -> Array:
        """The new velocities [v_x', v_y', omega'] [N, 3] of states x [N, 6] under thrusts u [N, 2]."""
        dt, m = self.dt, self.mass
        ub = self.saturate(u)
        F = ub[:, 0] + ub[:, 1]
        psi = x[:, 2]
        vx = x[:, 3] - dt * F * np.sin(psi) / m
        vy = x[:, 4] + dt * (F * np.cos(psi) / m - self.gravity)
        omega = (x[:, 5] + dt * self.arm * (ub[:, 1] - ub[:, 0]) / self.inertia) / (1.0 + self.angular_damping * dt)
        return np.stack([vx, vy, omega], axis=1)

    def step(self, x: Array, u: Array) -> Array:
        """One semi-implicit Euler step: x [N, 6], u [N, 2] -> [N, 6]."""
        v = self.velocities(x, u)
        return np.concatenate([x[:, :3] + self.dt * v, v], axis=1)

    def compiled_step(self):
        """:meth:`step` as a numba function f(x [N, 6], u [N, 2]) -> [N, 6] with these parameters as constants
        (the same arithmetic; for the compiled E-step sweep; cached per parameters)."""
        low, high = self.thrust_limits
        return _compiled_step(self.dt, self.mass, self.gravity, self.arm, self.inertia, self.angular_damping,
                              float(low), float(high))

    def jacobian(self, x: Array, u: Array) -> Array:
        """d step / d[x, u]: [N, 6, 8] (the clip's derivative is 1 strictly inside the limits, else 0)."""
        dt, m, l, I = self.dt, self.mass, self.arm, self.inertia
        damp = 1.0 / (1.0 + self.angular_damping * dt)
        low, high = self.thrust_limits
        active = ((u > low) & (u < high)).astype(np.float64)  # d ū / d u, [N, 2]
        ub = self.saturate(u)
        F = ub[:, 0] + ub[:, 1]
        s, c = np.sin(x[:, 2]), np.cos(x[:, 2])
        N = x.shape[0]
        Jv = np.zeros((N, 3, 8))  # rows v_x', v_y', omega' against [p_x, p_y, psi, v_x, v_y, omega, u_1, u_2]
        Jv[:, 0, 2] = -dt * F * c / m
        Jv[:, 0, 3] = 1.0
        Jv[:, 0, 6:] = -dt * s[:, None] / m * active
        Jv[:, 1, 2] = -dt * F * s / m
        Jv[:, 1, 4] = 1.0
        Jv[:, 1, 6:] = dt * c[:, None] / m * active
        Jv[:, 2, 5] = damp
        Jv[:, 2, 6:] = damp * dt * l / I * np.array([-1.0, 1.0]) * active
        J = np.empty((N, 6, 8))
        J[:, :3] = dt * Jv
        J[:, :3, :3] += np.eye(3)
        J[:, 3:] = Jv
        return J

    # ---- the sensor ------------------------------------------------------------------------
    def measurement(self, x: Array) -> Array:
        """y = [p - l e, p + l e, v - l omega n, v + l omega n]: x [N, 6] -> [N, 8] (corrected right-end velocity)."""
        l = self.arm
        e = np.stack([np.cos(x[:, 2]), np.sin(x[:, 2])], axis=1)
        n = np.stack([-e[:, 1], e[:, 0]], axis=1)
        p, v, lw = x[:, 0:2], x[:, 3:5], l * x[:, 5:6]
        return np.concatenate([p - l * e, p + l * e, v - lw * n, v + lw * n], axis=1)

    def measurement_jacobian(self, x: Array) -> Array:
        """d y / d x: [N, 8, 6]."""
        l = self.arm
        e = np.stack([np.cos(x[:, 2]), np.sin(x[:, 2])], axis=1)
        n = np.stack([-e[:, 1], e[:, 0]], axis=1)
        w = x[:, 5:6]
        J = np.zeros((x.shape[0], 8, 6))
        eye = np.eye(2)
        for k, sign in ((0, -1.0), (1, 1.0)):  # left end, right end
            pos, vel = slice(2 * k, 2 * k + 2), slice(4 + 2 * k, 6 + 2 * k)
            J[:, pos, 0:2] = eye
            J[:, pos, 2] = sign * l * n              # d e / d psi = n
            J[:, vel, 3:5] = eye
            J[:, vel, 2] = -sign * l * w * e          # d n / d psi = -e
            J[:, vel, 5] = sign * l * n
        return J

    # ---- the plant's view ---------------------------------------------------------------------
    def joint_forces(self, x: Array, u: Array) -> Array:
        """Generalised forces [N, 3] on the joints (x, z, psi) that make PyBullet's step equal :meth:`step`.

        [-F sin psi, F cos psi, l (ū_2 - ū_1) - c I omega'], with omega' from the model: a semi-implicit
        step omega' = omega + dt (l (ū_2 - ū_1) - c I omega') / I is exactly the damped form above.
        Gravity is left to the simulator.
        """
        ub = self.saturate(u)
        F = ub[:, 0] + ub[:, 1]
        omega_next = self.velocities(x, u)[:, 2]
        torque = self.arm * (ub[:, 1] - ub[:, 0]) - self.angular_damping * self.inertia * omega_next
        return np.stack([-F * np.sin(x[:, 2]), F * np.cos(x[:, 2]), torque], axis=1)

    def urdf(self) -> str:
        """Planar URDF: fixed base, prismatic x, prismatic z, a joint about (0, -1, 0) (angle = psi);
        massless intermediate links, the body's inertia from these parameters, no collision shapes; two massless
        links fixed at the thrusters (-/+ l, 0, 0) in the body frame mark the sensor's points."""
        def inertial(mass: float, iyy: float, other: float) -> str:
            return (f'<inertial><origin xyz="0 0 0"/><mass value="{mass:.17g}"/><inertia ixx="{other:.17g}" '
                    f'ixy="0" ixz="0" iyy="{iyy:.17g}" iyz="0" izz="{other:.17g}"/></inertial>')

        length, height, depth = self.box
        I = self.inertia
        I_other = self.mass * (length**2 + depth**2) / 12.0  # about z; any positive value: the body only turns about y
        limit = '<limit lower="-1e6" upper="1e6" effort="1e9" velocity="1e9"/>'
        pad = f'<box size="{0.1 * length:.17g} {1.2 * depth:.17g} {0.6 * height:.17g}"/>'
        body = (f'<link name="body">{inertial(self.mass, I, I_other)}'
                f'<visual><geometry><box size="{length:.17g} {depth:.17g} {height:.17g}"/></geometry>'
                '<material name="body"><color rgba="0.2 0.4 0.8 1"/></material></visual>'
                f'<visual><origin xyz="{-self.arm:.17g} 0 {0.5 * height:.17g}"/><geometry>{pad}</geometry>'
                '<material name="left"><color rgba="0.9 0.3 0.1 1"/></material></visual>'
                f'<visual><origin xyz="{self.arm:.17g} 0 {0.5 * height:.17g}"/><geometry>{pad}</geometry>'
                '<material name="right"><color rgba="0.1 0.7 0.2 1"/></material></visual></link>')
        massless = inertial(0.0, 0.0, 0.0)
        # the original's world box [0, 20] x [0, 13.33] m, drawn only (no collisions anywhere)
        frame = "".join(f'<visual><origin xyz="{x:.17g} 0 {z:.17g}"/><geometry><box size="{sx:.17g} 0.05 {sz:.17g}"/>'
                        '</geometry><material name="frame"><color rgba="0.6 0.6 0.6 1"/></material></visual>'
                        for x, z, sx, sz in ((10.0, 0.0, 20.0, 0.05), (0.0, 20 / 3, 0.05, 40 / 3),
                                             (20.0, 20 / 3, 0.05, 40 / 3)))
        links = [f'<link name="world">{frame}</link>', f'<link name="slider_x">{massless}</link>',
                 f'<link name="slider_z">{massless}</link>', body,
                 f'<link name="left_end">{massless}</link>', f'<link name="right_end">{massless}</link>']
        joints = [f'<joint name="x" type="prismatic"><parent link="world"/><child link="slider_x"/>'
                  f'<axis xyz="1 0 0"/>{limit}</joint>',
                  f'<joint name="z" type="prismatic"><parent link="slider_x"/><child link="slider_z"/>'
                  f'<axis xyz="0 0 1"/>{limit}</joint>',
                  # URDF "continuous" = a revolute joint without limits; about -y the angle turns x towards +z
                  '<joint name="psi" type="continuous"><parent link="slider_z"/><child link="body"/>'
                  '<axis xyz="0 -1 0"/></joint>',
                  # sensor frames at the thrusters, fixed to the body
                  f'<joint name="left_mount" type="fixed"><parent link="body"/><child link="left_end"/>'
                  f'<origin xyz="{-self.arm:.17g} 0 0"/></joint>',
                  f'<joint name="right_mount" type="fixed"><parent link="body"/><child link="right_end"/>'
                  f'<origin xyz="{self.arm:.17g} 0 0"/></joint>']
        return '<?xml version="1.0"?>\n<robot name="quadcopter_2d">' + "".join(links + joints) + "</robot>\n"


@nb.njit(cache=True)
def _step(x, u, dt, m, gravity, arm, inertia, damping, low, high):
    """:meth:`QuadcopterParams.step` for one batch, point by point (compiled)."""
    out = np.empty((x.shape[0], 6))
    for n in range(x.shape[0]):
        u0, u1 = min(max(u[n, 0], low), high), min(max(u[n, 1], low), high)
        F = u0 + u1
        psi = x[n, 2]
        vx = x[n, 3] - dt * F * np.sin(psi) / m
        vy = x[n, 4] + dt * (F * np.cos(psi) / m - gravity)
        omega = (x[n, 5] + dt * arm * (u1 - u0) / inertia) / (1.0 + damping * dt)
        out[n, 0] = x[n, 0] + dt * vx
        out[n, 1] = x[n, 1] + dt * vy
        out[n, 2] = x[n, 2] + dt * omega
        out[n, 3] = vx
        out[n, 4] = vy
        out[n, 5] = omega
    return out


@cache
def _compiled_step(dt, m, gravity, arm, inertia, damping, low, high):
    @nb.njit(cache=True)
    def step(x, u):
        return _step(x, u, dt, m, gravity, arm, inertia, damping, low, high)

    return step


def _frozen(array: Array) -> Array:
    array.setflags(write=False)
    return array


PARAMS = QuadcopterParams()

#: Sigma_eta per step, [6, 6].
PROCESS_NOISE = _frozen(np.diag([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4]))
#: Sigma_zeta [8, 8] of the end-point sensor, by level.
MEASUREMENT_NOISE = MappingProxyType({
    "low": _frozen(1e-6 * np.eye(8)),
    "high": _frozen(np.diag([1e-6, 1e-6, 5e-5, 5e-5, 1.0, 1.0, 1.0, 1.0])),
})

X0 = _frozen(np.array([5.0, 20.0 / 3.0, 0.0, 0.0, 0.0, 0.0]))
X0_COV = 1e-5
REFERENCE_STEPS = 100
Q = _frozen(np.diag([1e3, 1e3, 1e3, 1.0, 1.0, 1.0]))
R = _frozen(np.diag([1e-3, 1e-3]))
Q_TERMINAL = _frozen(Q / 1e3)
#: Evaluation weight on tau = [x; u].
W = _frozen(np.diag([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6]))
#: The original's world box [0, 20] x [0, 13.33] m (Box2D walls, absent here): (low, high).
WORLD = (_frozen(np.array([0.0, 0.0])), _frozen(np.array([20.0, 40.0 / 3.0])))
#: Largest distance [m] of the centre from the reference point tolerated at any step.
POSITION_TOL = 1.0
#: Angle tolerance [rad] of the flip (psi must pass 2 pi - ANGLE_TOL and end within ANGLE_TOL of 2 pi).
ANGLE_TOL = 0.3

#: Recommended planning settings: cubature, alpha = 1 before calibration, Sigma_u around hover.
INFERENCE = "cubature"
ALPHA = 1.0
SIGMA_U = 0.01
#: MPC (the original research code's configuration): window H, sweeps per step, warm-start EM iterations.
MPC = MappingProxyType({"window": 10, "sweeps": 2, "warm_start": 25})


def measurement(x: Array, params: QuadcopterParams = PARAMS) -> Array:
    """End positions and velocities y = g(x): x [N, 6] -> [N, 8] (see the module docstring)."""
    return params.measurement(x)


def measurement_jacobian(x: Array, params: QuadcopterParams = PARAMS) -> Array:
    """d g / d x: [N, 8, 6]."""
    return params.measurement_jacobian(x)


def reference(N: int = REFERENCE_STEPS) -> Array:
    """The path with the flip, z*_i = [p_x*, p_y*, psi*, 0, 0, 0, 0, 0] for i = 0..N-1: [N, 8]."""
    N = _checks.positive_int("N", N, minimum=2)
    i = np.arange(N)
    s = i / (N - 1)
    ref = np.zeros((N, 8))
    ref[:, 0] = 5.0 + 10.0 * s
    ref[:, 1] = 20.0 / 3.0 + 10.0 / 3.0 * np.sin(2.0 * np.pi * s)
    ref[:, 2] = np.where(i < N // 2, 0.0, 2.0 * np.pi)
    return ref


def window_targets(start: int, horizon: int, ref: Array | None = None) -> tuple[Array, Array]:
    """Targets of the window starting at step ``start``: stage z* [horizon, 8] = ref[min(start + j, N-1)],
    terminal x* [6] = ref[min(start + horizon, N-1), :6]. ref: [N, 8], default :func:`reference`."""
    start = _checks.positive_int("start", start, minimum=0)
    horizon = _checks.positive_int("horizon", horizon)
    ref = reference() if ref is None else _checks.as_float_array("ref", ref)
    if ref.ndim != 2 or ref.shape[1] != 8:
        raise ValueError(f"ref must have shape [N, 8], got shape {list(ref.shape)}")
    last = ref.shape[0] - 1
    stage = ref[np.minimum(start + np.arange(horizon), last)]
    return stage, ref[min(start + horizon, last), :6].copy()


def control_prior(horizon: int, params: QuadcopterParams = PARAMS, sigma_u: float = SIGMA_U) -> LinearGaussianPolicy:
    """Open-loop prior N(m g / 2 [1, 1], sigma_u I) at every step."""
    mean = np.full((horizon, 2), params.hover_thrust)
    return LinearGaussianPolicy.open_loop(mean, sigma_u * np.eye(2), horizon, 6)


def evaluation_cost(states: Array, actions: Array, ref: Array | None = None) -> Array | float:
    """The paper's score sum_{t<T} (tau_t - z*_t)^T W (tau_t - z*_t), tau_t = [x_t; u_t].

    states: [T+1, 6] or [T, 6] (or batched [N, ., 6]); actions: [T, 2] (or [N, T, 2]), the applied
    thrusts; ref: [>= T, 8], default :func:`reference`. Returns a float (or [N]).
    """
    x = _checks.as_float_array("states", states)
    u = _checks.as_float_array("actions", actions)
    if u.ndim not in (2, 3) or u.shape[-1] != 2:
        raise ValueError(f"actions must have shape [T, 2] or [N, T, 2], got shape {list(u.shape)}")
    T = u.shape[-2]
    if x.ndim != u.ndim or x.shape[-1] != 6 or x.shape[-2] < T or x.shape[:-2] != u.shape[:-2]:
        raise ValueError(f"states must have shape [{T} or {T + 1}, 6] (batched like actions {list(u.shape)}), "
                         f"got shape {list(x.shape)}")
    ref = reference() if ref is None else _checks.as_float_array("ref", ref)
    if ref.ndim != 2 or ref.shape[1] != 8 or ref.shape[0] < T:
        raise ValueError(f"ref must have shape [>= {T}, 8], got shape {list(ref.shape)}")
    e = np.concatenate([x[..., :T, :], u], axis=-1) - ref[:T]
    total = np.einsum("...ti,ij,...tj->...", e, W, e)
    return float(total) if total.ndim == 0 else total


def episode_success(states: Array, ref: Array | None = None) -> bool:
    """Flip completed and position tracked, over a whole episode states [T+1, 6].

    max_t psi_t >= 2 pi - ANGLE_TOL and |psi_T - 2 pi| <= ANGLE_TOL; ||p_t - p*_min(t, N-1)|| <= POSITION_TOL
    and p_t inside :data:`WORLD` at every step. ref: [N, 8], default :func:`reference`.
    """
    x = _checks.as_float_array("states", states)
    if x.ndim != 2 or x.shape[1] != 6 or x.shape[0] < 2:
        raise ValueError(f"states must have shape [T+1, 6] with T >= 1, got shape {list(x.shape)}")
    ref = reference() if ref is None else _checks.as_float_array("ref", ref)
    if ref.ndim != 2 or ref.shape[1] != 8:
        raise ValueError(f"ref must have shape [N, 8], got shape {list(ref.shape)}")
    p_ref = ref[np.minimum(np.arange(x.shape[0]), ref.shape[0] - 1), :2]
    psi = x[:, 2]
    flipped = psi.max() >= 2.0 * np.pi - ANGLE_TOL and abs(psi[-1] - 2.0 * np.pi) <= ANGLE_TOL
    tracked = np.linalg.norm(x[:, :2] - p_ref, axis=1).max() <= POSITION_TOL
    inside = np.all((x[:, :2] >= WORLD[0]) & (x[:, :2] <= WORLD[1]))
    return bool(flipped and tracked and inside)


def _terminal_success(x: Array, target: Array) -> bool:
    """psi_T within ANGLE_TOL of the terminal target's angle and p_T within POSITION_TOL of its position."""
    return bool(abs(x[2] - target[2]) <= ANGLE_TOL and np.linalg.norm(x[:2] - target[:2]) <= POSITION_TOL)


def make(horizon: int = 100, noise: str = "low", params: QuadcopterParams = PARAMS) -> Task:
    """The quadcopter task of ``horizon`` steps from the start of the reference.

    noise: the sensor noise level, "low" or "high" (Sigma_zeta for state estimation; the process noise is
    :data:`PROCESS_NOISE` either way). params: the physical parameters.
    """
    horizon = _checks.positive_int("horizon", horizon)
    if noise not in MEASUREMENT_NOISE:
        raise ValueError(f"noise must be one of {sorted(MEASUREMENT_NOISE)}, got {noise!r}")
    if not isinstance(params, QuadcopterParams):
        raise ValueError(f"params must be a QuadcopterParams, got {type(params).__name__}")
    dynamics = FunctionDynamics(params.compiled_step(), 6, 2, noise_cov=PROCESS_NOISE, jacobian=params.jacobian)
    stage, terminal = window_targets(0, horizon)
    weight = np.zeros((8, 8))
    weight[:6, :6], weight[6:, 6:] = Q, R
    cost = QuadraticCost(stage, weight, terminal_target=terminal, terminal_weight=Q_TERMINAL)
    settings = Settings(inference=INFERENCE, alpha=ALPHA, alpha_update="closed_form", controller="expert",
                        iterations=600, control_prior=control_prior(horizon, params))
    sensor = MeasurementModel(partial(measurement, params=params), 8, MEASUREMENT_NOISE[noise],
                              jacobian=partial(measurement_jacobian, params=params))
    low, high = params.thrust_limits
    return Task(dynamics, cost, Gaussian(X0, X0_COV * np.eye(6)), horizon, name="quadcopter", settings=settings,
                action_limits=(np.full(2, low), np.full(2, high)), dt=params.dt, params=params,
                success=partial(_terminal_success, target=terminal),
                state_names=("p_x [m]", "p_y [m]", "psi [rad]", "v_x [m/s]", "v_y [m/s]", "omega [rad/s]"),
                action_names=("left thrust [N]", "right thrust [N]"), measurement=sensor)
