"""The lab emulator: a stand-in for the real finger, used when the real
recordings cannot be downloaded (the default, offline).

This is NOT the real robot. It is the CAD model made deliberately unlike its
CAD twin in the ways the real finger is (docs/robot-and-emulator.md,
"Emulator effects"), because the paper's main finding (system identification
on the rigid-body model fails on real data) depends on the real robot
differing from its CAD model. The physics (links off CAD, rotor inertia,
friction with stiction, the current loop, the motor's constant and cogging,
belt compliance, elastic hard stops) lives in `transdyn.data.plant`; what the
driver measures and when commands arrive (encoder, velocity estimate, torque
noise, latencies) in `transdyn.data.driver`; the safety layer in
`transdyn.data.safety`. This module runs the controllers against them and
writes the release format.

All rollouts of a block advance in lockstep, vectorized over rollouts, at
1 kHz. Every random draw comes from generators seeded by `emulator.seed`
(and the dataset name), so the same config gives the same bytes.
"""

from __future__ import annotations

import dataclasses
import logging
import zlib

import numpy as np

from transdyn.core.layout import block_size
from transdyn.data import controllers, robot, safety
from transdyn.data.driver import Driver
from transdyn.data.plant import Plant, State, effect
from transdyn.data.recordings import CHANNELS as _CHANNELS

log = logging.getLogger(__name__)

#: the recording order session_drift assumes: the release does not say
SESSION_ORDER = ("assumption (the release does not state its recording order): one session, the rollouts "
                 "one after another in index order, block by block, starting cold")


def _dataset_rng(em: dict, dataset: str) -> np.random.Generator:
    # crc32 is stable across processes (hash() of a str is salted per process).
    return np.random.default_rng([em["seed"], zlib.crc32(dataset.encode())])


def _sines_parameters(cfg, distribution, n, rng):
    range_name, freq_name = distribution
    rng_cfg = cfg["range"][range_name]
    return controllers.sample_sine_parameters(
        rng, n, rng_cfg["center"], rng_cfg["amplitude"], cfg["frequency"][freq_name],
        n_components=cfg["n_components"],
    )


def _sines_controller(cfg, params, n_steps, rng):
    """Closed loop: PD tracking of the sine superposition (eq. 4)."""
    kp, kd = np.asarray(cfg["kp"], dtype=float), np.asarray(cfg["kd"], dtype=float)

    def desired(t, dt, q, qd):
        x, xd = controllers.sine_reference(params, t * dt)
        return controllers.pd_torque(q, qd, x, xd, kp, kd)

    return desired


def _gps_parameters(cfg, distribution, n, rng):
    ls_name, std_name = distribution
    return controllers.sample_gp_parameters(rng, n, cfg["length_scale"][ls_name], cfg["std"][std_name])


def _gps_controller(cfg, params, n_steps, rng):
    """Open loop: the desired torque is a GP sample (eq. 3), whatever the state."""
    torques = controllers.gp_torque_samples(rng, params["length_scale"], params["std"], n_steps)

    def desired(t, dt, q, qd):
        return torques[:, t]

    return desired


# dataset -> (draw one block's controller parameters, build the controller of all blocks)
CONTROLLERS = {
    "Sines": (_sines_parameters, _sines_controller),
    "GPs": (_gps_parameters, _gps_controller),
}


def _record_rollouts(plant: Plant, desired_fn, q0, config, n_steps, stream: int, heat=None):
    """Run all rollouts in lockstep from `heat` (K above ambient, (S, 3));
    returns the five channels (S, n_steps, 3) and each rollout's mean
    squared motor current (S, 3), A^2."""
    dt = config["emulator"]["dt"]
    out = {key: np.empty((q0.shape[0], n_steps, 3)) for key in _CHANNELS}
    state, driver = State.at_rest(q0, heat), Driver(config["emulator"], q0, stream)
    square_current = np.zeros_like(q0)
    for t in range(n_steps):
        q_meas, qd_meas, tau_meas = driver.read(state)
        tau_desired = desired_fn(t, dt, q_meas, qd_meas)
        tau_constrained = safety.constrain_torques_from_config(
            tau_desired, q_meas, qd_meas, config["safety"]
        )
        for key, val in zip(_CHANNELS, (q_meas, qd_meas, tau_meas, tau_constrained, tau_desired)):
            out[key][:, t] = val
        # a torque sent at t reaches the observation at t+1 at the earliest
        state = plant.advance(state, *driver.send(tau_constrained))
        square_current += np.square(state.current)
    return out, square_current / n_steps


def _record_session(plant: Plant, desired_fn, q0, config, n_steps, stream: int):
    """The channels, and the session's schedule where `session_drift` is on.

    Drift needs each rollout's temperature at its start, which depends on
    the power the rollouts before it dissipated, while all rollouts are
    recorded in lockstep. So a first pass without drift measures each
    rollout's mean copper loss; the session (rollouts one after another in
    index order, SESSION_ORDER, a pause between them) is then integrated with
    the motors' first-order thermal model, and the second pass records each
    rollout from its start temperature towards its own steady state. The
    drift's effect on the currents themselves (under 1 %) is not fed back."""
    drift = effect(config["emulator"], "session_drift")
    if not drift:
        return _record_rollouts(plant, desired_fn, q0, config, n_steps, stream)[0], None
    cold = dataclasses.replace(plant, torque_per_kelvin=0.0, friction_per_kelvin=0.0, thermal_time_constant=0.0)
    _, square_current = _record_rollouts(cold, desired_fn, q0, config, n_steps, stream)
    schedule = session_schedule(drift, square_current, n_steps * config["emulator"]["dt"])
    warm = dataclasses.replace(plant, heat_target=schedule["target"])
    arrays, _ = _record_rollouts(warm, desired_fn, q0, config, n_steps, stream, schedule["start"])
    return arrays, schedule


def session_schedule(drift: dict, square_current: np.ndarray, duration: float) -> dict:
    """Each rollout's motor temperature above ambient at its start and the
    steady state its own copper loss heads for, both (S, 3) K, with the
    rollouts recorded one after another in index order (block by block),
    `pause` s apart, from a cold start. Exact for a power constant over a
    rollout: T <- T_ss + (T - T_ss) exp(-t / tau)."""
    tau, pause = float(drift["thermal_time_constant"]), float(drift["pause"])
    target = drift["thermal_resistance"] * drift["winding_resistance"] * square_current
    start = np.empty_like(target)
    heat = np.zeros(target.shape[1])
    for k in range(target.shape[0]):
        start[k] = heat
        heat = target[k] + (heat - target[k]) * np.exp(-duration / tau)
        heat = heat * np.exp(-pause / tau)
    return {"start": start, "target": target, "rollout_seconds": duration, "pause_seconds": pause,
            "order": SESSION_ORDER}


def record(dataset: str, config: dict):
    """Record a dataset ("Sines" or "GPs") in the release format.

    Returns (arrays, metadata): arrays maps the five channels to float64
    (n_blocks * block_size, n_steps_recorded, 3); metadata holds every
    parameter, the seeds and each rollout's controller parameters."""
    if dataset not in CONTROLLERS:
        raise ValueError(f"dataset {dataset!r}: the emulator records {sorted(CONTROLLERS)}")
    em, layout = config["emulator"], config["layout"]
    ctrl_cfg = config["controllers"][dataset]
    per_block = block_size(layout)
    n_steps = layout["n_steps_recorded"]
    plant = Plant.from_config(em, config["safety"])
    rng = _dataset_rng(em, dataset)
    draw_parameters, build_controller = CONTROLLERS[dataset]
    distributions = ctrl_cfg["distributions"][: layout["n_blocks"]]
    block_params = [draw_parameters(ctrl_cfg, dist, per_block, rng) for dist in distributions]
    # All blocks advance in one lockstep batch: numpy's per-call overhead, not
    # arithmetic, dominates at 3 joints, so a wider batch is nearly free.
    params = {k: np.concatenate([bp[k] for bp in block_params]) for k in block_params[0]}
    desired_fn = build_controller(ctrl_cfg, params, n_steps, rng)
    n_rollouts = per_block * len(distributions)
    log.info("%s: recording %d blocks x %d rollouts x %d steps in lockstep",
             dataset, len(distributions), per_block, n_steps)
    q0 = np.tile(np.asarray(em["initial_position"], dtype=float), (n_rollouts, 1))
    arrays, schedule = _record_session(plant, desired_fn, q0, config, n_steps, zlib.crc32(dataset.encode()))
    metadata = {
        "source": "emulator",
        "note": "Recorded by transdyn's lab emulator, not by the real robot.",
        "dataset": dataset,
        "seed": [em["seed"], zlib.crc32(dataset.encode())],
        "emulator": em,
        "safety": config["safety"],
        "controllers": ctrl_cfg,
        "layout": layout,
        "true_parameters": np.concatenate([plant.inertial, plant.viscous, plant.coulomb]).tolist(),
        "cad_parameters": robot.cad_parameters().tolist(),
        "rollout_controller_parameters": {k: np.asarray(v).tolist() for k, v in params.items()},
        "block_distributions": distributions,
        "session": None if schedule is None else {
            key: value.tolist() if isinstance(value, np.ndarray) else value for key, value in schedule.items()},
    }
    return arrays, metadata
