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


# ---------------------------------------------------------------- batched algebra
#
# The batched code below stores every vector as a 3-tuple and every rotation
# as a 3x3 nested tuple of *entries*, each either a (B,) array (one value per
# batch element, contiguous) or a Python float (a constant: a kinematic or
# inertial parameter, or an exact 0 or 1). Two reasons:
#   * numpy loops over B contiguous values per call instead of over the 3
#     components of a (B, 3) array, which is what made the batched code slow;
#   * products with constant 0 or +-1 are folded away before numpy sees them,
#     so a joint axis along +-x/y/z, an identity placement rotation, a zero
#     placement offset or a zero inertial parameter cost no numpy call, while
#     arbitrary axes and rotations go through the same code unchanged.
# Arrays are never modified in place: an entry may be shared by several tuples.


def _is_array(x) -> bool:
    return isinstance(x, np.ndarray)


def _neg(a):
    return -a


def _mul(a, b):
    for x, y in ((a, b), (b, a)):
        if not _is_array(x):
            if x == 0.0:
                return 0.0
            if x == 1.0:
                return y
            if x == -1.0:
                return -y
    return a * b


def _add(a, b):
    if not _is_array(b) and b == 0.0:
        return a
    if not _is_array(a) and a == 0.0:
        return b
    return a + b


def _sub(a, b):
    if not _is_array(b) and b == 0.0:
        return a
    if not _is_array(a) and a == 0.0:
        return -b
    return a - b


def _sum(terms):
    """Sum of entries: the constants first (no numpy call), then the arrays."""
    const, total = 0.0, None
    for t in terms:
        if _is_array(t):
            total = t if total is None else total + t
        else:
            const += t
    if total is None:
        return const
    return _add(total, const)


def _dot(a, b):
    return _sum(_mul(x, y) for x, y in zip(a, b))


def _scale(v, s):
    return tuple(_mul(x, s) for x in v)


def _vsum(*vectors):
    return tuple(_sum(parts) for parts in zip(*vectors))


def _cross(a, b):
    return (
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    )


def _mv(r, v):
    """Rotation entries @ vector."""
    return tuple(_dot(row, v) for row in r)


def _mtv(r, v):
    """transpose(rotation entries) @ vector."""
    return tuple(_dot(col, v) for col in zip(*r))


_ZERO = (0.0, 0.0, 0.0)


# ---------------------------------------------------------------- the chain


@dataclass(frozen=True)
class _Joint:
    """One joint's constants as Python floats, for the batched algebra."""

    placement: tuple  # 3x3 rotation of the joint frame in its parent's
    translation: tuple  # (3,) origin of the joint frame in its parent's, m
    axis: tuple  # (3,) unit vector in the joint frame
    principal: tuple | None  # (k, sign) when axis == sign * e_k exactly


@lru_cache(maxsize=1)
def _joints() -> tuple:
    """`kinematics()` converted once to floats (cached like it)."""
    kin = kinematics()
    joints = []
    for i in range(N_JOINTS):
        axis = tuple(float(x) for x in kin.axis[i])
        nonzero = [k for k in range(3) if axis[k] != 0.0]
        principal = None
        if len(nonzero) == 1 and abs(axis[nonzero[0]]) == 1.0:
            principal = (nonzero[0], axis[nonzero[0]])
        joints.append(_Joint(
            placement=tuple(tuple(float(x) for x in row) for row in kin.placement_rotation[i]),
            translation=tuple(float(x) for x in kin.placement_translation[i]),
            axis=axis,
            principal=principal,
        ))
    return tuple(joints)


def _axis_rotation(joint: _Joint, s, c):
    """Entries of the rotation by angle (sin s, cos c) about the joint's axis."""
    if joint.principal is not None:
        # About sign * e_k: the exact principal-axis matrix, 1 on e_k and no
        # rounding from the general formula's 1 - (1 - c).
        k, sign = joint.principal
        i, j = (k + 1) % 3, (k + 2) % 3
        minus_s = -s
        r = [[0.0] * 3 for _ in range(3)]
        r[k][k], r[i][i], r[j][j] = 1.0, c, c
        r[j][i], r[i][j] = (s, minus_s) if sign > 0 else (minus_s, s)
        return tuple(map(tuple, r))
    # Rodrigues for any unit axis a: c I + s [a]x + (1 - c) a a^T.
    a = joint.axis
    skew = ((0.0, -a[2], a[1]), (a[2], 0.0, -a[0]), (-a[1], a[0], 0.0))
    one_minus_c = 1.0 - c
    return tuple(
        tuple(
            _sum((c if i == j else 0.0, _mul(s, skew[i][j]), _mul(one_minus_c, a[i] * a[j])))
            for j in range(3)
        )
        for i in range(3)
    )


def _rotations(q_cm: np.ndarray) -> list:
    """(3, B) joint angles -> each joint frame's rotation in its parent's."""
    sin, cos = np.sin(q_cm), np.cos(q_cm)  # one call each for all joints
    rotations = []
    for i, joint in enumerate(_joints()):
        axis_rot = _axis_rotation(joint, sin[i], cos[i])
        p = joint.placement  # placement @ axis_rot; free when p is the identity
        rotations.append(tuple(
            tuple(_sum(_mul(p[i][k], axis_rot[k][j]) for k in range(3)) for j in range(3))
            for i in range(3)
        ))
    return rotations


@dataclass
class _Link:
    """A link's motion in its own frame: angular velocity and acceleration, and
    the linear acceleration of its origin (gravity included as a base
    acceleration)."""

    omega: tuple
    alpha: tuple
    accel: tuple


def _forward_pass(rotations, qd, qdd, base_accel) -> list:
    """Newton-Euler outward pass. qd, qdd: one entry per joint (0.0 allowed)."""
    links = []
    omega_p, alpha_p, accel_p = _ZERO, _ZERO, base_accel
    for joint, r, qd_i, qdd_i in zip(_joints(), rotations, qd, qdd):
        p = joint.translation
        z_qd = _scale(joint.axis, qd_i)
        omega_in = _mtv(r, omega_p)
        omega = _vsum(omega_in, z_qd)
        alpha = _vsum(_mtv(r, alpha_p), _cross(omega_in, z_qd), _scale(joint.axis, qdd_i))
        lin = _vsum(accel_p, _cross(alpha_p, p), _cross(omega_p, _cross(omega_p, p)))
        link = _Link(omega, alpha, _mtv(r, lin))
        links.append(link)
        omega_p, alpha_p, accel_p = link.omega, link.alpha, link.accel
    return links


def _inertial_entries(inertial_link):
    """10 parameters -> mass, first moment h (3,), rotational inertia entries."""
    m, hx, hy, hz, ixx, ixy, iyy, ixz, iyz, izz = (float(x) for x in inertial_link)
    return m, (hx, hy, hz), ((ixx, ixy, ixz), (ixy, iyy, iyz), (ixz, iyz, izz))


def _link_wrench(link: _Link, inertial_link):
    """Net force and moment (about the origin) on a link, in its frame."""
    m, h, inertia = _inertial_entries(inertial_link)
    w, a, acc = link.omega, link.alpha, link.accel
    force = _vsum(_scale(acc, m), _cross(a, h), _cross(w, _cross(w, h)))
    moment = _vsum(_mv(inertia, a), _cross(w, _mv(inertia, w)), _cross(h, acc))
    return force, moment


def _backward_pass(rotations, wrenches) -> list:
    """Propagate link wrenches to the root; one torque entry per joint."""
    joints = _joints()
    tau = [0.0] * N_JOINTS
    f_child, n_child = _ZERO, _ZERO
    for i in reversed(range(N_JOINTS)):
        force, moment = wrenches[i]
        f, n = _vsum(force, f_child), _vsum(moment, n_child)
        tau[i] = _dot(n, joints[i].axis)
        if i > 0:  # express in the parent's frame for the next link up
            f_child = _mv(rotations[i], f)
            n_child = _vsum(_mv(rotations[i], n), _cross(joints[i].translation, f_child))
    return tau


def _rnea(rotations, qd, qdd, inertial, gravity: bool = True) -> list:
    base = tuple(float(-g) for g in GRAVITY) if gravity else _ZERO
    links = _forward_pass(rotations, qd, qdd, base)
    return _backward_pass(rotations, [_link_wrench(lk, p) for lk, p in zip(links, inertial)])


def _jacobians(rotations) -> list:
    """jac[j][i] = (u, v) for j <= i: the angular velocity of link i and the
    linear velocity of its origin, in its frame, per unit rate of joint j.

    By duality a wrench (f, n) on link i (about its origin, in its frame)
    contributes u . n + v . f to joint j's torque: this gives the mass matrix
    and the regressor without one backward pass per column."""
    joints = _joints()
    jac = []
    for j in range(N_JOINTS):
        u, v = joints[j].axis, _ZERO
        row = {j: (u, v)}
        for i in range(j + 1, N_JOINTS):
            r = rotations[i]
            u, v = _mtv(r, u), _mtv(r, _vsum(v, _cross(u, joints[i].translation)))
            row[i] = (u, v)
        jac.append(row)
    return jac


def _mass_matrix(rotations, inertial) -> list:
    """M as 3x3 entries: M_jk = sum over links i >= j, k of J_ji^T I_i J_ki
    (I_i the link's spatial inertia); the upper triangle, mirrored."""
    jac = _jacobians(rotations)
    mass = [[0.0] * N_JOINTS for _ in range(N_JOINTS)]
    for i in range(N_JOINTS):
        m, h, inertia = _inertial_entries(inertial[i])
        for k in range(i + 1):
            u, v = jac[k][i]
            # the wrench that link i needs for joint k's unit acceleration at rest
            n = _vsum(_mv(inertia, u), _cross(h, v))
            f = _vsum(_scale(v, m), _cross(u, h))
            for j in range(k + 1):
                uj, vj = jac[j][i]
                mass[j][k] = _sum((mass[j][k], _dot(uj, n), _dot(vj, f)))
    for j in range(N_JOINTS):
        for k in range(j):
            mass[j][k] = mass[k][j]
    return mass


def _solve_spd(m, r) -> list:
    """x with M x = r for symmetric positive definite 3x3 entries M: the
    adjugate over the determinant (Cramer), a fixed handful of elementwise
    calls instead of a batched LAPACK solve. M's condition number is ~1e2."""
    (a, b, c), (_, d, e), (_, _, f) = m
    cof = (
        (_sub(_mul(d, f), _mul(e, e)), _sub(_mul(c, e), _mul(b, f)), _sub(_mul(b, e), _mul(c, d))),
        (None, _sub(_mul(a, f), _mul(c, c)), _sub(_mul(b, c), _mul(a, e))),
        (None, None, _sub(_mul(a, d), _mul(b, b))),
    )
    adj = [[cof[min(i, j)][max(i, j)] for j in range(3)] for i in range(3)]
    inv_det = 1.0 / _dot((a, b, c), adj[0])
    return [_mul(_dot(row, r), inv_det) for row in adj]


def _component_major(*arrays):
    """(B, 3) or (3,) joint arrays -> B and each as a contiguous (3, B) array,
    so that row j (joint j over the batch) is a contiguous (B,) array."""
    arrays = [np.atleast_2d(np.asarray(a, dtype=float)) for a in arrays]
    if any(a.shape != arrays[0].shape for a in arrays):
        arrays = np.broadcast_arrays(*arrays)
    shape = arrays[0].shape
    if len(shape) != 2 or shape[1] != N_JOINTS:
        raise ValueError(f"expected joint arrays of shape (B, {N_JOINTS}), got {shape}")
    return shape[0], [np.ascontiguousarray(a.T) for a in arrays]


def _batch_major(entries, b: int) -> np.ndarray:
    """One entry per joint -> (B, 3); constant entries are broadcast."""
    out = np.empty((b, len(entries)))
    for j, e in enumerate(entries):
        out[:, j] = e
    return out


# ---------------------------------------------------------------- public


def friction_torque(qd, viscous, coulomb, velocity_scale: float = 0.0) -> np.ndarray:
    """Viscous + Coulomb joint friction (opposes motion when subtracted).

    velocity_scale > 0 smooths sign(qd) as tanh(qd / scale), which a
    fixed-step simulation needs to avoid chattering around qd = 0."""
    sign = np.tanh(qd / velocity_scale) if velocity_scale > 0 else np.sign(qd)
    return viscous * qd + coulomb * sign


def _friction_cm(qd_cm, viscous, coulomb, velocity_scale: float = 0.0) -> np.ndarray:
    """friction_torque on component-major (3, B) velocities."""
    return friction_torque(qd_cm, viscous[:, None], coulomb[:, None], velocity_scale)


def rigid_body_torque(q, qd, qdd, inertial: np.ndarray, gravity: bool = True) -> np.ndarray:
    """Batched RNEA without friction: (B,3) x3, inertial (3,10) -> (B,3) Nm."""
    b, (q, qd, qdd) = _component_major(q, qd, qdd)
    tau = _rnea(_rotations(q), list(qd), list(qdd), inertial, gravity)
    return _batch_major(tau, b)


def inverse_dynamics(q, qd, qdd, theta: np.ndarray) -> np.ndarray:
    """Joint torque (B,3) Nm that produces qdd: rigid body + friction."""
    inertial, viscous, coulomb = split_parameters(theta)
    b, (q, qd, qdd) = _component_major(q, qd, qdd)
    tau = _rnea(_rotations(q), list(qd), list(qdd), inertial)
    friction = _friction_cm(qd, viscous, coulomb)
    return _batch_major([_add(t, fr) for t, fr in zip(tau, friction)], b)


def _mass_and_bias_entries(q_cm, qd_cm, inertial):
    rotations = _rotations(q_cm)
    bias = _rnea(rotations, list(qd_cm), [0.0] * N_JOINTS, inertial)
    return _mass_matrix(rotations, inertial), bias


def mass_matrix_and_bias(q, qd, inertial: np.ndarray):
    """M(q) (B,3,3) and bias c(q,qd) + g(q) (B,3): M from the joint Jacobians
    of each link (exactly symmetric), the bias from one RNEA pass at qdd = 0."""
    b, (q, qd) = _component_major(q, qd)
    mass, bias = _mass_and_bias_entries(q, qd, inertial)
    out = np.empty((b, N_JOINTS, N_JOINTS))
    for j in range(N_JOINTS):
        for k in range(N_JOINTS):
            out[:, j, k] = mass[j][k]
    return out, _batch_major(bias, b)


def forward_dynamics(q, qd, tau, theta, rotor_inertia=0.0, velocity_scale: float = 0.0):
    """Joint accelerations (B,3) rad/s^2 under applied torque tau (B,3) Nm.

    rotor_inertia (3,) kg m^2 is added to M's diagonal: the motors' reflected
    inertia, which the URDF lacks."""
    inertial, viscous, coulomb = split_parameters(theta)
    b, (q, qd, tau) = _component_major(q, qd, tau)
    mass, bias = _mass_and_bias_entries(q, qd, inertial)
    rotor = np.broadcast_to(np.asarray(rotor_inertia, dtype=float), (N_JOINTS,))
    for j in range(N_JOINTS):
        mass[j][j] = _add(mass[j][j], float(rotor[j]))
    friction = _friction_cm(qd, viscous, coulomb, velocity_scale)
    rhs = [_sub(_sub(tau[j], bias[j]), friction[j]) for j in range(N_JOINTS)]
    return _batch_major(_solve_spd(mass, rhs), b)


def _symmetric_outer(x, y):
    """The coefficients of [I_xx, I_xy, I_yy, I_xz, I_yz, I_zz] in x^T I y."""
    def pair(i, j):
        return _add(_mul(x[i], y[j]), _mul(x[j], y[i]))

    return (_mul(x[0], y[0]), pair(0, 1), _mul(x[1], y[1]), pair(0, 2), pair(1, 2), _mul(x[2], y[2]))


def regressor(q, qd, qdd) -> np.ndarray:
    """(B, 3, 36) joint-torque regressor: inertial columns from each link's
    wrench, linear in its 10 parameters, projected on the joints through the
    Jacobians (see `_jacobians`), + friction columns."""
    b, (q, qd, qdd) = _component_major(q, qd, qdd)
    rotations = _rotations(q)
    base = tuple(float(-g) for g in GRAVITY)
    links = _forward_pass(rotations, list(qd), list(qdd), base)
    jac = _jacobians(rotations)
    cols = np.zeros((N_JOINTS, N_PARAMETERS, b))  # component-major while filling
    for i, link in enumerate(links):
        w, alpha, acc = link.omega, link.alpha, link.accel
        for j in range(i + 1):
            u, v = jac[j][i]
            # u . moment + v . force, one parameter of link i at a time:
            # mass: v . acc; first moment h: the vector multiplying h in
            # v . (alpha x h + w x (w x h)) + u . (h x acc); inertia: u^T I alpha
            # + (u x w)^T I w.
            h_coef = _vsum(_cross(v, alpha), _cross(_cross(v, w), w), _cross(acc, u))
            i_coef = tuple(map(_add, _symmetric_outer(u, alpha), _symmetric_outer(_cross(u, w), w)))
            for k, value in enumerate((_dot(v, acc),) + h_coef + i_coef):
                cols[j, N_INERTIAL * i + k] = value
    for j in range(N_JOINTS):
        cols[j, 30 + j] = qd[j]
        cols[j, 33 + j] = np.sign(qd[j])
    return np.ascontiguousarray(cols.transpose(2, 0, 1))


def symplectic_euler_step(q, qd, qdd, dt: float):
    """Semi-implicit Euler, as the paper's twin: velocity first, then position."""
    qd_next = qd + dt * qdd
    return q + dt * qd_next, qd_next
