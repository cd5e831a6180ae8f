"""Plants: the simulated systems a policy is scored on.

A plant has ``reset(x0)``, ``step(u) -> x``, ``state`` and ``render() -> RGB array``.
:class:`PyBulletPlant` simulates a URDF written from a task's parameter object
in its own DIRECT (headless) client, configured so that PyBullet integrates the
same equations as the model: joint motors off, link and joint damping off, the
joint velocity clamp raised, inertias from the file, gravity set, the cart
force applied by torque control every step, ``numSubSteps`` semi-implicit
Euler substeps. A client must not be shared between threads (PyBullet never
releases the GIL); each plant owns one and closes it with ``close()``.

:class:`QuadcopterPlant` does the same for the planar quadcopter
(:class:`~i2c_fg.tasks.quadcopter.QuadcopterParams`): three joints (x, z, psi)
driven by the generalised forces of the thrusts and the exact damping torque.
:func:`make_plant` builds the plant of a task from the type of its parameter object.
"""

from __future__ import annotations

import importlib
import os
import tempfile
from typing import Protocol

import numpy as np

from .tasks.poles import PoleChainParams
from .tasks.quadcopter import QuadcopterParams


def _quiet_import(name: str):
    """Import a module whose C extension prints a banner to stderr at load (pybullet prints its build
    time), with file descriptor 2 pointed at /dev/null meanwhile, so command-line errors stay one line."""
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            return importlib.import_module(name)
    finally:
        os.dup2(saved, 2)
        os.close(saved)


pybullet = _quiet_import("pybullet")


def _load(urdf: str) -> tuple[int, int]:
    """A new DIRECT client with the URDF loaded on a fixed base, inertias from the file."""
    client = pybullet.connect(pybullet.DIRECT)
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
        f.write(urdf)
        path = f.name
    try:
        body = pybullet.loadURDF(path, useFixedBase=True, flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                 physicsClientId=client)
    finally:
        os.unlink(path)
    return client, body


class Plant(Protocol):
    def reset(self, x0: np.ndarray) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> np.ndarray: ...

    @property
    def state(self) -> np.ndarray: ...

    def render(self) -> np.ndarray: ...


class _Client:
    """Owns one PyBullet DIRECT client (``self.client``) and closes it once."""

    client: int | None = None

    def close(self) -> None:
        if self.client is not None and pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)
        self.client = None

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order
        try:
            self.close()
        except Exception:
            pass


class PyBulletPlant(_Client):
    """A cart-pole chain (PoleChainParams) in PyBullet.

    motors_off / damping_off: apply the configuration that makes the plant match the
    closed form (turn them off only to show what PyBullet does by default).
    """

    def __init__(self, params, motors_off: bool = True, damping_off: bool = True) -> None:
        self.params = params
        self.client, self.body = _load(params.urdf())
        c = self.client
        pybullet.setGravity(0, 0, -params.gravity, physicsClientId=c)
        pybullet.setPhysicsEngineParameter(fixedTimeStep=params.dt, numSubSteps=params.substeps, physicsClientId=c)
        self.joints = list(range(pybullet.getNumJoints(self.body, physicsClientId=c)))
        for j in self.joints:
            if motors_off:
                pybullet.setJointMotorControl2(self.body, j, pybullet.VELOCITY_CONTROL, force=0.0, physicsClientId=c)
            if damping_off:
                pybullet.changeDynamics(self.body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                                        physicsClientId=c)
            pybullet.changeDynamics(self.body, j, maxJointVelocity=1e4, physicsClientId=c)
        self.reset(np.zeros(params.dim_x))

    def reset(self, x0: np.ndarray) -> np.ndarray:
        q, qd = self.params.to_joint(np.asarray(x0, dtype=float))
        for j in self.joints:
            pybullet.resetJointState(self.body, j, float(q[j]), float(qd[j]), physicsClientId=self.client)
        return self.state

    @property
    def state(self) -> np.ndarray:
        states = pybullet.getJointStates(self.body, self.joints, physicsClientId=self.client)
        return self.params.from_joint([s[0] for s in states], [s[1] for s in states])

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply command u [1] (saturated and geared as in the model) for one control step."""
        force = float(self.params.force(np.asarray(u, dtype=float).reshape(1, 1))[0])
        pybullet.setJointMotorControl2(self.body, 0, pybullet.TORQUE_CONTROL, force=force,
                                       physicsClientId=self.client)
        pybullet.stepSimulation(physicsClientId=self.client)
        return self.state

    def mass_matrix(self, x: np.ndarray) -> np.ndarray:
        """PyBullet's joint-space mass matrix at state x (relative pole coordinates)."""
        q, _ = self.params.to_joint(x)
        return np.array(pybullet.calculateMassMatrix(self.body, [float(v) for v in q], physicsClientId=self.client))

    def inverse_dynamics(self, x: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Joint forces for joint accelerations qdd at state x (relative coordinates)."""
        q, qd = self.params.to_joint(x)
        return np.array(pybullet.calculateInverseDynamics(self.body, [float(v) for v in q], [float(v) for v in qd],
                                                          [float(v) for v in qdd], physicsClientId=self.client))

    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """An RGB image [height, width, 3] from a fixed side camera (ER_TINY_RENDERER, headless)."""
        reach = sum(self.params.pole_lengths)
        cart_x = float(self.state[0])  # the camera follows the cart along the rail
        view = pybullet.computeViewMatrix(cameraEyePosition=[cart_x, -2.2 * reach - 0.5, 0.1],
                                          cameraTargetPosition=[cart_x, 0.0, 0.1], cameraUpVector=[0, 0, 1],
                                          physicsClientId=self.client)
        proj = pybullet.computeProjectionMatrixFOV(fov=45, aspect=width / height, nearVal=0.05, farVal=20,
                                                   physicsClientId=self.client)
        _, _, rgba, _, _ = pybullet.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER,
                                                   physicsClientId=self.client)
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3]



class PyBulletDynamics:
    """Model dynamics from PyBullet's rigid-body algorithms, for any URDF of a cart-pole chain.

        qddot = M(q)^-1 (tau - b(q, qdot)),   M from calculateMassMatrix,
        b = calculateInverseDynamics(q, qdot, 0) (Coriolis, centrifugal and gravity terms)

    integrated like the closed form (semi-implicit Euler at dt / substeps). It is a
    drop-in for the closed form (``FunctionDynamics(PyBulletDynamics(params), dx, 1)``),
    for systems whose equations one would rather not derive; it evaluates point by point
    (tens of thousands of evaluations per second against millions for batched numpy),
    so it suits tests, linearisation and cubature, not large Gauss-Hermite grids.

    params: a parameter object with urdf(), to_joint, from_joint, force, dt, substeps
    (e.g. PoleChainParams); urdf: optional URDF text to use instead of params.urdf().
    """

    def __init__(self, params, urdf: str | None = None) -> None:
        self.params = params
        self.client, self.body = _load(params.urdf() if urdf is None else urdf)
        pybullet.setGravity(0, 0, -params.gravity, physicsClientId=self.client)
        self.joints = pybullet.getNumJoints(self.body, physicsClientId=self.client)
        self.zeros = [0.0] * self.joints

    def accelerations(self, x: np.ndarray, force: float) -> np.ndarray:
        """Absolute-coordinate accelerations at one state x [dx] under a cart force."""
        q, qd = self.params.to_joint(x)
        q, qd = [float(v) for v in q], [float(v) for v in qd]  # lists: numpy arrays crash these calls
        M = np.array(pybullet.calculateMassMatrix(self.body, q, physicsClientId=self.client))
        bias = np.array(pybullet.calculateInverseDynamics(self.body, q, qd, self.zeros, physicsClientId=self.client))
        tau = -bias
        tau[0] += force
        qdd = np.linalg.solve(M, tau)
        return self.params.from_joint(np.zeros_like(qdd), qdd)[qdd.shape[0]:]  # relative -> absolute rates

    def __call__(self, x: np.ndarray, u: np.ndarray, t: int = 0) -> np.ndarray:
        """Batched one control step, x [N, dx], u [N, 1] -> [N, dx] (a loop over points)."""
        k = x.shape[1] // 2
        forces = self.params.force(u)
        h = self.params.dt / self.params.substeps
        out = np.empty_like(x)
        for n in range(x.shape[0]):
            q, qd = x[n, :k].copy(), x[n, k:].copy()
            for _ in range(self.params.substeps):
                qd = qd + h * self.accelerations(np.concatenate([q, qd]), forces[n])
                q = q + h * qd
            out[n] = np.concatenate([q, qd])
        return out

    def close(self) -> None:
        if self.client is not None and pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)
        self.client = None


class QuadcopterPlant(_Client):
    """The planar quadcopter (QuadcopterParams) in PyBullet.

    Joints x (prismatic), z (prismatic) and psi (about -y), so the joint state is the task's
    state [p_x, p_y, psi, v_x, v_y, omega]. Each step applies the generalised forces
    [-F sin psi, F cos psi, l (ū_2 - ū_1) - c I omega'] by torque control (omega' from the model,
    which makes PyBullet's semi-implicit step reproduce the damped closed form exactly), with
    gravity -g z, joint motors off, link and joint damping 0, the velocity clamp raised, inertias
    from the file and one substep of dt.
    """

    def __init__(self, params: QuadcopterParams) -> None:
        self.params = params
        self.client, self.body = _load(params.urdf())
        c = self.client
        pybullet.setGravity(0, 0, -params.gravity, physicsClientId=c)
        pybullet.setPhysicsEngineParameter(fixedTimeStep=params.dt, numSubSteps=1, physicsClientId=c)
        names = [pybullet.getJointInfo(self.body, j, physicsClientId=c)[1].decode()
                 for j in range(pybullet.getNumJoints(self.body, physicsClientId=c))]
        self.joints = [names.index(name) for name in ("x", "z", "psi")]
        self.ends_links = [names.index(name) for name in ("left_mount", "right_mount")]
        for j in range(len(names)):
            pybullet.changeDynamics(self.body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                                    maxJointVelocity=1e4, physicsClientId=c)
        for j in self.joints:
            pybullet.setJointMotorControl2(self.body, j, pybullet.VELOCITY_CONTROL, force=0.0, physicsClientId=c)
        self.reset(np.zeros(6))

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """Set the state x0 [6]; returns it as read back."""
        x0 = np.asarray(x0, dtype=float)
        for j in self.joints:
            pybullet.resetJointState(self.body, j, float(x0[j]), float(x0[3 + j]), physicsClientId=self.client)
        return self.state

    @property
    def state(self) -> np.ndarray:
        """[p_x, p_y, psi, v_x, v_y, omega] from the joint states."""
        states = pybullet.getJointStates(self.body, self.joints, physicsClientId=self.client)
        return np.array([s[0] for s in states] + [s[1] for s in states])

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply thrusts u [2] (saturated as in the model) for one step of dt; returns the new state [6]."""
        u = np.asarray(u, dtype=float).reshape(1, 2)
        forces = self.params.joint_forces(self.state[None], u)[0]
        pybullet.setJointMotorControlArray(self.body, self.joints, pybullet.TORQUE_CONTROL,
                                           forces=[float(f) for f in forces], physicsClientId=self.client)
        pybullet.stepSimulation(physicsClientId=self.client)
        return self.state

    def ends(self) -> np.ndarray:
        """The sensor's noiseless reading from PyBullet's forward kinematics of the two thruster links:
        [left end (x, z), right end (x, z), left end velocity, right end velocity] [8]."""
        states = [pybullet.getLinkState(self.body, j, computeLinkVelocity=1, computeForwardKinematics=1,
                                        physicsClientId=self.client) for j in self.ends_links]
        positions = [np.array(s[0])[[0, 2]] for s in states]
        velocities = [np.array(s[6])[[0, 2]] for s in states]
        return np.concatenate(positions + velocities)

    def mass_matrix(self, x: np.ndarray) -> np.ndarray:
        """PyBullet's joint-space mass matrix [3, 3] at state x [6]."""
        return np.array(pybullet.calculateMassMatrix(self.body, [float(v) for v in x[:3]],
                                                     physicsClientId=self.client))

    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """An RGB image [height, width, 3] of the original's 20 x 13.33 m world, seen from -y (ER_TINY_RENDERER)."""
        view = pybullet.computeViewMatrix(cameraEyePosition=[10.0, -19.0, 20.0 / 3.0],
                                          cameraTargetPosition=[10.0, 0.0, 20.0 / 3.0], cameraUpVector=[0, 0, 1],
                                          physicsClientId=self.client)
        proj = pybullet.computeProjectionMatrixFOV(fov=45, aspect=width / height, nearVal=0.5, farVal=60,
                                                   physicsClientId=self.client)
        _, _, rgba, _, _ = pybullet.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER,
                                                   physicsClientId=self.client)
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3]



#: The plant class of each parameter type.
PLANTS = {PoleChainParams: PyBulletPlant, QuadcopterParams: QuadcopterPlant}


def make_plant(task) -> Plant:
    """A fresh PyBullet plant of ``task``'s system, chosen by the type of ``task.params``."""
    params = getattr(task, "params", None)
    if type(params) not in PLANTS:
        raise ValueError(f"task {getattr(task, 'name', task)!r} has no simulated plant: its params must be one of "
                         f"{[cls.__name__ for cls in PLANTS]}, got {type(params).__name__}")
    return PLANTS[type(params)](params)
