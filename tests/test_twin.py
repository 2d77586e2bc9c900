"""The simulated twin: CAD model, replayed measured torques, symplectic Euler."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from transdyn.core.layout import expected_rollouts
from transdyn.data import emulator, recordings, robot, twin

CONFIG_PATH = Path(__file__).resolve().parents[1] / "workflow" / "config" / "config.yaml"
ENCODER_RESOLUTION = 3.5e-5  # rad per count at the joint (docs/robot-and-emulator.md)
DT = 0.001


@pytest.fixture(scope="module")
def config():
    with open(CONFIG_PATH) as handle:
        config = yaml.safe_load(handle)
    config["layout"].update(n_test=2, n_validation=1, n_training=1,
                            n_steps_recorded=600, n_prefix=100)
    return config


@pytest.fixture(scope="module", params=["Sines", "GPs"])
def recorded(request, config):
    arrays, _ = emulator.record(request.param, copy.deepcopy(config))
    return request.param, arrays


@pytest.fixture(scope="module")
def twinned(recorded, config):
    dataset, arrays = recorded
    twin_arrays, metadata = twin.make_twin(arrays, config["twin"]["viscous_friction"], DT)
    return dataset, arrays, twin_arrays, metadata


def test_twin_parameters():
    theta = twin.twin_parameters([0.01, 0.02, 0.03])
    cad = robot.cad_parameters()
    np.testing.assert_array_equal(theta[:30], cad[:30])
    np.testing.assert_array_equal(theta[30:33], [0.01, 0.02, 0.03])
    assert np.all(theta[33:36] == 0)  # no Coulomb friction in the published twin


def test_twin_release_format(twinned, config):
    _, arrays, twin_arrays, metadata = twinned
    recordings.check_arrays(twin_arrays, "twin", n_rollouts=expected_rollouts(config["layout"]),
                            min_steps=config["layout"]["n_prefix"] + 1)
    for key in recordings.CHANNELS:
        assert twin_arrays[key].shape == arrays[key].shape, key
        assert twin_arrays[key].dtype == np.float64, key
    # action and torque observation are the replayed signal; desired is kept for reference
    np.testing.assert_array_equal(twin_arrays["measured_torques"], arrays["measured_torques"])
    np.testing.assert_array_equal(twin_arrays["constrained_torques"], arrays["measured_torques"])
    np.testing.assert_array_equal(twin_arrays["desired_torques"], arrays["desired_torques"])
    # starts from the recording's first measured state
    np.testing.assert_array_equal(twin_arrays["measured_angles"][:, 0], arrays["measured_angles"][:, 0])
    np.testing.assert_array_equal(twin_arrays["measured_velocities"][:, 0],
                                  arrays["measured_velocities"][:, 0])
    assert metadata["dt"] == DT and metadata["replayed"] == "measured_torques"
    assert metadata["viscous_friction"] == list(config["twin"]["viscous_friction"])
    # the twin's outputs are not written back into the recording
    assert twin_arrays["measured_torques"] is not arrays["measured_torques"]


def test_twin_recording_matches_a_hand_integrated_aba_replay(twinned, config):
    """make_twin end to end against an independent reference: rollouts 0 and
    the last, their first 100 steps integrated here by symplectic Euler with
    Pinocchio's ABA from the recording's first state, replaying its measured
    torques minus the configured viscous friction."""
    _, arrays, twin_arrays, _ = twinned
    viscous = np.asarray(config["twin"]["viscous_friction"], dtype=float)
    model = robot.pinocchio_model()
    data = model.createData()
    n_rollouts = arrays["measured_angles"].shape[0]
    for s in (0, n_rollouts - 1):
        q = arrays["measured_angles"][s, 0].copy()
        qd = arrays["measured_velocities"][s, 0].copy()
        for t in range(100):
            np.testing.assert_allclose(twin_arrays["measured_angles"][s, t], q, rtol=0, atol=1e-9)
            np.testing.assert_allclose(twin_arrays["measured_velocities"][s, t], qd, rtol=0, atol=1e-7)
            qdd = pin.aba(model, data, q, qd, arrays["measured_torques"][s, t] - viscous * qd)
            qd = qd + DT * qdd
            q = q + DT * qd


def test_twin_diverges_from_the_emulated_recording(twinned):
    """The emulated robot is not its CAD model (rotor inertia, 1.3x torque
    constant, current lag, friction, noise), so the replay drifts off quickly.
    Measured on the 16-rollout, 600-step layout here: mean |angle difference|
    100 steps in is 0.26 rad for Sines and 0.14 rad for GPs (~4000-7400 encoder
    counts, i.e. 70-150x the asserted bound), and 0.03 / 0.007 rad after only 10 steps."""
    _, arrays, twin_arrays, _ = twinned
    diff = np.abs(twin_arrays["measured_angles"] - arrays["measured_angles"])
    assert diff[:, 100].mean() > 100 * ENCODER_RESOLUTION
    # ... and grows: later is worse than earlier
    assert diff[:, 500].mean() > diff[:, 10].mean()


def test_simulate_matches_a_pinocchio_aba_loop(recorded, config):
    """Independent reference: Pinocchio's ABA with viscous friction, symplectic Euler."""
    _, arrays = recorded
    viscous = np.asarray(config["twin"]["viscous_friction"], dtype=float)
    torques = arrays["measured_torques"][:2, :200]
    q0, qd0 = arrays["measured_angles"][:2, 0], arrays["measured_velocities"][:2, 0]
    angles, velocities = twin.simulate(q0, qd0, torques, twin.twin_parameters(viscous), DT)
    model = robot.pinocchio_model()
    data = model.createData()
    for s in range(2):
        q, qd = q0[s].copy(), qd0[s].copy()
        for t in range(torques.shape[1]):
            np.testing.assert_allclose(angles[s, t], q, rtol=0, atol=1e-9)
            np.testing.assert_allclose(velocities[s, t], qd, rtol=0, atol=1e-7)
            qdd = pin.aba(model, data, q, qd, torques[s, t] - viscous * qd)
            qd = qd + DT * qdd
            q = q + DT * qd


def _gravity_equilibrium() -> np.ndarray:
    """By hand from the CAD parameters: joint 1 turns about y through the base;
    the first link's COM lies on that axis, the middle link's is offset by
    (0.028, 0, -0.08) m and the tip link hangs 0.16 m + its COM below joint 3.
    With q2 = q3 = 0 the first moment of links 2 + 3 in joint 1's frame is
    h = (0.0056, 0, -0.01884) kg m; it lies straight below the axis when joint 1
    turns by atan2(h_x, -h_z) = 0.289 rad. Joints 2, 3 turn about x and all COMs
    have y = 0, so gravity exerts no torque on them."""
    inertial = robot.split_parameters(robot.cad_parameters())[0]
    tip_offset = robot.kinematics().placement_translation[2]
    h = inertial[1, 1:4] + inertial[2, 1:4] + inertial[2, 0] * tip_offset
    return np.array([np.arctan2(h[0], -h[2]), 0.0, 0.0])


def test_q_zero_is_not_a_gravity_equilibrium():
    """Pointing straight down (q = 0) is NOT at rest under gravity: the middle
    link's COM is 0.028 m off joint 1's axis, so g_1(0) = -0.2 * 0.028 * 9.81."""
    model = robot.pinocchio_model()
    g0 = pin.computeGeneralizedGravity(model, model.createData(), np.zeros(3))
    np.testing.assert_allclose(g0, [-0.2 * 0.028 * 9.81, 0.0, 0.0], rtol=0, atol=1e-12)
    # the twin started there with zero torque falls off
    theta = twin.twin_parameters([0.0, 0.0, 0.0])
    angles, _ = twin.simulate(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 200, 3)), theta, DT)
    assert abs(angles[0, -1, 0]) > 1e-2


def test_twin_at_rest_at_the_gravity_equilibrium_stays_put():
    q_eq = _gravity_equilibrium()
    np.testing.assert_allclose(q_eq[0], 0.2889, atol=1e-4)
    model = robot.pinocchio_model()
    g = pin.computeGeneralizedGravity(model, model.createData(), q_eq)
    assert np.abs(g).max() < 1e-12
    theta = twin.twin_parameters([0.0, 0.0, 0.0])  # no friction at all
    n_steps = 500  # 0.5 s at dt = 1 ms
    angles, velocities = twin.simulate(q_eq[None], np.zeros((1, 3)), np.zeros((1, n_steps, 3)),
                                       theta, DT)
    assert angles.shape == (1, n_steps, 3)
    np.testing.assert_allclose(angles[0], np.broadcast_to(q_eq, (n_steps, 3)), rtol=0, atol=1e-10)
    np.testing.assert_allclose(velocities[0], 0.0, rtol=0, atol=1e-10)
