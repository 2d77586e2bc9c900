"""The lab emulator on a shrunk layout: release format, actuation, sensing, determinism."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from transdyn.core.layout import expected_rollouts
from transdyn.data import emulator, plant, recordings, robot, safety
from transdyn.data.driver import encoder_resolution

CONFIG_PATH = Path(__file__).resolve().parents[1] / "workflow" / "config" / "config.yaml"
# 4 blocks x (2 + 1 + 1) = 16 rollouts of 600 steps: about 1 s per recording.
SMALL_LAYOUT = {"n_test": 2, "n_validation": 1, "n_training": 1,
                "n_steps_recorded": 600, "n_prefix": 100}
MAX_TORQUE = 0.36


def small_config(n_steps: int = 600, effects: dict | None = None, **emulator_overrides) -> dict:
    """config.yaml on SMALL_LAYOUT; effects: {effect: settings or False} overrides."""
    with open(CONFIG_PATH) as handle:
        config = yaml.safe_load(handle)
    config["layout"].update(SMALL_LAYOUT, n_steps_recorded=n_steps)
    config["emulator"].update(emulator_overrides)
    config["emulator"]["effects"].update(effects or {})
    return config


def effect(config, name):
    return config["emulator"]["effects"][name]


@pytest.fixture(scope="module")
def config():
    return small_config()


@pytest.fixture(scope="module", params=["Sines", "GPs"])
def recorded(request, config):
    arrays, metadata = emulator.record(request.param, copy.deepcopy(config))
    return request.param, arrays, metadata


def _npz_sha256(arrays) -> str:
    buffer = io.BytesIO()
    np.savez(buffer, **{key: arrays[key] for key in recordings.CHANNELS})
    return hashlib.sha256(buffer.getvalue()).hexdigest()


# ---------------------------------------------------------------- format


def test_release_format(recorded, config):
    _, arrays, _ = recorded
    layout = config["layout"]
    block = layout["n_test"] + layout["n_validation"] + layout["n_training"]
    shape = (layout["n_blocks"] * block, layout["n_steps_recorded"], 3)
    assert set(recordings.CHANNELS) <= set(arrays)
    for key in recordings.CHANNELS:
        assert arrays[key].shape == shape, key
        assert arrays[key].dtype == np.float64, key
        assert np.all(np.isfinite(arrays[key])), key
    recordings.check_arrays(arrays, "emulated", n_rollouts=expected_rollouts(layout),
                            min_steps=layout["n_prefix"] + 1)


def test_unknown_dataset_refused(config):
    with pytest.raises(ValueError, match=r"dataset 'Steps': the emulator records \['GPs', 'Sines'\]"):
        emulator.record("Steps", copy.deepcopy(config))


# ---------------------------------------------------------------- torques


def test_constrained_torques_within_motor_limit(recorded):
    _, arrays, _ = recorded
    assert np.abs(arrays["constrained_torques"]).max() <= MAX_TORQUE + 1e-12


def test_measured_torques_within_limit_plus_noise(recorded, config):
    _, arrays, _ = recorded
    bound = MAX_TORQUE + 6 * effect(config, "torque_noise")["std"]
    assert np.abs(arrays["measured_torques"]).max() <= bound


def test_constrained_is_the_safety_layer_of_desired(recorded, config):
    """The driver sees the measured state: replaying the safety layer on the
    recorded desired torques and measured state gives the recorded constrained torques."""
    _, arrays, _ = recorded
    s, t, _ = arrays["desired_torques"].shape
    flat = {key: arrays[key].reshape(s * t, 3) for key in recordings.CHANNELS}
    again = safety.constrain_torques_from_config(
        flat["desired_torques"], flat["measured_angles"], flat["measured_velocities"],
        config["safety"],
    )
    np.testing.assert_array_equal(again, flat["constrained_torques"])


def test_desired_beyond_limit_is_clamped(recorded):
    _, arrays, _ = recorded
    desired, constrained = arrays["desired_torques"], arrays["constrained_torques"]
    beyond = np.abs(desired) > MAX_TORQUE
    # both controller families ask for more than the motors give, at times
    assert beyond.sum() > 100
    assert np.all(np.abs(constrained[beyond]) <= MAX_TORQUE + 1e-12)
    assert np.all(constrained[beyond] != desired[beyond])
    # and the damping term makes constrained differ from desired almost everywhere
    assert np.mean(constrained != desired) > 0.9


def _mean_abs_lagged(measured, constrained, lag):
    """mean |measured[t + lag] - constrained[t]| over all rollouts, steps, joints."""
    n = measured.shape[1] - lag
    return np.abs(measured[:, lag : lag + n] - constrained[:, :n]).mean()


def test_measured_torque_lags_constrained_by_the_latency(recorded, config):
    """A torque sent at t acts over the tick from t + command_latency (its
    middle half a tick later), the current follows it with the loop's 0.4 ms
    lag, and the driver reads the current of `measurement_latency` ticks ago
    (its mean age): so measured[t + k] is closest to constrained[t] for k the
    sum, rounded (1.75 ticks at the defaults)."""
    _, arrays, _ = recorded
    measured, constrained = arrays["measured_torques"], arrays["constrained_torques"]
    age = effect(config, "measurement_latency")
    delay = (effect(config, "command_latency")["ticks"] + 0.5 + effect(config, "current_loop")["time_constant"]
             / config["emulator"]["dt"] + (age["min_ticks"] + age["max_ticks"]) / 2)
    best = int(round(delay))
    lag = {k: _mean_abs_lagged(measured, constrained, k) for k in (best - 1, best, best + 1)}
    # The torque sensor adds i.i.d. N(0, std^2) noise, whose mean absolute value
    # sqrt(2 / pi) * std no alignment can beat; the best lag is strictly below
    # its neighbours, with no margin factor: the smooth GP torques change little
    # per step, so their lags differ by less than the Sines'.
    noise_floor = np.sqrt(2 / np.pi) * effect(config, "torque_noise")["std"]
    assert lag[best] > 0.95 * noise_floor        # 5 %: the sampling error of a mean over ~29k samples is < 1 %
    assert lag[best] < lag[best - 1] and lag[best] < lag[best + 1]
    # The first torque measured is the resting motor's: the current starts at 0,
    # and the first command acts from command_latency into the first tick.
    np.testing.assert_allclose(measured[:, 0], 0.0, atol=6 * effect(config, "torque_noise")["std"])


# ---------------------------------------------------------------- sensing


def test_angles_are_encoder_counts(recorded, config):
    _, arrays, _ = recorded
    counts = arrays["measured_angles"] / encoder_resolution(config["emulator"])
    assert np.abs(counts - np.round(counts)).max() < 1e-6


def test_rollouts_start_at_the_initial_position(recorded, config):
    _, arrays, _ = recorded
    res = encoder_resolution(config["emulator"])
    initial = np.asarray(config["emulator"]["initial_position"])
    first = arrays["measured_angles"][:, 0]
    np.testing.assert_allclose(first, np.broadcast_to(initial, first.shape), rtol=0, atol=res / 2 + 1e-12)


def test_angles_inside_the_hard_stops(recorded, config):
    """The elastic stops sit `margin` beyond the soft limits; at full motor torque
    a static push goes max_torque / stiffness into them, an impact a little more."""
    _, arrays, _ = recorded
    stops = effect(config, "hard_stops")
    depth = 2 * MAX_TORQUE / stops["stiffness"]
    lower = np.asarray(config["safety"]["soft_lower"]) - np.asarray(stops["margin"]) - depth
    upper = np.asarray(config["safety"]["soft_upper"]) + np.asarray(stops["margin"]) + depth
    q = arrays["measured_angles"]
    assert np.all(q >= lower) and np.all(q <= upper)


# ---------------------------------------------------------------- determinism


@pytest.mark.parametrize("dataset", ["Sines", "GPs"])
def test_same_seed_same_bytes_other_seed_other_data(dataset):
    n_steps = 200
    first, _ = emulator.record(dataset, small_config(n_steps))
    again, _ = emulator.record(dataset, small_config(n_steps))
    for key in recordings.CHANNELS:
        np.testing.assert_array_equal(first[key], again[key])
    assert _npz_sha256(first) == _npz_sha256(again)
    seed = small_config()["emulator"]["seed"]
    other, _ = emulator.record(dataset, small_config(n_steps, seed=seed + 1))
    assert _npz_sha256(other) != _npz_sha256(first)
    for key in ("measured_angles", "measured_torques", "desired_torques"):
        assert not np.array_equal(other[key], first[key]), key


def test_seed_drives_the_robot_and_the_dataset_streams():
    """The robot (true parameters) is drawn from the seed alone, shared by both
    datasets; each dataset's controller parameters from (seed, dataset): the
    same seed gives the same draws, another seed other ones."""
    n_steps = 50
    runs = {(d, seed): emulator.record(d, small_config(n_steps, seed=seed))[1]
            for d in ("Sines", "GPs") for seed in (3, 4)}
    again = emulator.record("GPs", small_config(n_steps, seed=3))[1]
    assert again["rollout_controller_parameters"] == runs["GPs", 3]["rollout_controller_parameters"]
    for seed in (3, 4):
        assert runs["Sines", seed]["true_parameters"] == runs["GPs", seed]["true_parameters"]
        assert runs["Sines", seed]["seed"] != runs["GPs", seed]["seed"]
    for d in ("Sines", "GPs"):
        assert runs[d, 3]["true_parameters"] != runs[d, 4]["true_parameters"]
        # (the sine centres are configured, not drawn: compare all parameters at once)
        assert runs[d, 3]["rollout_controller_parameters"] != runs[d, 4]["rollout_controller_parameters"], d


# ---------------------------------------------------------------- metadata


def test_metadata_has_seed_and_every_emulator_parameter(recorded, config):
    dataset, _, metadata = recorded
    em = config["emulator"]
    assert metadata["dataset"] == dataset
    assert metadata["seed"][0] == em["seed"]
    for key, value in em.items():
        assert metadata["emulator"][key] == value, key
    assert metadata["layout"] == config["layout"]
    assert metadata["safety"] == config["safety"]
    # the sidecar is JSON
    json.loads(recordings.metadata_text(metadata))


def test_true_parameters_differ_from_cad_by_a_few_percent(recorded, config):
    _, _, metadata = recorded
    true = np.asarray(metadata["true_parameters"])
    cad = np.asarray(metadata["cad_parameters"])
    np.testing.assert_array_equal(cad, robot.cad_parameters())
    nonzero = cad[:30] != 0
    relative = np.abs(true[:30][nonzero] / cad[:30][nonzero] - 1.0)
    # each entry scales by d_i d_j - 1 ~ scale_std / 2 (N_i + N_j): a mean |.| of
    # about 0.56 scale_std (0.8 of its standard deviation, sqrt(2) scale_std / 2)
    scale = effect(config, "link_parameters")["scale_std"]
    assert 0.3 * scale < relative.mean() < 0.9 * scale
    # the CAD model's structural zeros stay zero
    assert np.all(true[:30][~nonzero] == 0)
    np.testing.assert_array_equal(true[30:33], effect(config, "viscous_friction")["coefficient"])
    np.testing.assert_array_equal(true[33:36], effect(config, "coulomb_friction")["torque"])


def test_plant_from_config(config):
    em = config["emulator"]
    rob = plant.Plant.from_config(em, config["safety"])
    np.testing.assert_allclose(rob.torque_per_amp, 0.18)
    np.testing.assert_allclose(rob.current_time_constant, effect(config, "current_loop")["time_constant"])
    # the current set-point saturates at max_current
    np.testing.assert_allclose(rob.setpoint(np.array([[10.0, -10.0, 0.09]])), [[2.0, -2.0, 0.5]])
    # delivered torque uses the true torque constant (measured uses the driver's):
    # without cogging and droop it is ratio * 0.18 Nm/A * current
    ideal = dataclasses.replace(rob, cogging_torque=np.zeros(0), droop=0.0)
    current, q = np.array([[1.0, -2.0, 0.5]]), np.array([[0.3, -0.2, 1.0]])
    np.testing.assert_allclose(ideal.motor_torque(current, q),
                               current * 0.18 * effect(config, "torque_constant")["ratio"])
    # at zero current only the cogging torque remains, bounded by its harmonics' amplitudes
    cogging = rob.motor_torque(np.zeros((1, 3)), q)
    settings = effect(config, "cogging")
    assert np.all(np.abs(cogging) <= settings["torque"] * sum(settings["harmonics"]) + 1e-15)
    assert np.any(cogging != 0)


def test_pseudo_inertia_round_trip():
    for link in robot.split_parameters(robot.cad_parameters())[0]:
        j = robot.pseudo_inertia(link)
        # hand check of one entry: J[3, 3] is the mass, J[:3, 3] = m c
        assert j[3, 3] == link[0] and np.array_equal(j[:3, 3], link[1:4])
        np.testing.assert_allclose(robot.inertial_from_pseudo_inertia(j), link, rtol=1e-12, atol=1e-18)


def test_cad_links_are_physically_consistent():
    cad = robot.split_parameters(robot.cad_parameters())[0]
    for link in cad:
        assert np.linalg.eigvalsh(robot.pseudo_inertia(link)).min() >= 0


@pytest.mark.parametrize("seed", range(10))
def test_emulated_links_are_physically_consistent(config, seed):
    # independent scaling of the 30 parameters broke this for 9 of 10 seeds (at 4 %)
    em = dict(config["emulator"], seed=seed)
    true = plant.Plant.from_config(em, config["safety"]).inertial
    for link in true.reshape(robot.N_JOINTS, robot.N_INERTIAL):
        assert np.linalg.eigvalsh(robot.pseudo_inertia(link)).min() >= 0
