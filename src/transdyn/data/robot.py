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

How the batched code is fast (see "batched algebra" and "recorded programs"
below): every quantity is handled per component as a contiguous (B,) array,
products with constant zeros and ones (principal joint axes, identity
placements, zero inertial parameters) are folded away, and the resulting
sequence of numpy calls is recorded once per parameter set and replayed, so a
call costs only its numpy operations, a few hundred whatever the batch size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from transdyn.data.tape import Program, ZERO, add, add_all, cross, dot, mtv, mul, mv, recorded, scale, sub, vsum

N_JOINTS = 3
N_INERTIAL = 10  # per link
N_PARAMETERS = N_JOINTS * N_INERTIAL + 2 * N_JOINTS  # + viscous + Coulomb
GRAVITY = np.array([0.0, 0.0, -9.81])


def urdf_path() -> str:
    """Path of the finger's URDF shipped by robot-properties-fingers."""
    from robot_properties_fingers import get_urdf_base_path  # heavy: the robot's URDF package, imported where used

    return str(get_urdf_base_path("one") / "finger.urdf")


@lru_cache(maxsize=1)
def pinocchio_model():
    """The CAD model (Pinocchio `Model`), loaded once per process."""
    import pinocchio as pin  # heavy: Pinocchio, imported where used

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
    import pinocchio as pin  # heavy: Pinocchio, imported where used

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
# The dynamics below are written in transdyn.data.tape's entry algebra
# (vectors as 3-tuples of per-component (B,) arrays, constants folded away)
# and recorded once per parameter set as a tape Program, then replayed.

def pseudo_inertia(inertial_link) -> np.ndarray:
    """10 inertial parameters -> (4, 4) pseudo-inertia J = [[0.5 tr(I) 1 - I, h], [h^T, m]].

    A link is physically consistent exactly when J is positive semidefinite
    (Wensing et al. 2017), which is what system identification's LMI imposes."""
    inertia = inertia_matrix(inertial_link)
    j = np.empty((4, 4))
    j[:3, :3] = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    j[:3, 3] = j[3, :3] = inertial_link[1:4]
    j[3, 3] = inertial_link[0]
    return j


def inertial_from_pseudo_inertia(j) -> list:
    """The inverse map, entry by entry (so it also works on cvxpy expressions):
    with Sigma = J[:3, :3], I = tr(Sigma) 1 - Sigma, h = J[:3, 3], m = J[3, 3].
    Returns the 10 parameters in Pinocchio's order."""
    return [j[3, 3], j[0, 3], j[1, 3], j[2, 3],
            j[1, 1] + j[2, 2], -j[0, 1], j[0, 0] + j[2, 2], -j[0, 2], -j[1, 2], j[0, 0] + j[1, 1]]

def _inertial_key(inertial) -> tuple:
    """(3, 10) inertial parameters as nested tuples of floats: constants for
    the algebra, and a cache key for `recorded`."""
    rows = np.asarray(inertial, dtype=float).reshape(N_JOINTS, N_INERTIAL).tolist()
    return tuple(map(tuple, rows))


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
        axis = tuple(kin.axis[i].tolist())
        nonzero = [k for k in range(3) if axis[k] != 0.0]
        principal = None
        if len(nonzero) == 1 and abs(axis[nonzero[0]]) == 1.0:
            principal = (nonzero[0], axis[nonzero[0]])
        joints.append(_Joint(
            placement=tuple(map(tuple, kin.placement_rotation[i].tolist())),
            translation=tuple(kin.placement_translation[i].tolist()),
            axis=axis,
            principal=principal,
        ))
    return tuple(joints)


def _axis_rotation(joint: _Joint, s, c):
    """Entries of the rotation by an angle (sine s, cosine c) about the axis."""
    if joint.principal is not None:
        # About sign * e_k: written out, so that the entries that are exactly
        # 0 or 1 are constants (the general formula below gives 1 - (1 - c)).
        k, sign = joint.principal
        i, j = (k + 1) % 3, (k + 2) % 3
        minus_s = -s
        r = [[0.0] * 3 for _ in range(3)]
        r[k][k], r[i][i], r[j][j] = 1.0, c, c
        r[j][i], r[i][j] = (s, minus_s) if sign > 0 else (minus_s, s)
        return tuple(map(tuple, r))
    # Rodrigues, for any unit axis a: c I + s [a]x + (1 - c) a a^T.
    a = joint.axis
    skew = ((0.0, -a[2], a[1]), (a[2], 0.0, -a[0]), (-a[1], a[0], 0.0))
    one_minus_c = 1.0 - c
    return tuple(
        tuple(
            add_all([c if i == j else 0.0, mul(s, skew[i][j]), mul(one_minus_c, a[i] * a[j])])
            for j in range(3)
        )
        for i in range(3)
    )


def _rotations(sin, cos) -> list:
    """Per-joint sines and cosines -> each joint frame's rotation in its parent's."""
    rotations = []
    for joint, s, c in zip(_joints(), sin, cos):
        axis_rot = _axis_rotation(joint, s, c)
        p = joint.placement  # placement @ axis_rot, free when p is the identity
        rotations.append(tuple(
            tuple(add_all([mul(p[i][k], axis_rot[k][j]) for k in range(3)]) for j in range(3))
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
    """Newton-Euler outward pass; qd, qdd: one entry per joint (0.0 allowed)."""
    links = []
    omega_p, alpha_p, accel_p = ZERO, ZERO, base_accel
    for joint, r, qd_i, qdd_i in zip(_joints(), rotations, qd, qdd):
        p = joint.translation
        z_qd = scale(joint.axis, qd_i)
        omega_in = mtv(r, omega_p)
        omega = vsum(omega_in, z_qd)
        alpha = vsum(mtv(r, alpha_p), cross(omega_in, z_qd), scale(joint.axis, qdd_i))
        lin = vsum(accel_p, cross(alpha_p, p), cross(omega_p, cross(omega_p, p)))
        link = _Link(omega, alpha, mtv(r, lin))
        links.append(link)
        omega_p, alpha_p, accel_p = link.omega, link.alpha, link.accel
    return links


def _inertial_entries(inertial_link):
    """10 parameters (floats) -> mass, first moment h, rotational inertia."""
    m, hx, hy, hz, ixx, ixy, iyy, ixz, iyz, izz = inertial_link
    return m, (hx, hy, hz), ((ixx, ixy, ixz), (ixy, iyy, iyz), (ixz, iyz, izz))


def _link_wrench(link: _Link, inertial_link):
    """Net force and moment (about the origin) on a link, in its frame."""
    m, h, inertia = _inertial_entries(inertial_link)
    w, a, acc = link.omega, link.alpha, link.accel
    force = vsum(scale(acc, m), cross(a, h), cross(w, cross(w, h)))
    moment = vsum(mv(inertia, a), cross(w, mv(inertia, w)), cross(h, acc))
    return force, moment


def _backward_pass(rotations, wrenches) -> list:
    """Propagate link wrenches to the root; one torque entry per joint."""
    joints = _joints()
    tau = [0.0] * N_JOINTS
    f_child, n_child = ZERO, ZERO
    for i in reversed(range(N_JOINTS)):
        force, moment = wrenches[i]
        f, n = vsum(force, f_child), vsum(moment, n_child)
        tau[i] = dot(n, joints[i].axis)
        if i > 0:  # express in the parent's frame for the next link up
            f_child = mv(rotations[i], f)
            n_child = vsum(mv(rotations[i], n), cross(joints[i].translation, f_child))
    return tau


def _gravity_base(gravity: bool = True) -> tuple:
    """Gravity as the base's upward acceleration."""
    return tuple((-GRAVITY).tolist()) if gravity else ZERO


def _rnea(rotations, qd, qdd, inertial, base) -> list:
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
        u, v = joints[j].axis, ZERO
        row = {j: (u, v)}
        for i in range(j + 1, N_JOINTS):
            r = rotations[i]
            u, v = mtv(r, u), mtv(r, vsum(v, cross(u, joints[i].translation)))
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
            # the wrench link i needs for a unit acceleration of joint k at rest
            n = vsum(mv(inertia, u), cross(h, v))
            f = vsum(scale(v, m), cross(u, h))
            for j in range(k + 1):
                uj, vj = jac[j][i]
                mass[j][k] = add_all([mass[j][k], dot(uj, n), dot(vj, f)])
    for j in range(N_JOINTS):
        for k in range(j):
            mass[j][k] = mass[k][j]
    return mass


def _solve_spd(m, r) -> list:
    """x with M x = r for symmetric positive definite 3x3 entries M: the
    adjugate over the determinant (Cramer), a fixed few dozen elementwise
    calls instead of a batched LAPACK solve. M's condition number is ~1e2."""
    (a, b, c), (_, d, e), (_, _, f) = m
    cof = {
        (0, 0): sub(mul(d, f), mul(e, e)),
        (0, 1): sub(mul(c, e), mul(b, f)),
        (0, 2): sub(mul(b, e), mul(c, d)),
        (1, 1): sub(mul(a, f), mul(c, c)),
        (1, 2): sub(mul(b, c), mul(a, e)),
        (2, 2): sub(mul(a, d), mul(b, b)),
    }
    adj = [[cof[min(i, j), max(i, j)] for j in range(3)] for i in range(3)]
    inv_det = 1.0 / dot((a, b, c), adj[0])
    return [mul(dot(row, r), inv_det) for row in adj]


# ---------------------------------------------------------------- programs


def _rigid_body_tape(tape, inertial, gravity):
    sin, cos, qd, qdd = (tape.input(N_JOINTS) for _ in range(4))
    return _rnea(_rotations(sin, cos), qd, qdd, inertial, _gravity_base(gravity))


def _mass_and_bias_tape(tape, inertial):
    """Outputs: M's 9 entries row by row, then the bias (RNEA at qdd = 0)."""
    sin, cos, qd = (tape.input(N_JOINTS) for _ in range(3))
    rotations = _rotations(sin, cos)
    bias = _rnea(rotations, qd, ZERO, inertial, _gravity_base())
    return [x for row in _mass_matrix(rotations, inertial) for x in row] + bias


def _forward_dynamics_tape(tape, inertial, rotor):
    """qdd from sin q, cos q, qd and the net torque tau - friction."""
    sin, cos, qd, net = (tape.input(N_JOINTS) for _ in range(4))
    rotations = _rotations(sin, cos)
    bias = _rnea(rotations, qd, ZERO, inertial, _gravity_base())
    mass = _mass_matrix(rotations, inertial)
    for j in range(N_JOINTS):
        mass[j][j] = add(mass[j][j], rotor[j])
    return _solve_spd(mass, [sub(x, y) for x, y in zip(net, bias)])


def _symmetric_outer(x, y):
    """The coefficients of [I_xx, I_xy, I_yy, I_xz, I_yz, I_zz] in x^T I y."""
    def pair(i, j):
        return add(mul(x[i], y[j]), mul(x[j], y[i]))

    return (mul(x[0], y[0]), pair(0, 1), mul(x[1], y[1]), pair(0, 2), pair(1, 2),
            mul(x[2], y[2]))


def _regressor_tape(tape):
    """Outputs: the inertial regressor entries, joint by joint (3 x 30)."""
    sin, cos, qd, qdd = (tape.input(N_JOINTS) for _ in range(4))
    rotations = _rotations(sin, cos)
    links = _forward_pass(rotations, qd, qdd, _gravity_base())
    jac = _jacobians(rotations)
    cols = [[0.0] * (N_JOINTS * N_INERTIAL) for _ in range(N_JOINTS)]
    for i, link in enumerate(links):
        w, alpha, acc = link.omega, link.alpha, link.accel
        for j in range(i + 1):
            u, v = jac[j][i]
            # u . moment + v . force (see `_link_wrench`) one parameter of link
            # i at a time: the mass multiplies v . acc; the first moment h the
            # vector h_coef in v . (alpha x h + w x (w x h)) + u . (h x acc);
            # the inertia I the terms of u^T I alpha + (u x w)^T I w.
            h_coef = vsum(cross(v, alpha), cross(cross(v, w), w), cross(acc, u))
            i_coef = tuple(map(add, _symmetric_outer(u, alpha),
                               _symmetric_outer(cross(u, w), w)))
            cols[j][N_INERTIAL * i: N_INERTIAL * (i + 1)] = (dot(v, acc),) + h_coef + i_coef
    return [x for row in cols for x in row]


# ---------------------------------------------------------------- public


def _component_major(*arrays):
    """(B, 3) or (3,) joint arrays -> B and each as a contiguous (3, B) array,
    so that row j (joint j over the batch) is a contiguous (B,) array."""
    arrays = [np.array(a, dtype=float, ndmin=2, copy=False) for a in arrays]
    if any(a.shape != arrays[0].shape for a in arrays):
        arrays = np.broadcast_arrays(*arrays)
    shape = arrays[0].shape
    if len(shape) != 2 or shape[1] != N_JOINTS:
        raise ValueError(f"expected joint arrays of shape (B, {N_JOINTS}), got {shape}")
    return shape[0], [a.T.copy() for a in arrays]


def _run(program: Program, inputs, b: int, shapes=((N_JOINTS,),)) -> list:
    """Evaluate a program on component-major (3, B) inputs: its outputs, in
    order and row-major, fill one (B, *shape) array per shape."""
    outs = [np.empty((b, math.prod(shape))) for shape in shapes]
    program([x for arr in inputs for x in arr], [o[:, k] for o in outs for k in range(o.shape[1])])
    return [o.reshape((b,) + shape) for o, shape in zip(outs, shapes)]


def _per_joint(x) -> tuple:
    """A scalar or (3,) array -> 3 floats."""
    x = np.asarray(x, dtype=float)
    if x.shape != (N_JOINTS,):
        x = np.broadcast_to(x, (N_JOINTS,))
    return tuple(x.tolist())


def friction_torque(qd, viscous, coulomb, velocity_scale: float = 0.0) -> np.ndarray:
    """Viscous + Coulomb joint friction (opposes motion when subtracted).

    velocity_scale > 0 smooths sign(qd) as tanh(qd / scale), which a
    fixed-step simulation needs to avoid chattering around qd = 0."""
    sign = np.tanh(qd / velocity_scale) if velocity_scale > 0 else np.sign(qd)
    return viscous * qd + coulomb * sign


def rigid_body_torque(q, qd, qdd, inertial: np.ndarray, gravity: bool = True) -> np.ndarray:
    """Batched RNEA without friction: (B,3) x3, inertial (3,10) -> (B,3) Nm."""
    b, (q, qd, qdd) = _component_major(q, qd, qdd)
    program = recorded(_rigid_body_tape, _inertial_key(inertial), bool(gravity))
    return _run(program, (np.sin(q), np.cos(q), qd, qdd), b)[0]


def inverse_dynamics(q, qd, qdd, theta: np.ndarray) -> np.ndarray:
    """Joint torque (B,3) Nm that produces qdd: rigid body + friction."""
    inertial, viscous, coulomb = split_parameters(theta)
    _, (velocity,) = _component_major(qd)
    return rigid_body_torque(q, qd, qdd, inertial) + friction_torque(velocity, viscous[:, None], coulomb[:, None]).T


def mass_matrix_and_bias(q, qd, inertial: np.ndarray):
    """M(q) (B,3,3) and bias c(q,qd) + g(q) (B,3): M from each link's joint
    Jacobians (exactly symmetric), the bias from one RNEA pass at qdd = 0."""
    b, (q, qd) = _component_major(q, qd)
    program = recorded(_mass_and_bias_tape, _inertial_key(inertial))
    mass, bias = _run(program, (np.sin(q), np.cos(q), qd), b, ((N_JOINTS, N_JOINTS), (N_JOINTS,)))
    return mass, bias


def forward_dynamics(q, qd, tau, theta, rotor_inertia=0.0, velocity_scale: float = 0.0):
    """Joint accelerations (B,3) rad/s^2 under applied torque tau (B,3) Nm.

    rotor_inertia (3,) kg m^2 is added to M's diagonal: the motors' reflected
    inertia, which the URDF lacks."""
    inertial, viscous, coulomb = split_parameters(theta)
    b, (q, qd, tau) = _component_major(q, qd, tau)
    rotor = _per_joint(rotor_inertia)
    program = recorded(_forward_dynamics_tape, _inertial_key(inertial), rotor)
    net = tau - friction_torque(qd, viscous[:, None], coulomb[:, None], velocity_scale)
    return _run(program, (np.sin(q), np.cos(q), qd, net), b)[0]


def regressor(q, qd, qdd) -> np.ndarray:
    """(B, 3, 36) joint-torque regressor: inertial columns from each link's
    wrench, linear in its 10 parameters, projected on the joints through the
    Jacobians (see `_jacobians`), + friction columns."""
    b, (q, qd, qdd) = _component_major(q, qd, qdd)
    cols = np.zeros((b, N_JOINTS, N_PARAMETERS))
    n = N_INERTIAL * N_JOINTS
    inputs = [x for arr in (np.sin(q), np.cos(q), qd, qdd) for x in arr]
    outputs = [cols[:, j, k] for j in range(N_JOINTS) for k in range(n)]
    recorded(_regressor_tape)(inputs, outputs, zeroed=True)
    for j in range(N_JOINTS):
        cols[:, j, n + j] = qd[j]
        cols[:, j, n + N_JOINTS + j] = np.sign(qd[j])
    return cols


def symplectic_euler_step(q, qd, qdd, dt: float):
    """Semi-implicit Euler, as the paper's twin: velocity first, then position."""
    qd_next = qd + dt * qdd
    return q + dt * qd_next, qd_next
