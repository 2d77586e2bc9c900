"""The emulator's effects on constructed cases, against numbers: friction
that sticks below breakaway and slides above it, pre-sliding hysteresis,
friction that stays passive at speed, the driver's timing (a torque acts
within the tick it was computed for, measurements of a random age), loop
jitter and lost frames per board,
session drift, and the random streams that keep effects independent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.stats

from transdyn.data import emulator, robot
from transdyn.data.driver import Driver, encoder_resolution
from transdyn.data.plant import Plant, State

from test_emulator import small_config

Q0 = np.array([[0.0, 0.9, -1.7]])
#: everything that would blur a hand-computed number off; friction and the rotor stay
QUIET = dict(belt_compliance=False, cogging=False, current_loop=False, torque_constant=False,
             torque_constant_droop=False, position_friction=False, hard_stops=False, session_drift=False)


#: the driver's timing alone: a rigid, frictionless, ideal actuator and exact sensing
TIMING_ONLY = dict(QUIET, viscous_friction=False, coulomb_friction=False, stiction=False, presliding=False,
                   loop_jitter=False, encoder=False, velocity_estimate=False, torque_noise=False)



def _config(**effects) -> dict:
    return small_config(300, effects=effects)


def _plant(**effects) -> Plant:
    config = _config(**effects)
    return Plant.from_config(config["emulator"], config["safety"])


def _hold(rob: Plant, load: np.ndarray, ticks: int) -> State:
    """`ticks` ticks from rest at Q0 under gravity's torque plus `load`: with
    the actuator ideal (QUIET) the joints feel `load` alone, until they move."""
    _, bias = robot.mass_matrix_and_bias(Q0, np.zeros((1, 3)), rob.inertial.reshape(3, -1))
    state = State.at_rest(Q0)
    for _ in range(ticks):
        state = rob.advance(state, bias + load)
    return state


# ---------------------------------------------------------------- friction that sticks


def test_a_load_below_breakaway_holds_and_one_above_slides():
    """LuGre: below the breakaway level (1.5 x Coulomb: 9, 9, 6 mNm) the
    joint holds after deflecting the bristles by load / stiffness; above it,
    it slides. The smoothed sign it replaces creeps under the same load."""
    config = _config(**QUIET)
    coulomb = np.asarray(config["emulator"]["effects"]["coulomb_friction"]["torque"])
    breakaway = coulomb * config["emulator"]["effects"]["stiction"]["breakaway_ratio"]
    stiffness = np.asarray(config["emulator"]["effects"]["presliding"]["stiffness"])
    below = 0.5 * coulomb
    held = _hold(_plant(**QUIET), below, 2000)
    np.testing.assert_allclose(held.bristle[0], below / stiffness, rtol=0.01)
    assert np.abs(held.vm).max() < 1e-9
    assert np.all(np.abs(held.qm - Q0) < 2.0 * below / stiffness)          # 0.05-0.13 mrad
    slid = _hold(_plant(**QUIET), 1.2 * breakaway, 300)
    assert np.all(slid.qm - Q0 > 100 * breakaway / stiffness), slid.qm - Q0   # tens of mrad
    crept = _hold(_plant(**QUIET, presliding=False), below, 2000)
    assert np.all(crept.vm > 1e-3), crept.vm                                  # mrad/s, never stops


def _prescribed(amplitude: float, **effects):
    """The friction of joint 0 under a prescribed slow sine displacement
    (0.5 Hz, two periods, the second kept): (displacement, friction)."""
    rob = _plant(**QUIET, viscous_friction=False, stiction=False, **effects)
    h, n = 1e-4, 40_000
    t = np.arange(n) * h
    x = amplitude * np.sin(np.pi * t)
    v = amplitude * np.pi * np.cos(np.pi * t)
    bristle, force = np.zeros((1, 3)), np.empty(n)
    for k in range(n):
        f, bristle = rob.friction(np.full((1, 3), v[k]), np.zeros((1, 3)), bristle, h)
        force[k] = f[0, 0]
    return x[n // 2:], force[n // 2:], rob


def _loop_area(x, force) -> float:
    return abs(float(np.sum(0.5 * (force[1:] + force[:-1]) * np.diff(x))))


def test_presliding_is_a_spring_below_its_range_and_a_hysteresis_loop_beyond():
    """Under a displacement of 20 % of the pre-sliding range (1e-4 rad) the
    friction is the bristles' spring, stiffness x displacement, with almost no
    loop; at 10x the range it saturates at the Coulomb level and the loop
    encloses nearly 4 x Coulomb x amplitude (the dissipation per cycle).
    Right after a reversal from sliding the bristles deflect twice as fast
    as the joint moves (LuGre: dz/dx = 1 + stiffness |z| / level = 2), so
    the friction's slope is twice the stiffness (seen with the bristle
    damping off, whose term dominates the slope where v ~ 0)."""
    rob = _plant()
    coulomb, stiffness = rob.coulomb[0], rob.bristle_stiffness[0]
    span = coulomb / stiffness                                     # 1e-4 rad
    x, force, _ = _prescribed(0.2 * span)
    slope = np.polyfit(x, force, 1)[0]
    assert slope == pytest.approx(stiffness, rel=0.12)
    assert _loop_area(x, force) < 0.1 * 4 * coulomb * 0.2 * span
    x, force, _ = _prescribed(10 * span)
    assert np.abs(force).max() == pytest.approx(coulomb, rel=1e-3)
    assert _loop_area(x, force) == pytest.approx(4 * coulomb * 10 * span, rel=0.1)
    x, force, _ = _prescribed(10 * span, presliding={"stiffness": [60.0, 60.0, 40.0], "damping": [0.0] * 3,
                                                              "damping_velocity": 0.05})
    turn = np.argmax(x)
    local = np.polyfit(x[turn + 1:turn + 200], force[turn + 1:turn + 200], 1)[0]
    assert local == pytest.approx(2 * stiffness, rel=0.02)


def _reversal_peaks(rob: Plant, amplitude: float, omega: float) -> np.ndarray:
    """Under a prescribed sine displacement of `amplitude` rad at `omega`
    rad/s (two periods, at the default plant's substep: the belts' 3 per
    tick), the largest |friction| around each velocity reversal: (4, 3), Nm."""
    h = rob.dt / 3
    t = np.arange(int(round(4 * np.pi / omega / h))) * h
    v = np.repeat((amplitude * omega * np.cos(omega * t))[:, None], 3, axis=1)
    bristle, force = np.zeros((1, 3)), np.empty_like(v)
    for k in range(t.size):
        f, bristle = rob.friction(v[k:k + 1], np.zeros((1, 3)), bristle, h)
        force[k] = f[0]
    # around reversal k: from the speed peak before it to the one after it
    edges = np.searchsorted(t, np.arange(5) * np.pi / omega)     # the speed peaks, the last at the end
    return np.array([np.abs(force[lo:hi]).max(axis=0) for lo, hi in zip(edges[:-1], edges[1:])])


@pytest.mark.parametrize("omega", [20.0, 40.0])
def test_lugre_friction_stays_within_breakaway_at_every_reversal(omega):
    """A 0.5 rad sine at 20 and 40 rad/s (viscous friction off): with the
    bristles' damping fading over damping_velocity, friction never exceeds
    1.05 x the breakaway level (9, 9, 6 mNm) at any of the four reversals.
    The constant damping it replaces peaks above 4x breakaway there (~43
    mNm), and the plant now refuses it as not passive."""
    rob = _plant(**QUIET, viscous_friction=False)
    breakaway = rob.coulomb * rob.stiction_ratio
    peaks = _reversal_peaks(rob, 0.5, omega)
    assert peaks.shape == (4, 3)
    assert np.all(peaks <= 1.05 * breakaway), peaks / breakaway
    constant = dataclasses.replace(rob, damping_velocity=1e12)
    assert np.all(_reversal_peaks(constant, 0.5, omega) > 4 * breakaway)
    with pytest.raises(ValueError, match="presliding.*not passive"):
        constant.check_passive()


def test_viscous_friction_adds_its_coefficient_times_the_velocity():
    """At speeds far above the Stribeck velocity the Coulomb level is flat,
    so friction(2 rad/s) - friction(1 rad/s) is the viscous coefficient."""
    config = _config(presliding=False)
    rob = Plant.from_config(config["emulator"], config["safety"])
    zero = np.zeros((1, 3))
    one, _ = rob.friction(np.ones((1, 3)), zero, zero, 1e-3)
    two, _ = rob.friction(2 * np.ones((1, 3)), zero, zero, 1e-3)
    np.testing.assert_allclose(two - one, [config["emulator"]["effects"]["viscous_friction"]["coefficient"]],
                               rtol=1e-9)


# ---------------------------------------------------------------- latency below a tick


@pytest.mark.parametrize("switch", [0.0, 0.25, 0.6, 1.0])
def test_the_current_loop_across_a_set_point_switch_is_exact(switch):
    """A set-point change `switch` into the tick: each substep's mean current
    equals a fine integration of the first-order loop."""
    rob = _plant()
    tau, h, n = rob.current_time_constant, rob.dt / rob.substeps, rob.substeps
    old, new, start = np.array([0.5]), np.array([-1.0]), np.array([0.2])
    means, end = rob.current_profile(start, old, new, switch * rob.dt, h, n)
    t = np.linspace(0.0, rob.dt, 300_001)
    target = np.where(t < switch * rob.dt, old, new)
    current = np.empty_like(t)
    current[0] = start[0]
    step = t[1] - t[0]
    for k in range(1, t.size):      # exact per fine step under the step's set-point
        current[k] = target[k - 1] + (current[k - 1] - target[k - 1]) * np.exp(-step / tau)
    np.testing.assert_allclose(end, current[-1], rtol=1e-5)
    for k, mean in enumerate(means):
        part = slice(k * 100_000, (k + 1) * 100_000 + 1)
        np.testing.assert_allclose(mean, np.trapz(current[part], t[part]) / h, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("ticks", [0.0, 0.2, 1.0, 1.25, 1.5, 2.0])
def test_a_torque_step_acts_from_exactly_the_configured_latency(ticks):
    """Through the driver and an ideal rigid plant (no friction), a torque
    step sent at tick 0 has moved the joints' velocity by a dt (T - ticks) at
    tick T: the step acts from `ticks` ticks on, a fraction included."""
    config = _config(**TIMING_ONLY, command_latency={"ticks": ticks})
    rob = Plant.from_config(config["emulator"], config["safety"])
    driver = Driver(config["emulator"], Q0)
    mass, bias = robot.mass_matrix_and_bias(Q0, np.zeros((1, 3)), rob.inertial.reshape(3, -1))
    mass[0, np.arange(3), np.arange(3)] += rob.rotor_inertia
    step = np.array([[2e-3, -1e-3, 5e-4]])
    acceleration = np.linalg.solve(mass[0], step[0])
    # the motors hold no command until the first arrives, so gravity acts
    # alone at first: the step's response is the difference from a run without it
    velocity = []
    for command in (bias + step, bias):
        driver, state = Driver(config["emulator"], Q0), State.at_rest(Q0)
        for _ in range(5):
            state = rob.advance(state, *driver.send(command))
        velocity.append(state.vm[0])
    np.testing.assert_allclose(velocity[0] - velocity[1], acceleration * rob.dt * (5 - ticks), rtol=2e-3)


def test_a_measurement_is_interpolated_a_fraction_of_a_tick_back():
    """A motor angle ramping at 1 rad/s, exact sensing, a fixed age of 1.25
    ticks: the driver reports the angle 1.25 ticks ago, exactly (linear
    interpolation is exact on a ramp)."""
    config = _config(encoder=False, velocity_estimate=False, torque_noise=False,
                     measurement_latency={"min_ticks": 1.25, "max_ticks": 1.25, "clock_drift": 0.0})
    driver = Driver(config["emulator"], np.zeros((1, 3)))
    for t in range(6):
        reported, _, _ = driver.read(_ramp(t, 1))
    np.testing.assert_allclose(reported, (5 - 1.25) * 1e-3, rtol=1e-12)


def _ramp(t: int, n: int) -> State:
    """The state at tick t of motors ramping at 1 rad/s from 0 (n rollouts)."""
    angle = np.full((n, 3), t * 1e-3)
    ones, zeros = np.ones((n, 3)), np.zeros((n, 3))
    return State(angle, ones, angle, ones, zeros, zeros, zeros)


def test_the_measurements_age_follows_its_distribution_per_board():
    """On a 1 rad/s ramp the reported angle tells its sample's age exactly:
    (t - angle / (1 rad/s)) / dt ticks. With the default settings, over 500
    rollouts, it is uniform over [min_ticks, max_ticks) at every tick
    (Kolmogorov-Smirnov against that uniform, and its mean), the same for
    the two joints of board 0 and independent of the tip joint's board; each
    board's clock walks by at most clock_drift per tick (wraps aside)."""
    config = _config(encoder=False, velocity_estimate=False, torque_noise=False)
    latency = config["emulator"]["effects"]["measurement_latency"]
    low, high, drift = latency["min_ticks"], latency["max_ticks"], latency["clock_drift"]
    assert config["emulator"]["boards"] == [0, 0, 1]
    driver = Driver(config["emulator"], np.zeros((500, 3)))
    ages = []
    for t in range(400):
        reported, _, _ = driver.read(_ramp(t, 500))
        if t >= 3:      # the history is long enough from then on
            ages.append(t - reported / 1e-3)
    ages = np.array(ages)                                  # (397 ticks, 500, 3)
    assert ages.min() >= low - 1e-9 and ages.max() < high + 1e-9
    for joint in range(3):
        for tick in (0, -1):
            assert scipy.stats.kstest(ages[tick, :, joint], "uniform", args=(low, high - low)).pvalue > 1e-3
        assert ages[:, :, joint].mean() == pytest.approx((low + high) / 2, abs=0.04)   # 500 phases: std 0.013
    np.testing.assert_array_equal(ages[..., 0], ages[..., 1])
    assert abs(np.corrcoef(ages[0, :, 0], ages[0, :, 2])[0, 1]) < 0.15            # 500 pairs: std 0.045
    steps = np.abs(np.diff(ages, axis=0))
    walking = steps[steps < 0.5 * (high - low)]            # not a wrap around the span
    assert walking.max() <= drift * (1 + 1e-6) and walking.max() > 0.5 * drift
    assert 0 < np.mean(steps >= 0.5 * (high - low)) < 0.01      # a few wraps over 400 ticks


@pytest.mark.parametrize("age", [0.0, 0.3, 0.9, 1.1])
def test_a_torque_computed_at_tick_t_changes_the_observation_of_t_plus_1(age):
    """The recording loop's order: read o_t, send a_t, advance, read o_{t+1}.
    A torque step in a_t (the default command timing, d = 0.2 ticks) acts
    from t + d to t + 1, so the velocity at t + 1 changes by M^-1 step dt
    (1 - d), by hand from the mass matrix. A sample `age` ticks old is
    interpolated between the ticks around it: o_{t+1} shows (1 - age) of that
    change, with its sign, for an age below a tick, and none beyond."""
    config = _config(**TIMING_ONLY, measurement_latency={"min_ticks": age, "max_ticks": age, "clock_drift": 0.0})
    d = config["emulator"]["effects"]["command_latency"]["ticks"]
    assert d == 0.2
    rob = Plant.from_config(config["emulator"], config["safety"])
    mass, bias = robot.mass_matrix_and_bias(Q0, np.zeros((1, 3)), rob.inertial.reshape(3, -1))
    mass[0, np.arange(3), np.arange(3)] += rob.rotor_inertia
    step = np.array([[2e-3, -1e-3, 5e-4]])
    observed = []
    for command in (bias + step, bias):
        driver, state = Driver(config["emulator"], Q0), State.at_rest(Q0)
        for _ in range(3):                     # the motors hold gravity's torque from the start
            driver.read(state)
            state = rob.advance(state, *driver.send(bias))
        driver.read(state)                     # o_t
        state = rob.advance(state, *driver.send(command))   # a_t
        _, next_velocity, _ = driver.read(state)             # o_{t+1}
        observed.append(next_velocity[0])
    change = observed[0] - observed[1]
    expected = np.linalg.solve(mass[0], step[0]) * rob.dt * (1.0 - d) * max(0.0, 1.0 - age)
    np.testing.assert_allclose(change, expected, rtol=2e-3, atol=1e-12)
    if age < 1.0:
        assert np.all(np.sign(change) == np.sign(np.linalg.solve(mass[0], step[0])))


def test_loop_jitter_delays_frames_by_its_spread_and_loses_its_fraction_per_board():
    """Each board's frame lands U(0, spread) ticks after d and is lost with
    probability missed_fraction; one lost frame drops both joints of board 0
    together, and board 1's frames are drawn on their own."""
    config = _config(loop_jitter={"spread": 0.2, "missed_fraction": 0.1}, command_latency={"ticks": 0.15})
    driver = Driver(config["emulator"], np.zeros((2000, 3)))
    switches, lost = [], []
    for k in range(1, 41):
        new, held, switch = driver.send(np.full((2000, 3), float(k)))
        switches.append(switch)
        lost.append(new == held)
    switches, lost = np.array(switches[1:]) / 1e-3, np.array(lost[1:])   # (39, 2000, 3)
    # uniform in [0.15, 0.35) ticks into the tick
    assert switches.min() >= 0.15 and switches.max() < 0.35
    assert switches.mean() == pytest.approx(0.25, abs=0.002)
    # 39 x 2000 frames per board, 10 % lost: the binomial std of the share is 0.1 %
    assert lost.mean() == pytest.approx(0.1, abs=0.004)
    np.testing.assert_array_equal(lost[..., 0], lost[..., 1])
    np.testing.assert_array_equal(switches[..., 0], switches[..., 1])
    both = np.mean(lost[..., 0] & lost[..., 2])
    assert both == pytest.approx(0.01, abs=0.002)                 # independent boards: 0.1 x 0.1


# ---------------------------------------------------------------- drift over a session


def test_the_session_schedule_by_hand():
    """Two rollouts of 15 s, 5 s apart, the motors cold at the start: the
    first heads for R_th R i^2 from 0, the second starts where the first
    ended, cooled over the pause."""
    drift = {"winding_resistance": 0.3, "thermal_resistance": 6.0, "thermal_time_constant": 130.0,
             "torque_constant_per_kelvin": -0.0012, "friction_per_kelvin": -0.01, "pause": 5.0}
    square = np.array([[1.0, 0.25, 0.0], [0.5, 0.5, 0.5]])
    schedule = emulator.session_schedule(drift, square, 15.0)
    target = 6.0 * 0.3 * square
    np.testing.assert_allclose(schedule["target"], target)
    np.testing.assert_array_equal(schedule["start"][0], 0.0)
    ended = target[0] * (1 - np.exp(-15.0 / 130.0))
    np.testing.assert_allclose(schedule["start"][1], ended * np.exp(-5.0 / 130.0), rtol=1e-12)


def test_a_warm_motor_has_the_weaker_constant_and_friction():
    rob = _plant(cogging=False, torque_constant_droop=False, presliding=False)
    current, q = np.ones((1, 3)), np.zeros((1, 3))
    warm = 10.0 * np.ones((1, 3))
    np.testing.assert_allclose(rob.motor_torque(current, q, warm), rob.motor_torque(current, q) * (1 - 0.012))
    v = np.full((1, 3), 0.5)
    warm_friction, _ = rob.friction(v, q, q, 1e-3, warm)
    cold_friction, _ = rob.friction(v, q, q, 1e-3)
    np.testing.assert_allclose(warm_friction, cold_friction * (1 - 0.1))


def test_drift_is_in_the_sidecar_and_warms_the_motors_rollout_by_rollout():
    config = _config()
    _, metadata = emulator.record("Sines", config)
    session = metadata["session"]
    assert session["order"].startswith("assumption")
    start = np.array(session["start"])
    assert start.shape == (len(metadata["rollout_controller_parameters"]["amplitude"]), 3)
    assert np.all(start[0] == 0)
    # 0.3 s rollouts heat the cold motors by more than 5 s of pause cool them
    assert np.all(np.diff(start.mean(axis=1)) > 0)
    _, cold = emulator.record("Sines", _config(session_drift=False))
    assert cold["session"] is None


# ---------------------------------------------------------------- independent effects


def test_switching_one_effect_off_changes_no_other_effects_draws():
    """Each effect draws from its own stream: the friction and cogging phases
    are the same with the link parameters off, the links the same with the
    position friction off."""
    full = _plant()
    no_links = _plant(link_parameters=False)
    no_position = _plant(position_friction=False)
    np.testing.assert_array_equal(full.friction_phase, no_links.friction_phase)
    np.testing.assert_array_equal(full.cogging_phase, no_links.cogging_phase)
    np.testing.assert_array_equal(full.inertial, no_position.inertial)


def test_the_encoder_resolution_is_exactly_a_count():
    config = _config()
    assert encoder_resolution(config["emulator"]) == 2 * np.pi / (20000 * 9)
    assert encoder_resolution(_config(encoder=False)["emulator"]) == 0.0


def test_a_push_into_a_hard_stop_at_the_default_settings_settles_at_push_over_stiffness():
    """At the defaults (20 Nm/rad, 0.05 Nms/rad, 0.1 rad beyond the soft
    limit), a constant 0.1 Nm outwards on joint 0 from the stop's edge
    settles 5 mrad in."""
    config = _config(**QUIET, viscous_friction=False, coulomb_friction=False, stiction=False, presliding=False)
    config["emulator"]["effects"]["hard_stops"] = small_config()["emulator"]["effects"]["hard_stops"]
    rob = Plant.from_config(config["emulator"], config["safety"])
    q0 = Q0.copy()
    q0[0, 0] = rob.stop_upper[0]
    _, bias = robot.mass_matrix_and_bias(q0, np.zeros((1, 3)), rob.inertial.reshape(3, -1))
    state = State.at_rest(q0)
    for _ in range(3000):
        _, bias = robot.mass_matrix_and_bias(state.qm, np.zeros((1, 3)), rob.inertial.reshape(3, -1))
        state = rob.advance(state, bias + np.array([[0.1, 0.0, 0.0]]))
    assert state.qm[0, 0] - rob.stop_upper[0] == pytest.approx(0.1 / 20.0, rel=0.01)


def test_the_belt_damper_has_its_configured_coefficient():
    """c = 2 zeta sqrt(k J_r): for the tip joint 2 x 0.05 x sqrt(200 x 1e-3)
    = 0.0447 Nms/rad. With the belt's spring taken out, a velocity gap
    between the tip rotor and its link decays through the dampers alone:
    the rotors by -c gap / J_r, the links by M^-1 c gap, one explicit step
    per substep. Gravity's pull is taken out as the difference from a run
    without the gap."""
    config = _config(**dict(QUIET, belt_compliance=small_config()["emulator"]["effects"]["belt_compliance"]),
                     viscous_friction=False, coulomb_friction=False, stiction=False, presliding=False)
    rob = Plant.from_config(config["emulator"], config["safety"])
    assert rob.belt_damping[2] == pytest.approx(2 * 0.05 * np.sqrt(200.0 * 1e-3), rel=1e-12)
    damper = dataclasses.replace(rob, stiffness=np.full(3, 1e-9))
    q = np.zeros((1, 3))
    mass, _ = robot.mass_matrix_and_bias(q, q, rob.inertial.reshape(3, -1))
    c = np.diag(rob.belt_damping)
    rates = np.block([[-np.diag(1 / rob.rotor_inertia) @ c, np.diag(1 / rob.rotor_inertia) @ c],
                      [np.linalg.inv(mass[0]) @ c, -np.linalg.inv(mass[0]) @ c]])
    step = np.eye(6) + rob.dt / rob.substeps * rates
    start = np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    runs = []
    for kick in (0.1, 0.0):
        state = State.at_rest(q)
        state.vm = np.array([[0.0, 0.0, kick]])
        gaps = []
        for _ in range(5):
            state = damper.advance(state, np.zeros((1, 3)))
            gaps.append(state.vm[0, 2] - state.vl[0, 2])
        runs.append(np.array(gaps))
    predicted = [(np.linalg.matrix_power(step, rob.substeps * n) @ start)[[2, 5]] for n in range(1, 6)]
    predicted = np.array([rotor - link for rotor, link in predicted])
    # measured: equal to 1e-5 at the first tick, 0.9 % at the fifth (the links move: M changes)
    np.testing.assert_allclose(runs[0] - runs[1], predicted, rtol=0.015)
    assert runs[0][-1] - runs[1][-1] < 0.04 * 0.1      # halved every tick: the damper, not the spring


def test_a_coasting_joint_stops_where_the_stribeck_curve_says():
    """Joint 0 coasting from 0.1 rad/s against its Coulomb level with
    Stribeck (the smoothed sign, gravity held by the command, the other
    joints still): it stops after J * integral of v / level(v) dv (1.44 mrad),
    not after the Coulomb-only J v0^2 / (2 d_c) (1.59 mrad), the level
    re-evaluated as it slows. Measured: 2.4 % short (the links' coupling)."""
    import scipy.integrate

    rob = _plant(**QUIET, viscous_friction=False, presliding=False)
    mass, _ = robot.mass_matrix_and_bias(Q0, np.zeros((1, 3)), rob.inertial.reshape(3, -1))
    inertia, v0 = mass[0, 0, 0] + rob.rotor_inertia[0], 0.1
    level = lambda v: rob.friction_level(np.full((1, 3), v), np.zeros((1, 3)))[0, 0]  # noqa: E731
    stribeck = inertia * scipy.integrate.quad(lambda v: v / level(v), 0.0, v0, limit=200)[0]
    coulomb = inertia * v0 ** 2 / (2 * rob.coulomb[0])
    state = State.at_rest(Q0)
    state.vm = state.vl = np.array([[v0, 0.0, 0.0]])
    for _ in range(600):
        _, bias = robot.mass_matrix_and_bias(state.qm, np.zeros((1, 3)), rob.inertial.reshape(3, -1))
        state = rob.advance(state, bias)
    travel = state.qm[0, 0] - Q0[0, 0]
    assert travel == pytest.approx(stribeck, rel=0.04) and travel < 0.92 * coulomb, (travel, stribeck, coulomb)
    assert abs(state.vm[0, 0]) < 1e-9
