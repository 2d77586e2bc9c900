"""Hand-computed checks of each rule of the safety layer."""

import numpy as np
import pytest

from transdyn.data.safety import constrain_torques, constrain_torques_from_config

# Same values as workflow/config/config.yaml `safety:`.
CFG = {
    "max_torque": 0.36,
    "kd": [0.08, 0.08, 0.04],
    "soft_lower": [-1.6, -1.4, -3.1],
    "soft_upper": [1.6, 4.5, 3.1],
    "limit_kp": 2.0,
    "limit_kd": 0.02,
}


def _one(desired, q=(0.0, 0.0, 0.0), qdot=(0.0, 0.0, 0.0)):
    """Constrain a single rollout's (3,) torques; returns (3,)."""
    out = constrain_torques_from_config(
        np.array([desired], float), np.array([q], float), np.array([qdot], float), CFG)
    assert out.shape == (1, 3)
    return out[0]


def test_clamp():
    np.testing.assert_allclose(_one([0.5, -0.5, 0.2]), [0.36, -0.36, 0.2])


def test_damping():
    # 0.1 - 0.08 * 1 = 0.02; joint 2 has kd 0.04: 0.1 - 0.04 * 1 = 0.06
    np.testing.assert_allclose(_one([0.1, 0.1, 0.1], qdot=[1.0, 1.0, 1.0]),
                               [0.02, 0.02, 0.06])


def test_damping_after_clamp():
    # clamp 1.0 -> 0.36, minus 0.08 * 1.0 = 0.28, second clamp keeps 0.28
    np.testing.assert_allclose(_one([1.0, 0.0, 0.0], qdot=[1.0, 0.0, 0.0])[0], 0.28)


def test_negative_side():
    # -1.0 -> -0.36, minus 0.08 * (-1.0) -> -0.28
    np.testing.assert_allclose(_one([-1.0, 0.0, 0.0], qdot=[-1.0, 0.0, 0.0])[0], -0.28)
    # -0.3 with qdot 2: -0.3 - 0.16 = -0.46, second clamp -> -0.36
    np.testing.assert_allclose(_one([-0.3, 0.0, 0.0], qdot=[2.0, 0.0, 0.0])[0], -0.36)


def test_soft_upper_limit_removes_outward_torque_and_pulls_back():
    # joint 0 at 1.7 > 1.6, desired 0.2 outward, qdot 0.5:
    # damping 0.2 - 0.04 = 0.16; outward part removed -> 0;
    # pull 2 * (1.6 - 1.7) - 0.02 * 0.5 = -0.21
    tau = _one([0.2, 0.0, 0.0], q=[1.7, 0.0, 0.0], qdot=[0.5, 0.0, 0.0])
    np.testing.assert_allclose(tau, [-0.21, 0.0, 0.0])


def test_soft_upper_limit_keeps_inward_torque():
    # joint 0 at 1.7, desired -0.1 (inward), qdot 0: -0.1 + 2 * (-0.1) = -0.3
    np.testing.assert_allclose(_one([-0.1, 0.0, 0.0], q=[1.7, 0.0, 0.0])[0], -0.3)


def test_soft_lower_limit_removes_outward_torque_and_pulls_back():
    # joint 1 at -1.5 < -1.4, desired -0.3 outward, qdot -1:
    # damping -0.3 + 0.08 = -0.22; outward part removed -> 0;
    # pull 2 * (-1.4 + 1.5) - 0.02 * (-1) = 0.22
    tau = _one([0.0, -0.3, 0.0], q=[0.0, -1.5, 0.0], qdot=[0.0, -1.0, 0.0])
    np.testing.assert_allclose(tau, [0.0, 0.22, 0.0])


def test_soft_lower_limit_keeps_inward_torque():
    # joint 2 at -3.2 < -3.1, desired 0.1 (inward), qdot 0: 0.1 + 2 * 0.1 = 0.3
    np.testing.assert_allclose(_one([0.0, 0.0, 0.1], q=[0.0, 0.0, -3.2])[2], 0.3)


def test_inside_limits_untouched_by_rule_4():
    # q exactly at the limit is not beyond it
    np.testing.assert_allclose(_one([0.2, 0.0, 0.0], q=[1.6, 0.0, 0.0])[0], 0.2)


def test_final_clamp_bounds_pull():
    # joint 0 at 2.0: pull 2 * (1.6 - 2.0) = -0.8 -> clamped to -0.36
    np.testing.assert_allclose(_one([0.0, 0.0, 0.0], q=[2.0, 0.0, 0.0])[0], -0.36)


# Distinct values for every key, so a wrapper passing one key as another shows.
CFG2 = {"max_torque": 0.5, "kd": [0.1, 0.2, 0.3], "soft_lower": [-1.0, -1.0, -1.0],
        "soft_upper": [1.0, 1.0, 1.0], "limit_kp": 3.0, "limit_kd": 0.05}
DESIRED2 = [[0.7, -0.2, 0.1], [0.3, 0.0, -0.4], [0.1, 0.9, 0.0]]
Q2 = [[0.0, 0.0, 0.0], [1.1, 0.0, -1.1], [-1.05, 0.5, 1.0]]
QDOT2 = [[1.0, -1.0, 0.5], [0.2, 0.0, -0.4], [0.0, -2.0, 0.0]]
EXPECTED2 = [
    # inside the limits: clamp 0.7 -> 0.5, - 0.1 * 1 = 0.4; -0.2 + 0.2 * 1 = 0; 0.1 - 0.3 * 0.5 = -0.05
    [0.4, 0.0, -0.05],
    # joint 0 above: 0.3 - 0.02 = 0.28 outward, dropped; pull 3 * (1 - 1.1) - 0.05 * 0.2 = -0.31
    # joint 2 below: -0.4 + 0.12 = -0.28 outward, dropped; pull 3 * (-1 + 1.1) - 0.05 * (-0.4) = 0.32
    [-0.31, 0.0, 0.32],
    # joint 0 below, 0.1 inward kept: 0.1 + 3 * (-1 + 1.05) = 0.25;
    # joint 1: 0.9 -> 0.5, + 0.2 * 2 = 0.9 -> 0.5; joint 2 exactly at the limit: untouched, 0
    [0.25, 0.5, 0.0],
]


@pytest.mark.parametrize("api", ["keywords", "config"])
def test_both_apis_against_hand_computed_batch(api):
    desired, q, qdot = (np.array(x, float) for x in (DESIRED2, Q2, QDOT2))
    if api == "keywords":
        tau = constrain_torques(desired, q, qdot, **CFG2)
    else:
        tau = constrain_torques_from_config(desired, q, qdot, dict(CFG2, unrelated_key=1.0))
    np.testing.assert_allclose(tau, EXPECTED2, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_inputs_bounded_by_max_torque(seed):
    rng = np.random.default_rng(seed)
    desired = rng.normal(scale=2.0, size=(1000, 3))
    q = rng.uniform(-6.0, 6.0, size=(1000, 3))        # many beyond soft limits
    qdot = rng.normal(scale=20.0, size=(1000, 3))
    tau = constrain_torques_from_config(desired, q, qdot, CFG)
    assert tau.shape == (1000, 3)
    assert np.all(np.abs(tau) <= 0.36)
    # beyond a limit the result never pushes further out unless damping does
    above = q > np.array(CFG["soft_upper"])
    assert np.all(tau[above & (qdot >= 0)] <= 0)
