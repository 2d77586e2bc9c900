"""The emulator's effects on constructed cases, against numbers: friction
that sticks below breakaway and slides above it, pre-sliding hysteresis,
command and measurement latency below a tick, loop jitter and lost frames,
session drift, and the random streams that keep effects independent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from transdyn.data import emulator, robot
from transdyn.data.driver import Driver, encoder_resolution
from transdyn.data.plant import Plant, State

from test_emulator import small_config

Q0 = np.array([[0.0, 0.9, -1.7]])
#: everything that would blur a hand-computed number off; friction and the rotor stay
QUIET = dict(belt_compliance=False, cogging=False, current_loop=False, torque_constant=False,
             torque_constant_droop=False, position_friction=False, hard_stops=False, session_drift=False)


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
    x, force, _ = _prescribed(10 * span, presliding={"stiffness": [60.0, 60.0, 40.0], "damping": [0.0] * 3})
    turn = np.argmax(x)
    local = np.polyfit(x[turn + 1:turn + 200], force[turn + 1:turn + 200], 1)[0]
    assert local == pytest.approx(2 * stiffness, rel=0.02)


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


@pytest.mark.parametrize("ticks", [1.0, 1.25, 1.5, 2.0])
def test_a_torque_step_acts_from_exactly_the_configured_latency(ticks):
    """Through the driver and an ideal rigid plant (no friction), a torque
    step sent at tick 0 has moved the joints' velocity by a dt (T - ticks) at
    tick T: the step acts from `ticks` ticks on, a fraction included."""
    effects = dict(QUIET, viscous_friction=False, coulomb_friction=False, stiction=False, presliding=False,
                   loop_jitter=False, command_latency={"ticks": ticks})
    config = _config(**effects)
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
    """A motor angle ramping at 1 rad/s, exact sensing: the driver reports
    the angle 1.25 ticks ago, exactly (linear interpolation is exact on a ramp)."""
    config = _config(encoder=False, velocity_estimate=False, torque_noise=False,
                     measurement_latency={"ticks": 1.25})
    driver = Driver(config["emulator"], np.zeros((1, 3)))
    for t in range(6):
        angle = np.full((1, 3), t * 1e-3)
        state = State(angle, np.ones((1, 3)), angle, np.ones((1, 3)), np.zeros((1, 3)),
                      np.zeros((1, 3)), np.zeros((1, 3)))
        reported, _, _ = driver.read(state)
    np.testing.assert_allclose(reported, (5 - 1.25) * 1e-3, rtol=1e-12)


def test_loop_jitter_delays_frames_by_its_spread_and_loses_its_fraction():
    config = _config(loop_jitter={"spread": 0.2, "missed_fraction": 0.1}, command_latency={"ticks": 1.15})
    driver = Driver(config["emulator"], np.zeros((2000, 3)))
    commands = np.arange(1, 41)
    switches, lost = [], []
    for k in commands:
        new, held, switch = driver.send(np.full((2000, 3), float(k)))
        switches.append(switch)
        lost.append(new == held)
    switches, lost = np.array(switches[2:]) / 1e-3, np.array(lost[2:])
    # uniform in [0.15, 0.35) ticks into the tick
    assert switches.min() >= 0.15 and switches.max() < 0.35
    assert switches.mean() == pytest.approx(0.25, abs=0.002)
    # 38 x 6000 frames, 10 % lost: the binomial std of the share is 0.06 %
    assert lost.mean() == pytest.approx(0.1, abs=0.003)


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
