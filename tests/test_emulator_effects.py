"""Each emulator effect: switching it off changes the recording, and its
magnitude acts as configured (a hand-computed value, an exact shift, a
measured resonance)."""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest
import scipy.linalg
import scipy.signal

from transdyn.experiments import ablation
from transdyn.data import emulator, plant, robot
from transdyn.data.plant import EFFECTS, Plant, State

from test_emulator import small_config

TINY = {"n_test": 1, "n_validation": 1, "n_training": 1}


def _tiny(dataset_steps: int = 300, **effects) -> dict:
    config = small_config(dataset_steps, effects=effects)
    config["layout"].update(TINY)
    return config


def _effects(config) -> dict:
    return config["emulator"]["effects"]


def _plant(config) -> Plant:
    return Plant.from_config(config["emulator"], config["safety"])


# ---------------------------------------------------------------- every effect is switchable

#: effects whose configured default does nothing on a short Sines recording,
#: and the setting under which they act instead
ACTIVE = {"hard_stops": {"margin": [0.0, 0.0, 0.0], "stiffness": 20.0, "damping": 0.05}}


@pytest.mark.parametrize("name", EFFECTS)
def test_switching_an_effect_off_changes_the_recording(name):
    on = _tiny(**({name: ACTIVE[name]} if name in ACTIVE else {}))
    if name == "hard_stops":    # soft limits the Sines trajectories cross, so the stops are reached
        on["safety"].update(soft_lower=[-0.2, 0.8, -1.9], soft_upper=[0.2, 1.0, -1.5])
    off = copy.deepcopy(on)
    for gone in (name, *(e for e, needs in plant.NEEDS.items() if name in needs)):
        _effects(off)[gone] = False
    with_effect, metadata = emulator.record("Sines", on)
    without, metadata_off = emulator.record("Sines", off)
    changed = [key for key in with_effect if not np.array_equal(with_effect[key], without[key])]
    assert "measured_angles" in changed or "measured_torques" in changed, name
    # the sidecar says which: the effect's settings, or false
    assert metadata["emulator"]["effects"][name] == _effects(on)[name]
    assert metadata_off["emulator"]["effects"][name] is False


def test_belt_compliance_needs_the_rotor():
    config = _tiny(rotor_inertia=False)
    with pytest.raises(ValueError, match=r"emulator\.effects\.belt_compliance: .* needs emulator\.effects\.rotor_inertia"):
        _plant(config)


def test_too_few_substeps_refused():
    config = _tiny(belt_compliance={"stiffness": [300.0, 300.0, 300.0], "damping_ratio": 0.05, "substeps": 1})
    with pytest.raises(ValueError, match=r"belt_compliance\.substeps: 1 is too few for the belt's \d+ Hz mode; "
                                         r"use at least 3"):
        _plant(config)


# ---------------------------------------------------------------- actuator


def test_current_loop_tick_average_is_the_exact_mean():
    """Under a held set-point the current approaches it as 1 - exp(-t / tau);
    the delivered torque uses the mean over the tick, checked against a fine
    integration: at tau = 0.4 ms the mean of a step is 0.633 of it (the old
    end-of-tick value, 0.918, acted like a 0.09 ms lag)."""
    rob = _plant(_tiny())
    tau, dt = rob.current_time_constant, rob.dt
    end, mean = rob.current_segment(np.array([0.2]), np.array([1.0]), dt)
    fine = np.linspace(0.0, dt, 200_001)
    current = 1.0 + (0.2 - 1.0) * np.exp(-fine / tau)
    np.testing.assert_allclose(end, current[-1], rtol=1e-12)
    np.testing.assert_allclose(mean, np.trapz(current, fine) / dt, rtol=1e-9)
    _, step_mean = rob.current_segment(np.array([0.0]), np.array([1.0]), dt)
    np.testing.assert_allclose(step_mean, 1.0 - tau / dt * (1.0 - np.exp(-dt / tau)))
    assert 0.63 < step_mean[0] < 0.64
    ideal = _plant(_tiny(current_loop=False))
    assert [float(x[0]) for x in ideal.current_segment(np.array([0.2]), np.array([1.0]), dt)] == [1.0, 1.0]


def test_torque_constant_droop_and_ratio_at_the_current_cap():
    config = _tiny(cogging=False)
    rob = _plant(config)
    ratio = _effects(config)["torque_constant"]["ratio"]
    droop = _effects(config)["torque_constant_droop"]["fraction"]
    at_cap = rob.motor_torque(np.array([[2.0, -2.0, 1.0]]), np.zeros((1, 3)))
    # 2 A * 0.18 Nm/A * ratio * (1 - droop |i| / 2 A), by hand
    np.testing.assert_allclose(at_cap, [[0.36 * ratio * (1 - droop), -0.36 * ratio * (1 - droop),
                                         0.18 * ratio * (1 - droop / 2)]], rtol=1e-12)
    assert ratio == pytest.approx(2.5 / 12 / 9 / 0.02, rel=1e-3)   # the data sheet's 0.0231 vs 0.02 Nm/A


def test_cogging_period_is_72_per_motor_revolution_with_its_harmonics():
    """The cogging repeats 72 times per motor revolution; its Fourier series
    over one period has the configured harmonics' amplitudes (0.004 Nm times
    1, 0.3, 0.1 at 72, 144, 216 per revolution) and a phase per joint."""
    config = _tiny()
    rob = _plant(config)
    cogging = _effects(config)["cogging"]
    period = 2 * np.pi / (cogging["periods_per_motor_revolution"] * 9.0)     # joint radians
    q = np.linspace(-1.0, 1.0, 41)[:, None] * np.ones((1, 3))
    zero = np.zeros_like(q)
    np.testing.assert_allclose(rob.motor_torque(zero, q + period), rob.motor_torque(zero, q), atol=1e-12)
    n = 512
    grid = 0.3 + period * np.arange(n)[:, None] / n * np.ones((1, 3))
    spectrum = np.fft.rfft(rob.motor_torque(np.zeros_like(grid), grid), axis=0) * 2 / n
    harmonics = np.asarray(cogging["harmonics"])
    np.testing.assert_allclose(np.abs(spectrum[1:1 + harmonics.size]),
                               cogging["torque"] * harmonics[:, None] * np.ones((1, 3)), rtol=1e-9)
    assert np.abs(spectrum[1 + harmonics.size:]).max() < 1e-12
    phases = np.angle(spectrum[1])
    assert np.ptp(phases) > 0.1      # the joints' motors are not aligned


# ---------------------------------------------------------------- friction


def test_stiction_raises_the_coulomb_level_near_zero_velocity():
    config = _tiny()
    rob = _plant(_tiny(position_friction=False))
    coulomb = np.asarray(_effects(config)["coulomb_friction"]["torque"])
    stiction = _effects(config)["stiction"]
    v = np.array([[0.02], [0.05], [0.5]]) * np.ones((1, 3))
    level = rob.friction_level(v, np.zeros_like(v))
    by_hand = coulomb * (1 + (stiction["breakaway_ratio"] - 1) * np.exp(-(v / stiction["stribeck_velocity"]) ** 2))
    np.testing.assert_allclose(level, by_hand, rtol=1e-12)
    assert np.all(level[0] > 1.4 * coulomb) and np.allclose(level[2], coulomb, rtol=1e-12)


def test_position_dependent_friction_has_the_configured_depth_and_period():
    config = _tiny(stiction=False)
    rob = _plant(config)
    position = _effects(config)["position_friction"]
    q = np.linspace(0.0, 2 * np.pi, 3601)[:, None] * np.ones((1, 3))
    v = np.full_like(q, 1.0)
    level = rob.friction_level(v, q)
    ratio = level.max(axis=0) / level.min(axis=0)
    m = position["modulation"]
    np.testing.assert_allclose(ratio, (1 + m) / (1 - m), rtol=1e-4)
    period = 2 * np.pi / position["periods_per_joint_revolution"]
    np.testing.assert_allclose(rob.friction_level(v, q + period), level, rtol=1e-12)


# ---------------------------------------------------------------- compliance


def _belt_modes_hz(rob: Plant, q: np.ndarray) -> np.ndarray:
    """Undamped modes of rotor + belt + links at pose q (gravity's stiffness,
    ~0.2 Nm/rad against the belts' 300, neglected)."""
    mass, _ = robot.mass_matrix_and_bias(q, np.zeros_like(q), rob.inertial.reshape(3, -1))
    k = np.diag(rob.stiffness)
    stiffness = np.block([[k, -k], [-k, k]])
    inertia = scipy.linalg.block_diag(np.diag(rob.rotor_inertia), mass[0])
    omega2 = scipy.linalg.eigh(stiffness, inertia, eigvals_only=True)
    return np.sqrt(omega2[omega2 > 1.0]) / (2 * np.pi)


def test_belt_resonance_at_the_configured_stiffness():
    """White-noise motor torque on one joint at a time around the hanging pose:
    the frequency response motor torque -> motor velocity peaks (above the
    pendulum modes) where the belt's modes lie (101 and 102 Hz for the two
    upper joints at the defaults; the tip link is too light to show a peak on
    the motor side). Without the belt there is no such peak."""
    quiet = dict(viscous_friction=False, coulomb_friction=False, stiction=False, position_friction=False,
                 cogging=False, hard_stops=False, torque_constant_droop=False)
    config = _tiny(**quiet)
    rob = _plant(config)
    modes = _belt_modes_hz(rob, np.zeros((1, 3)))
    n, rng = 8192, np.random.default_rng(0)
    torque = np.zeros((2, n, 3))
    torque[0, :, 0], torque[1, :, 1] = 0.02 * rng.standard_normal((2, n))
    for compliant in (True, False):
        rob = _plant(config if compliant else _tiny(**quiet, belt_compliance=False))
        state, velocity = State.at_rest(np.zeros((2, 3))), np.empty((2, n, 3))
        for t in range(n):
            state = rob.advance(state, torque[:, t])
            velocity[:, t] = state.vm
        for joint in (0, 1):
            freq, cross = scipy.signal.csd(torque[joint, :, joint], velocity[joint, :, joint], fs=1000, nperseg=1024)
            _, power = scipy.signal.welch(torque[joint, :, joint], fs=1000, nperseg=1024)
            gain = np.abs(cross / power)[freq > 20]
            peaks, _ = scipy.signal.find_peaks(gain, prominence=0.1 * gain.max())
            found = freq[freq > 20][peaks]
            if compliant:
                assert found.size == 1, found
                # 3 % covers the 1 Hz bins and symplectic Euler's slight stiffening at h = dt / 3
                assert np.min(np.abs(found[0] / modes - 1)) < 0.03, (found, modes)
            else:
                assert found.size == 0, found


def test_encoder_reads_the_motor_not_the_link():
    """Under a steady torque the belt stretches: motor and link angles differ
    by torque / stiffness, and the driver reports the motor's."""
    config = _tiny(encoder=False, cogging=False)
    rob = _plant(config)
    state = State.at_rest(np.zeros((1, 3)))
    state.qm = state.qm + 1e-3       # a stretched belt
    from transdyn.data.driver import Driver

    driver = Driver(config["emulator"], state.qm)
    angle, _, _ = driver.read(state)
    np.testing.assert_array_equal(angle, state.qm)
    assert not np.array_equal(angle, state.ql)
    after = rob.advance(state, np.zeros((1, 3)))
    # the stretched belt pulls the rotor back with k * 1e-3
    assert np.all(after.vm < 0) and np.all(after.vl > 0)


# ---------------------------------------------------------------- sensing and timing


def _open_loop(**effects) -> dict:
    """GPs (open loop) with a state-independent safety layer: no damping, soft
    limits (and so the stops) far away, no torque noise. The applied torques
    are then the same whatever the robot does."""
    config = _tiny(400, **{"torque_noise": False, "measurement_latency": False, "loop_jitter": False, **effects})
    config["safety"].update(kd=[0.0, 0.0, 0.0], soft_lower=[-50.0] * 3, soft_upper=[50.0] * 3)
    return config


@pytest.mark.parametrize("ticks", [1, 2])
def test_command_latency_shifts_the_measured_torque_by_exactly_k_ticks(ticks):
    base, _ = emulator.record("GPs", _open_loop(command_latency=False))
    late, _ = emulator.record("GPs", _open_loop(command_latency={"ticks": ticks}))
    np.testing.assert_array_equal(base["constrained_torques"], late["constrained_torques"])
    np.testing.assert_array_equal(late["measured_torques"][:, ticks:], base["measured_torques"][:, :-ticks])
    np.testing.assert_array_equal(late["measured_torques"][:, :ticks], 0.0)


@pytest.mark.parametrize("ticks", [1, 2])
def test_measurement_latency_shifts_every_measurement_by_exactly_k_ticks(ticks):
    base, _ = emulator.record("GPs", _open_loop(measurement_latency=False))
    fixed_age = {"min_ticks": ticks, "max_ticks": ticks, "clock_drift": 0.0}
    late, _ = emulator.record("GPs", _open_loop(measurement_latency=fixed_age))
    for key in ("measured_angles", "measured_velocities", "measured_torques"):
        np.testing.assert_array_equal(late[key][:, ticks:], base[key][:, :-ticks], err_msg=key)
        np.testing.assert_array_equal(late[key][:, :ticks], base[key][:, :1].repeat(ticks, axis=1), err_msg=key)


def test_velocity_is_the_filtered_encoder_difference():
    """The board filters the difference of its own successive counts; with
    samples read whole ticks old (here 1) the recording shows that relation
    between the reported angles and velocities exactly."""
    config = _tiny(measurement_latency={"min_ticks": 1.0, "max_ticks": 1.0, "clock_drift": 0.0})
    arrays, _ = emulator.record("Sines", config)
    q, v = arrays["measured_angles"], arrays["measured_velocities"]
    gain = 1 - np.exp(-config["emulator"]["dt"] / _effects(config)["velocity_estimate"]["filter_time_constant"])
    raw = np.diff(q, axis=1) / config["emulator"]["dt"]
    np.testing.assert_allclose(v[:, 1:], v[:, :-1] + gain * (raw - v[:, :-1]), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(v[:, 0], 0.0)
    # switched off, the driver reports the true motor velocity: not the filter of the counts
    true_v, _ = emulator.record("Sines", _tiny(velocity_estimate=False))
    q, v = true_v["measured_angles"], true_v["measured_velocities"]
    assert np.abs(v[:, 1:] - (v[:, :-1] + gain * (np.diff(q, axis=1) / 0.001 - v[:, :-1]))).max() > 0.01


def test_torque_noise_has_the_configured_std():
    """The measured torque does not feed back (the controllers and the safety
    layer read angles and velocities), so with and without noise the robot
    moves the same and the difference is the noise alone."""
    config = _tiny(600)
    noisy, _ = emulator.record("Sines", config)
    clean, _ = emulator.record("Sines", _tiny(600, torque_noise=False))
    np.testing.assert_array_equal(noisy["measured_angles"], clean["measured_angles"])
    noise = noisy["measured_torques"] - clean["measured_torques"]
    # 12 x 600 x 3 = 21600 draws: the sample std is within 2 % of the true one (4.8 sigma)
    np.testing.assert_allclose(noise.std(), _effects(config)["torque_noise"]["std"], rtol=0.02)


# ---------------------------------------------------------------- limits


def test_hard_stops_are_elastic_and_only_push():
    rob = _plant(_tiny())
    lower, k, c = rob.stop_lower, rob.stop_stiffness, rob.stop_damping
    q = np.array([lower - 0.01])
    np.testing.assert_allclose(rob.stop_torque(q, np.zeros((1, 3))), 0.01 * k, rtol=1e-12)
    # moving further in, the damper adds; leaving fast, it never pulls
    np.testing.assert_allclose(rob.stop_torque(q, np.full((1, 3), -1.0)), 0.01 * k + c, rtol=1e-12)
    assert np.all(rob.stop_torque(q, np.full((1, 3), 100.0)) == 0.0)
    assert np.all(rob.stop_torque(np.array([rob.stop_upper + 0.01]), np.zeros((1, 3))) < 0)
    assert rob.stop_torque(np.zeros((1, 3)), np.zeros((1, 3))) == 0.0


def test_safety_limit_rule_acts_before_the_stops():
    """The stops sit beyond the soft limits, so an open-loop GP rollout that
    drifts past a soft limit meets the driver's pull-back first: the recorded
    constrained torque there is not what it would be without rule 4."""
    from transdyn.data import safety

    config = small_config(1500)
    arrays, _ = emulator.record("GPs", config)
    q = arrays["measured_angles"]
    beyond = (q < config["safety"]["soft_lower"]) | (q > config["safety"]["soft_upper"])
    assert beyond.sum() > 10
    no_limits = dict(config["safety"], soft_lower=[-50.0] * 3, soft_upper=[50.0] * 3)
    unlimited = safety.constrain_torques_from_config(arrays["desired_torques"], q,
                                                     arrays["measured_velocities"], no_limits)
    assert np.all((unlimited != arrays["constrained_torques"])[beyond])
    rob = _plant(config)
    assert np.all(rob.stop_lower < config["safety"]["soft_lower"])
    assert np.all(rob.stop_upper > config["safety"]["soft_upper"])


# ---------------------------------------------------------------- rigid body


def test_rotor_inertia_adds_to_the_mass_matrix_when_rigid():
    """Without the belts, one tick from rest under a torque is one forward-
    dynamics step with the rotor on M's diagonal (friction, cogging and the
    current lag off, so the applied torque is exactly the command)."""
    quiet = dict(belt_compliance=False, viscous_friction=False, coulomb_friction=False, stiction=False,
                 position_friction=False, cogging=False, current_loop=False, torque_constant=False,
                 torque_constant_droop=False)
    config = _tiny(**quiet)
    rob = _plant(config)
    q0 = np.array([[0.1, 0.9, -1.7]])
    tau = np.array([[0.05, -0.02, 0.01]])
    after = rob.advance(State.at_rest(q0), tau)
    theta = np.concatenate([rob.inertial, np.zeros(6)])
    qdd = robot.forward_dynamics(q0, np.zeros((1, 3)), tau, theta, _effects(config)["rotor_inertia"]["inertia"])
    np.testing.assert_allclose(after.vm, 0.001 * qdd, rtol=1e-10)
    np.testing.assert_array_equal(after.qm, after.ql)


def test_friction_on_the_bare_tip_link_does_not_chatter():
    """Rigid, without the rotor, the tip link (1e-4 kg m^2) against a Coulomb
    slope of up to 1.1 Nms/rad: one explicit step per tick (dt * slope / J ~ 10)
    would flip the velocity's sign every tick; the plant takes enough
    substeps that it decays without overshoot. (The smoothed sign is the
    friction without `presliding`.)"""
    config = _tiny(rotor_inertia=False, belt_compliance=False, hard_stops=False, presliding=False, cogging=False)
    rob = _plant(config)
    assert rob.rigid_substeps >= 10 and _plant(_tiny(belt_compliance=False, presliding=False)).rigid_substeps <= 2
    state = State.at_rest(np.zeros((1, 3)))
    state.vm = state.vl = np.full((1, 3), 0.02)
    speeds = []
    for _ in range(30):
        state = rob.advance(state, np.zeros((1, 3)))
        speeds.append(state.vm[0, 2])
    speeds = np.array(speeds)
    # (gravity's small pull at the hanging pose, the CAD links' centres of mass
    # being slightly off-axis, may carry it just past zero once; it then creeps)
    sign_changes = np.count_nonzero(np.diff(np.sign(speeds)))
    assert sign_changes <= 1 and np.abs(speeds).max() < 0.02 and abs(speeds[-1]) < 1e-3, speeds


def test_inverse_3x3_matches_numpy():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((50, 3, 3))
    spd = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    np.testing.assert_allclose(plant.inverse_3x3(spd), np.linalg.inv(spd), rtol=1e-10, atol=1e-12)



#: the smallest layout whose test rollouts hold shared start indices at p = 10
ABLATION_LAYOUT = {"n_test": 2, "n_validation": 1, "n_training": 2, "n_steps_recorded": 2200, "n_prefix": 1000}


def test_ablation_shares_are_the_exact_shapley_values_and_add_up():
    """Two units, every order: each unit's share is, by hand from the four
    recordings, 1/2 [f(it) - f(none)] + 1/2 [f(both) - f(the other)], over
    f(both) - f(none); the shares sum to 1."""
    config = small_config()
    units = ["encoder", "velocity_estimate"]
    table = ablation.run(config, n_orders=None, datasets=("Sines",), models=("linear-his10",), only=units,
                         layout=ABLATION_LAYOUT, horizons=(1,))
    reduced = copy.deepcopy(config)
    reduced["layout"].update(ABLATION_LAYOUT)
    others = {e for e in EFFECTS if e not in units}
    f = {}
    for on in ((), ("encoder",), ("velocity_estimate",), tuple(units)):
        arrays, _ = emulator.record("Sines", ablation.configured(reduced, others | set(on)))
        f[on] = ablation.quantities(arrays, reduced, ("linear-his10",), (1,))
    for kind in ablation.SPLITS:
        q = ("linear-his10", kind, 1)
        gap = f[tuple(units)][q] - f[()][q]
        by_hand = 0.5 * (f[("encoder",)][q] - f[()][q]) + 0.5 * (f[tuple(units)][q] - f[("velocity_estimate",)][q])
        shares = table[(table.split == kind) & table.share.notna()].set_index("unit").share
        np.testing.assert_allclose(shares["encoder"], by_hand / gap, rtol=1e-9)
        np.testing.assert_allclose(shares.sum(), 1.0, rtol=1e-12)
        ends = table[(table.split == kind) & table.error.notna()].set_index("unit").error
        np.testing.assert_allclose(ends[ablation.ALL_ON], f[tuple(units)][q], rtol=1e-12)


def test_ablation_over_the_groups_from_the_cad_model():
    """One random order of the seven groups: with every effect off the
    emulator is its CAD twin (sysid exact); the shares add up to 1, and the
    hard stops, never reached, are marked so."""
    table = ablation.run(small_config(), units="groups", n_orders=1, datasets=("Sines",), models=("sysid-ls",),
                         layout=ABLATION_LAYOUT, horizons=(1,))
    ends = table[table.error.notna()].set_index(["unit", "split"]).error
    assert ends[ablation.ALL_OFF, "iid"] < 1e-6 and ends[ablation.SIM, "iid"] < 1e-6
    assert ends[ablation.ALL_ON, "iid"] > 100 * ends[ablation.SIM, "iid"]
    shares = table[table.share.notna()]
    assert sorted(shares.unit.unique()) == sorted(ablation.GROUPS)
    np.testing.assert_allclose(shares.groupby("split").share.sum(), 1.0, rtol=1e-12)
    assert shares.set_index(["unit", "split"]).not_reached["limits", "iid"]
    text = ablation.format_table(table)
    assert text.startswith("**Sines**") and "| sum | 100 | 100 |" in text


def test_ablation_orders_respect_what_each_effect_acts_through():
    members = ablation.unit_effects("effects")
    for order in ablation.orders(members, set(), n_orders=200, seed=1):
        assert sorted(order) == sorted(EFFECTS)
        for effect, needs in plant.NEEDS.items():
            assert all(order.index(need) < order.index(effect) for need in needs), (effect, order)
    # two free units: both orders; the belt without the rotor: one
    assert len(ablation.orders({"a": ("encoder",), "b": ("torque_noise",)}, set(), None)) == 2
    assert ablation.orders({"a": ("belt_compliance",), "b": ("rotor_inertia",)}, set(), None) == [("b", "a")]


def test_the_ablation_command_writes_its_page_and_table(tmp_path, capsys):
    """One unit on the reduced default layout: the page says what made it,
    its one share is 100 %, and the CSV beside it holds the long table."""
    from transdyn import cli

    out = tmp_path / "ablation.md"
    argv = ["emulator-ablation", "--only", "encoder", "--orders", "1", "--datasets", "Sines",
            "--models", "sysid-ls", "--out", str(out)]
    assert cli.main(argv) == 0
    text = out.read_text()
    assert text.startswith("<!-- generated by `transdyn emulator-ablation --only encoder --orders 1")
    assert "## per effect, base: none" in text
    assert "| encoder | 100 | 100 | 100 | 100 | 100 | 100 |" in text
    table = pd.read_csv(out.with_suffix(".csv"))
    assert len(table) == 3 * 2 * 3 + 2 * 3        # the ends x (splits x horizons), the unit's shares
    assert text in capsys.readouterr().out


def test_ablation_refuses_an_unknown_unit():
    with pytest.raises(KeyError, match=r"emulator ablation: no effect 'gravity'; effects: link_parameters"):
        ablation.run(small_config(), only=["gravity"])
    with pytest.raises(ValueError, match=r"--units 'joints': expected 'effects' or 'groups'"):
        ablation.unit_effects("joints")


# ---------------------------------------------------------------- config


@pytest.mark.parametrize("name,value,message", [
    ("stiction", {"breakaway_ratio": 0.5, "stribeck_velocity": 0.05},
     "'emulator.effects.stiction.breakaway_ratio': 0.5 is less than the minimum of 1"),
    ("cogging", True, "'emulator.effects.cogging': True: expected false (the effect off) or a mapping of its settings"),
    ("encoder", {"counts_per_motor_revolution": 20000, "bits": 3},
     "'emulator.effects.encoder': Additional properties are not allowed ('bits' was unexpected)"),
    ("hard_stops", {"margin": [0.1, 0.1], "stiffness": 20.0, "damping": 0.05},
     "'emulator.effects.hard_stops.margin': [0.1, 0.1] is too short"),
])
def test_a_bad_effect_is_named_with_what_is_wrong(name, value, message):
    from transdyn.core.config import ConfigError, validate

    config = small_config()
    _effects(config)[name] = value
    with pytest.raises(ConfigError) as err:
        validate(config)
    assert str(err.value) == f"config key {message}"


def test_every_effect_must_be_listed():
    from transdyn.core.config import ConfigError, validate

    config = small_config()
    del _effects(config)["cogging"]
    with pytest.raises(ConfigError, match=r"'emulator.effects': 'cogging' is a required property"):
        validate(config)
