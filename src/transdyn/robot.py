"""The 3-DOF finger: its CAD model, rigid-body dynamics and regressor.

The kinematic tree and CAD inertias come from `robot-properties-fingers`'
`finger.urdf`, loaded with Pinocchio. Pinocchio works one configuration at a
time, but the emulator advances 50 rollouts in lockstep and system
identification predicts thousands of windows at once, so the dynamics are also
implemented here vectorized over a batch with numpy (recursive Newton-Euler on
the same tree); the tests check them against Pinocchio's RNEA and ABA.

Dynamic parameters (36): for each link the 10 inertial parameters in
Pinocchio's order [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]
(inertia about the joint frame's origin, in the joint frame), then 3 viscous
and 3 Coulomb friction coefficients. Joint torque is linear in them:
``regressor(q, qd, qdd) @ theta == inverse_dynamics(q, qd, qdd, theta)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

N_JOINTS = 3
N_INERTIAL = 10  # per link
N_PARAMETERS = N_JOINTS * N_INERTIAL + 2 * N_JOINTS  # + viscous + Coulomb
GRAVITY = np.array([0.0, 0.0, -9.81])


def urdf_path() -> str:
    """Path of the finger's URDF shipped by robot-properties-fingers."""
    from robot_properties_fingers import get_urdf_base_path

    return str(get_urdf_base_path("one") / "finger.urdf")


@lru_cache(maxsize=1)
def pinocchio_model():
    """The CAD model (Pinocchio `Model`), loaded once per process."""
    import pinocchio as pin

    return pin.buildModelFromUrdf(urdf_path())


@dataclass(frozen=True)
class Kinematics:
    """The finger's tree as fixed arrays: joint i's frame relative to its parent
    is ``placement_rotation[i], placement_translation[i]`` followed by a
    rotation of q_i about ``axis[i]`` (unit vector in the joint frame)."""

    placement_rotation: np.ndarray  # (3, 3, 3)
    placement_translation: np.ndarray  # (3, 3) m
    axis: np.ndarray  # (3, 3)
    lower_limit: np.ndarray  # (3,) rad, URDF
    upper_limit: np.ndarray  # (3,) rad, URDF


@lru_cache(maxsize=1)
def kinematics() -> Kinematics:
    """Read the chain from the Pinocchio model (a serial chain 1 -> 2 -> 3)."""
    import pinocchio as pin

    model = pinocchio_model()
    assert model.nv == N_JOINTS and list(model.parents)[1:] == [0, 1, 2]
    data = model.createData()
    q0 = pin.neutral(model)
    pin.computeJointJacobians(model, data, q0)
    axes = []
    for i in range(1, model.njoints):
        jac = pin.getJointJacobian(model, data, i, pin.ReferenceFrame.LOCAL)
        axes.append(jac[3:, i - 1])  # angular part of the joint's own column
    return Kinematics(
        placement_rotation=np.array([model.jointPlacements[i].rotation for i in range(1, 4)]),
        placement_translation=np.array([model.jointPlacements[i].translation for i in range(1, 4)]),
        axis=np.array(axes),
        lower_limit=np.array(model.lowerPositionLimit),
        upper_limit=np.array(model.upperPositionLimit),
    )


def cad_parameters() -> np.ndarray:
    """(36,) dynamic parameters of the CAD model: URDF inertias, no friction."""
    model = pinocchio_model()
    inertial = [np.asarray(model.inertias[i].toDynamicParameters()) for i in range(1, 4)]
    return np.concatenate(inertial + [np.zeros(2 * N_JOINTS)])


def split_parameters(theta: np.ndarray):
    """(36,) -> inertial (3, 10), viscous (3,), Coulomb (3,)."""
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (N_PARAMETERS,):
        raise ValueError(f"dynamic parameters: expected shape ({N_PARAMETERS},), got {theta.shape}")
    inertial = theta[: N_JOINTS * N_INERTIAL].reshape(N_JOINTS, N_INERTIAL)
    return inertial, theta[30:33], theta[33:36]


def inertia_matrix(inertial_link: np.ndarray) -> np.ndarray:
    """10 inertial parameters -> (3, 3) rotational inertia about the frame origin."""
    _, _, _, _, ixx, ixy, iyy, ixz, iyz, izz = inertial_link
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (B,) angles about a fixed unit axis -> (B, 3, 3)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def _mv(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched matrix @ vector: (B,3,3), (B,3) -> (B,3)."""
    return np.einsum("bij,bj->bi", r, v)


def _mtv(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched transpose(matrix) @ vector."""
    return np.einsum("bji,bj->bi", r, v)


@dataclass
class _State:
    """Per-link kinematic quantities of a batch, each a list over links of
    (B, 3) (or (B, 3, 3) for rotations), expressed in the link's own frame."""

    rotation: list
    omega: list
    alpha: list
    accel: list  # linear acceleration of the frame origin, gravity included


def _forward_pass(q, qd, qdd, base_accel) -> _State:
    kin = kinematics()
    b = q.shape[0]
    omega_p, alpha_p, accel_p = np.zeros((b, 3)), np.zeros((b, 3)), base_accel
    st = _State([], [], [], [])
    for i in range(N_JOINTS):
        r = kin.placement_rotation[i] @ _rotation(kin.axis[i], q[:, i])
        p = kin.placement_translation[i]
        z_qd = kin.axis[i] * qd[:, i : i + 1]
        omega_in = _mtv(r, omega_p)
        omega = omega_in + z_qd
        alpha = _mtv(r, alpha_p) + np.cross(omega_in, z_qd) + kin.axis[i] * qdd[:, i : i + 1]
        lin = accel_p + np.cross(alpha_p, p) + np.cross(omega_p, np.cross(omega_p, p))
        accel = _mtv(r, lin)
        for lst, val in zip((st.rotation, st.omega, st.alpha, st.accel), (r, omega, alpha, accel)):
            lst.append(val)
        omega_p, alpha_p, accel_p = omega, alpha, accel
    return st


def _link_wrench(st: _State, i: int, inertial_link: np.ndarray):
    """Net force and moment (about the origin) on link i, linear in its params."""
    m, h = inertial_link[0], inertial_link[1:4]
    inertia = inertia_matrix(inertial_link)
    w, a, acc = st.omega[i], st.alpha[i], st.accel[i]
    force = m * acc + np.cross(a, h) + np.cross(w, np.cross(w, h))
    moment = a @ inertia.T + np.cross(w, w @ inertia.T) + np.cross(h, acc)
    return force, moment


def _backward_pass(st: _State, wrenches) -> np.ndarray:
    """Propagate link wrenches to the root and project on the joint axes."""
    kin = kinematics()
    b = st.omega[0].shape[0]
    tau = np.zeros((b, N_JOINTS))
    f_child, n_child = np.zeros((b, 3)), np.zeros((b, 3))
    for i in reversed(range(N_JOINTS)):
        force, moment = wrenches[i]
        f, n = force + f_child, moment + n_child
        tau[:, i] = n @ kin.axis[i]
        # express in the parent's frame for the next link up the chain
        r, p = st.rotation[i], kin.placement_translation[i]
        f_child = _mv(r, f)
        n_child = _mv(r, n) + np.cross(p, f_child)
    return tau


def _as_batch(*arrays):
    return [np.atleast_2d(np.asarray(a, dtype=float)) for a in arrays]


def friction_torque(qd, viscous, coulomb, velocity_scale: float = 0.0) -> np.ndarray:
    """Viscous + Coulomb joint friction (opposes motion when subtracted).

    velocity_scale > 0 smooths sign(qd) as tanh(qd / scale), which a
    fixed-step simulation needs to avoid chattering around qd = 0."""
    sign = np.tanh(qd / velocity_scale) if velocity_scale > 0 else np.sign(qd)
    return viscous * qd + coulomb * sign


def rigid_body_torque(q, qd, qdd, inertial: np.ndarray, gravity: bool = True) -> np.ndarray:
    """Batched RNEA without friction: (B,3) x3, inertial (3,10) -> (B,3) Nm."""
    q, qd, qdd = _as_batch(q, qd, qdd)
    base = np.broadcast_to(-GRAVITY if gravity else np.zeros(3), q.shape).copy()
    st = _forward_pass(q, qd, qdd, base)
    return _backward_pass(st, [_link_wrench(st, i, inertial[i]) for i in range(N_JOINTS)])


def inverse_dynamics(q, qd, qdd, theta: np.ndarray) -> np.ndarray:
    """Joint torque (B,3) Nm that produces qdd: rigid body + friction."""
    inertial, viscous, coulomb = split_parameters(theta)
    q, qd, qdd = _as_batch(q, qd, qdd)
    return rigid_body_torque(q, qd, qdd, inertial) + friction_torque(qd, viscous, coulomb)


def mass_matrix_and_bias(q, qd, inertial: np.ndarray):
    """M(q) (B,3,3) and bias c(q,qd) + g(q) (B,3), from one stacked RNEA call:
    rows [bias, M e_1, M e_2, M e_3] so the per-step cost is one vectorized pass."""
    q, qd = _as_batch(q, qd)
    b = q.shape[0]
    eye = np.eye(N_JOINTS)
    q4 = np.tile(q, (4, 1))
    qd4 = np.concatenate([qd, np.zeros((3 * b, 3))])
    qdd4 = np.concatenate([np.zeros((b, 3))] + [np.tile(eye[j], (b, 1)) for j in range(3)])
    base = np.concatenate([np.tile(-GRAVITY, (b, 1)), np.zeros((3 * b, 3))])
    st = _forward_pass(q4, qd4, qdd4, base)
    tau = _backward_pass(st, [_link_wrench(st, i, inertial[i]) for i in range(N_JOINTS)])
    bias = tau[:b]
    mass = np.stack([tau[b * (j + 1) : b * (j + 2)] for j in range(3)], axis=2)
    return mass, bias


def forward_dynamics(q, qd, tau, theta, rotor_inertia=0.0, velocity_scale: float = 0.0):
    """Joint accelerations (B,3) rad/s^2 under applied torque tau (B,3) Nm.

    rotor_inertia (3,) kg m^2 is added to M's diagonal: the motors' reflected
    inertia, which the URDF lacks."""
    inertial, viscous, coulomb = split_parameters(theta)
    q, qd, tau = _as_batch(q, qd, tau)
    mass, bias = mass_matrix_and_bias(q, qd, inertial)
    mass = mass + np.eye(N_JOINTS) * np.asarray(rotor_inertia, dtype=float)
    rhs = tau - bias - friction_torque(qd, viscous, coulomb, velocity_scale)
    return np.linalg.solve(mass, rhs[..., None])[..., 0]


def regressor(q, qd, qdd) -> np.ndarray:
    """(B, 3, 36) joint-torque regressor: inertial columns (one unit parameter
    at a time through the backward pass, by linearity) + friction columns."""
    q, qd, qdd = _as_batch(q, qd, qdd)
    b = q.shape[0]
    st = _forward_pass(q, qd, qdd, np.tile(-GRAVITY, (b, 1)))
    zero = (np.zeros((b, 3)), np.zeros((b, 3)))
    cols = np.zeros((b, N_JOINTS, N_PARAMETERS))
    for link in range(N_JOINTS):
        for k in range(N_INERTIAL):
            unit = np.zeros(N_INERTIAL)
            unit[k] = 1.0
            wrenches = [zero] * N_JOINTS
            wrenches[link] = _link_wrench(st, link, unit)
            cols[:, :, link * N_INERTIAL + k] = _backward_pass(st, wrenches)
    joints = np.arange(N_JOINTS)
    cols[:, joints, 30 + joints] = qd
    cols[:, joints, 33 + joints] = np.sign(qd)
    return cols


def symplectic_euler_step(q, qd, qdd, dt: float):
    """Semi-implicit Euler, as the paper's twin: velocity first, then position."""
    qd_next = qd + dt * qdd
    return q + dt * qd_next, qd_next
