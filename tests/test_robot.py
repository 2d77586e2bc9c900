"""The batched numpy dynamics of `transdyn.data.robot` against Pinocchio, sample by sample."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from transdyn.data import robot

N = 40  # random states per check
TOL = 1e-10


@pytest.fixture(scope="module")
def model():
    return robot.pinocchio_model()


@pytest.fixture(scope="module")
def data(model):
    return model.createData()


@pytest.fixture(scope="module")
def states():
    """Seeded random (q, qd, qdd), each (N, 3): angles inside the URDF limits,
    velocities away from 0 (so sign(qd) is well defined for Coulomb friction)."""
    rng = np.random.default_rng(1234)
    kin = robot.kinematics()
    q = rng.uniform(kin.lower_limit, kin.upper_limit, size=(N, 3))
    qd = rng.uniform(0.2, 5.0, size=(N, 3)) * rng.choice([-1.0, 1.0], size=(N, 3))
    qdd = rng.normal(scale=20.0, size=(N, 3))
    return q, qd, qdd


@pytest.fixture(scope="module")
def random_theta():
    """Arbitrary (not necessarily physical) parameters with nonzero friction:
    the regressor identity is linear algebra and must hold for any theta."""
    rng = np.random.default_rng(99)
    theta = robot.cad_parameters() * (1.0 + 0.5 * rng.standard_normal(robot.N_PARAMETERS))
    theta += 1e-3 * rng.standard_normal(robot.N_PARAMETERS)
    theta[30:33] = rng.uniform(1e-3, 2e-2, 3)  # viscous
    theta[33:36] = rng.uniform(1e-3, 1e-2, 3)  # Coulomb
    return theta


@pytest.fixture(scope="module")
def physical_theta():
    """CAD inertias perturbed by a few percent (stays positive definite) + friction."""
    rng = np.random.default_rng(7)
    theta = robot.cad_parameters()
    theta[:30] *= 1.0 + 0.05 * rng.standard_normal(30)
    theta[30:33] = [0.0016, 0.002, 0.001]
    theta[33:36] = [0.006, 0.005, 0.004]
    return theta


def _pin_model_with(theta):
    """A copy of the CAD model carrying theta's inertial parameters."""
    m = pin.buildModelFromUrdf(robot.urdf_path())  # fresh: the cached one stays CAD
    inertial, _, _ = robot.split_parameters(theta)
    for i in range(3):
        m.inertias[i + 1] = pin.Inertia.FromDynamicParameters(inertial[i])
    return m


def _friction(qd, theta):
    _, viscous, coulomb = robot.split_parameters(theta)
    return viscous * qd + coulomb * np.sign(qd)


# ---------------------------------------------------------------- CAD model


def test_cad_link_masses():
    inertial, viscous, coulomb = robot.split_parameters(robot.cad_parameters())
    np.testing.assert_allclose(inertial[:, 0], [0.2, 0.2, 0.012], rtol=0, atol=1e-12)
    # the URDF has no friction
    assert np.all(viscous == 0) and np.all(coulomb == 0)


def test_cad_parameters_match_pinocchio_inertias(model):
    theta = robot.cad_parameters()
    assert theta.shape == (robot.N_PARAMETERS,)
    for i in range(3):
        np.testing.assert_array_equal(
            theta[10 * i : 10 * i + 10], model.inertias[i + 1].toDynamicParameters()
        )


def test_split_parameters_refuses_wrong_shape():
    with pytest.raises(ValueError):
        robot.split_parameters(np.zeros(30))


# ---------------------------------------------------------------- inverse dynamics


def test_inverse_dynamics_matches_rnea(model, data, states):
    q, qd, qdd = states
    tau = robot.inverse_dynamics(q, qd, qdd, robot.cad_parameters())
    assert tau.shape == (N, 3)
    expected = np.array([pin.rnea(model, data, q[b], qd[b], qdd[b]) for b in range(N)])
    np.testing.assert_allclose(tau, expected, rtol=0, atol=TOL)


def test_inverse_dynamics_with_other_parameters_matches_rnea(data, states, physical_theta):
    q, qd, qdd = states
    m = _pin_model_with(physical_theta)
    d = m.createData()
    tau = robot.inverse_dynamics(q, qd, qdd, physical_theta)
    expected = np.array([pin.rnea(m, d, q[b], qd[b], qdd[b]) for b in range(N)])
    np.testing.assert_allclose(tau, expected + _friction(qd, physical_theta), rtol=0, atol=TOL)


def test_gravity_flag(model, data, states):
    q, qd, qdd = states
    inertial = robot.split_parameters(robot.cad_parameters())[0]
    with_g = robot.rigid_body_torque(q, qd, qdd, inertial, gravity=True)
    without_g = robot.rigid_body_torque(q, qd, qdd, inertial, gravity=False)
    g = np.array([pin.computeGeneralizedGravity(model, data, q[b]) for b in range(N)])
    np.testing.assert_allclose(with_g - without_g, g, rtol=0, atol=TOL)


def test_single_state_is_a_batch_of_one(model, data, states):
    q, qd, qdd = (x[0] for x in states)
    tau = robot.inverse_dynamics(q, qd, qdd, robot.cad_parameters())
    assert tau.shape == (1, 3)
    np.testing.assert_allclose(tau[0], pin.rnea(model, data, q, qd, qdd), rtol=0, atol=TOL)


def test_friction_torque():
    qd = np.array([[-2.0, 0.0, 0.5]])
    viscous, coulomb = np.array([0.1, 0.2, 0.3]), np.array([0.01, 0.02, 0.03])
    np.testing.assert_allclose(robot.friction_torque(qd, viscous, coulomb),
                               [[-0.2 - 0.01, 0.0, 0.15 + 0.03]])
    smooth = robot.friction_torque(qd, viscous, coulomb, velocity_scale=0.5)
    np.testing.assert_allclose(smooth, [[-0.2 - 0.01 * np.tanh(4.0), 0.0, 0.15 + 0.03 * np.tanh(1.0)]])


# ---------------------------------------------------------------- regressor


def test_regressor_shape_and_friction_columns(states):
    q, qd, qdd = states
    y = robot.regressor(q, qd, qdd)
    assert y.shape == (N, 3, robot.N_PARAMETERS)
    for j in range(3):
        np.testing.assert_array_equal(y[:, j, 30 + j], qd[:, j])
        np.testing.assert_array_equal(y[:, j, 33 + j], np.sign(qd[:, j]))
        others = [k for k in range(3) if k != j]
        assert np.all(y[:, j, [30 + k for k in others]] == 0)
        assert np.all(y[:, j, [33 + k for k in others]] == 0)


@pytest.mark.parametrize("which", ["cad", "random"])
def test_regressor_times_theta_is_inverse_dynamics(states, random_theta, which):
    q, qd, qdd = states
    theta = robot.cad_parameters() if which == "cad" else random_theta
    y = robot.regressor(q, qd, qdd)
    np.testing.assert_allclose(
        y @ theta, robot.inverse_dynamics(q, qd, qdd, theta), rtol=0, atol=TOL
    )


def test_regressor_inertial_columns_match_pinocchio(model, data, states):
    q, qd, qdd = states
    y = robot.regressor(q, qd, qdd)
    expected = np.array(
        [pin.computeJointTorqueRegressor(model, data, q[b], qd[b], qdd[b]) for b in range(N)]
    )
    assert expected.shape == (N, 3, 30)
    np.testing.assert_allclose(y[:, :, :30], expected, rtol=0, atol=TOL)


# ---------------------------------------------------------------- mass matrix, forward dynamics


def test_mass_matrix_and_bias_match_crba_and_nle(model, data, states):
    q, qd, _ = states
    inertial = robot.split_parameters(robot.cad_parameters())[0]
    mass, bias = robot.mass_matrix_and_bias(q, qd, inertial)
    assert mass.shape == (N, 3, 3) and bias.shape == (N, 3)
    for b in range(N):
        upper = np.triu(pin.crba(model, data, q[b]))  # Pinocchio fills the upper triangle
        expected = upper + np.triu(upper, 1).T
        np.testing.assert_allclose(mass[b], expected, rtol=0, atol=TOL)
        np.testing.assert_allclose(
            bias[b], pin.nonLinearEffects(model, data, q[b], qd[b]), rtol=0, atol=TOL
        )
    np.testing.assert_allclose(mass, np.swapaxes(mass, 1, 2), rtol=0, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(mass) > 0)


def test_forward_dynamics_inverts_rnea(model, data, states):
    q, qd, qdd = states
    tau = np.array([pin.rnea(model, data, q[b], qd[b], qdd[b]) for b in range(N)])
    acc = robot.forward_dynamics(q, qd, tau, robot.cad_parameters())
    # M's condition number is ~1e2 and |qdd| ~ 20, so 1e-9 is tight
    np.testing.assert_allclose(acc, qdd, rtol=0, atol=1e-9)


def test_forward_dynamics_matches_aba(model, data, states):
    q, qd, _ = states
    rng = np.random.default_rng(5)
    tau = rng.uniform(-0.36, 0.36, size=(N, 3))
    acc = robot.forward_dynamics(q, qd, tau, robot.cad_parameters())
    expected = np.array([pin.aba(model, data, q[b], qd[b], tau[b]) for b in range(N)])
    np.testing.assert_allclose(acc, expected, rtol=0, atol=1e-9)


def test_forward_dynamics_with_friction_matches_aba(states, physical_theta):
    q, qd, _ = states
    m = _pin_model_with(physical_theta)
    d = m.createData()
    rng = np.random.default_rng(6)
    tau = rng.uniform(-0.36, 0.36, size=(N, 3))
    acc = robot.forward_dynamics(q, qd, tau, physical_theta)
    net = tau - _friction(qd, physical_theta)
    expected = np.array([pin.aba(m, d, q[b], qd[b], net[b]) for b in range(N)])
    np.testing.assert_allclose(acc, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_rotor_inertia_on_one_joint(model, data, states, joint):
    """Only joint `joint` gets rotor inertia J: qdd = solve(M + J e_i e_i^T, tau - nle)."""
    q, qd, _ = states
    rng = np.random.default_rng(10 + joint)
    tau = rng.uniform(-0.36, 0.36, size=(N, 3))
    rotor = np.zeros(3)
    rotor[joint] = 2e-3
    acc = robot.forward_dynamics(q, qd, tau, robot.cad_parameters(), rotor_inertia=rotor)
    for b in range(N):
        upper = np.triu(pin.crba(model, data, q[b]))
        mass = upper + np.triu(upper, 1).T + np.diag(rotor)
        rhs = tau[b] - pin.nonLinearEffects(model, data, q[b], qd[b])
        np.testing.assert_allclose(acc[b], np.linalg.solve(mass, rhs), rtol=0, atol=1e-9)
    free = robot.forward_dynamics(q, qd, tau, robot.cad_parameters())
    assert np.abs(acc - free).max() > 1.0  # 2e-3 kg m^2 is comparable to M: a big change


def test_rotor_inertia_hand_check_last_joint():
    """Hand check at rest at q = 0: gravity balanced by tau = g(q), plus a torque u
    on joint 3 only; M_33 is the tip link's I_xx and M_13 = 0, so Cramer's rule on
    M + J I gives qdd_3 in closed form."""
    theta = robot.cad_parameters()
    inertial = robot.split_parameters(theta)[0]
    q, qd = np.zeros((1, 3)), np.zeros((1, 3))
    mass, gravity = robot.mass_matrix_and_bias(q, qd, inertial)
    # Joint 3 is the tip: its diagonal entry is the lower link's I_xx about its joint.
    np.testing.assert_allclose(mass[0, 2, 2], inertial[2, 4], rtol=1e-12)
    # Joints 1 and 3 are orthogonal (y and x axes) with the tip link's COM on the x axis
    # through joint 3, so M_13 = 0 at q = 0: joint 3 is coupled only to joint 2.
    assert abs(mass[0, 0, 2]) < 1e-15
    u, j = 0.01, 2e-3
    tau = gravity + np.array([[0.0, 0.0, u]])
    acc = robot.forward_dynamics(q, qd, tau, theta, rotor_inertia=[j, j, j])
    m = mass[0] + j * np.eye(3)
    np.testing.assert_allclose(acc[0], np.linalg.solve(m, [0.0, 0.0, u]), rtol=1e-12)
    # Cramer's rule on the tridiagonal M + J I (M_13 = 0): qdd_3 = u * minor_33 / det
    (m11, m12, _), (_, m22, m23), (_, _, m33) = m
    det = m11 * (m22 * m33 - m23**2) - m12 * (m12 * m33)
    np.testing.assert_allclose(acc[0, 2], u * (m11 * m22 - m12**2) / det, rtol=1e-12)
    # A huge rotor inertia on joint 3 stops it.
    stuck = robot.forward_dynamics(q, qd, tau, theta, rotor_inertia=[0.0, 0.0, 1e6])
    assert abs(stuck[0, 2]) < 1e-7


def test_symplectic_euler_updates_velocity_first():
    q, qd, qdd = np.array([[1.0, 0, 0]]), np.array([[2.0, 0, 0]]), np.array([[10.0, 0, 0]])
    q1, qd1 = robot.symplectic_euler_step(q, qd, qdd, 0.1)
    np.testing.assert_allclose(qd1, [[3.0, 0, 0]])
    np.testing.assert_allclose(q1, [[1.3, 0, 0]])  # uses the *new* velocity
