"""The lab emulator: a stand-in for the real finger, used when the real
recordings cannot be downloaded (the default, offline).

This is NOT the real robot. It is the CAD model made deliberately unlike its
CAD twin in the ways docs/robot-and-emulator.md ("Emulator effects") lists, because the paper's main finding (system
identification on the rigid-body model fails on real data) depends on the
real robot differing from its CAD model:

- link inertial parameters off from CAD by a few percent;
- reflected rotor inertia and viscous + Coulomb joint friction;
- the current loop's first-order lag, current saturation and a torque
  constant that differs from the driver's 0.02 Nm/A and droops at high
  current (magnetic saturation);
- cogging torque, periodic in the motor angle (9x the joint angle), which no
  rigid-body-plus-friction model can represent;
- the driver's safety layer (desired -> constrained torque) and hard stops at
  the URDF joint limits;
- encoder quantization, velocity noise and torque (current) noise.

All rollouts of a block advance in lockstep, vectorized over rollouts, at
1 kHz. Every random draw comes from generators seeded by `emulator.seed`
(and the dataset name), so the same config gives the same bytes.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass

import numpy as np

from transdyn.data import controllers, robot, safety, splits
from transdyn.data.recordings import CHANNELS as _CHANNELS

log = logging.getLogger(__name__)


@dataclass
class EmulatedRobot:
    """The emulated robot's true physics (what the CAD model gets wrong)."""

    theta: np.ndarray  # (36,) true dynamic parameters, friction included
    rotor_inertia: np.ndarray  # (3,) kg m^2
    coulomb_velocity_scale: float  # rad/s
    current_alpha: float  # per-tick fraction of the current-loop step response
    torque_per_amp: float  # Nm/A at the joint as the driver believes it (0.02 * 9)
    torque_constant_ratio: float  # true / believed torque constant
    torque_constant_droop: float  # fraction of the constant lost at max current
    cogging_torque: float  # Nm at the joint, amplitude
    cogging_frequency: float  # periods per joint radian (periods per motor rev x gear / 2 pi)
    max_current: float  # A
    encoder_resolution: float  # rad
    velocity_noise_std: float  # rad/s
    torque_noise_std: float  # Nm

    @classmethod
    def from_config(cls, em: dict) -> "EmulatedRobot":
        rng = np.random.default_rng([em["seed"], 0])  # the robot is one, shared by datasets
        inertial = _perturbed_links(robot.cad_parameters()[:30], em["link_param_scale_std"], rng)
        theta = np.concatenate([inertial, em["viscous_friction"], em["coulomb_friction"]])
        return cls(
            theta=theta,
            rotor_inertia=np.asarray(em["rotor_inertia"], dtype=float),
            coulomb_velocity_scale=float(em["coulomb_velocity_scale"]),
            current_alpha=float(1.0 - np.exp(-em["dt"] / em["current_loop_time_constant"])),
            torque_per_amp=float(em["motor_torque_constant"] * em["gear_ratio"]),
            torque_constant_ratio=float(em["torque_constant_ratio"]),
            torque_constant_droop=float(em["torque_constant_droop"]),
            cogging_torque=float(em["cogging_torque"]),
            cogging_frequency=float(em["cogging_periods_per_motor_revolution"] * em["gear_ratio"]),
            max_current=float(em["max_current"]),
            encoder_resolution=float(em["encoder_resolution"]),
            velocity_noise_std=float(em["velocity_noise_std"]),
            torque_noise_std=float(em["torque_noise_std"]),
        )

    def sense(self, q, qd, current, rng):
        """What the driver reports: quantized angles, noisy velocity, and the
        measured current times the *believed* torque constant."""
        q_meas = np.round(q / self.encoder_resolution) * self.encoder_resolution
        qd_meas = qd + self.velocity_noise_std * rng.standard_normal(qd.shape)
        tau_meas = current * self.torque_per_amp + self.torque_noise_std * rng.standard_normal(qd.shape)
        return q_meas, qd_meas, tau_meas

    def actuate(self, current, tau_command):
        """One tick of the current loop: saturate the set-point, first-order lag."""
        setpoint = np.clip(tau_command / self.torque_per_amp, -self.max_current, self.max_current)
        return current + self.current_alpha * (setpoint - current)

    def delivered_torque(self, current, q):
        """Joint torque from the motor current, plus the cogging torque."""
        droop = 1.0 - self.torque_constant_droop * np.abs(current) / self.max_current
        motor = current * self.torque_per_amp * self.torque_constant_ratio * droop
        return motor + self.cogging_torque * np.sin(self.cogging_frequency * q)

    def step(self, q, qd, current, dt):
        """Advance the true state one tick with symplectic Euler and hard stops."""
        qdd = robot.forward_dynamics(
            q, qd, self.delivered_torque(current, q), self.theta,
            self.rotor_inertia, self.coulomb_velocity_scale,
        )
        q, qd = robot.symplectic_euler_step(q, qd, qdd, dt)
        return _hard_stops(q, qd)


def _perturbed_links(inertial: np.ndarray, scale_std: float, rng) -> np.ndarray:
    """(30,) CAD inertial parameters off by a few percent, but still a real body.

    Scaling the 10 parameters independently can make a link's pseudo-inertia
    indefinite (the tip link's margin I_yy + I_zz - I_xx is only 7e-7), so each
    pseudo-inertia is congruence-transformed instead: J' = D J D with D =
    diag(1 + scale_std/2 * N(0, 1)) stays positive semidefinite, scales every
    entry by d_i d_j (a few percent) and keeps the CAD model's zeros."""
    links = []
    for link in inertial.reshape(robot.N_JOINTS, robot.N_INERTIAL):
        d = 1.0 + 0.5 * scale_std * rng.standard_normal(4)
        j = robot.pseudo_inertia(link) * np.outer(d, d)
        links.append(robot.inertial_from_pseudo_inertia(j))
    return np.concatenate(links)


def _hard_stops(q, qd):
    """Inelastic stop at the URDF limits: clamp the angle, drop outward velocity."""
    kin = robot.kinematics()
    below, above = q < kin.lower_limit, q > kin.upper_limit
    q = np.clip(q, kin.lower_limit, kin.upper_limit)
    qd = np.where((below & (qd < 0)) | (above & (qd > 0)), 0.0, qd)
    return q, qd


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


def _record_rollouts(rob: EmulatedRobot, desired_fn, q0, config, n_steps, rng):
    """Run all rollouts in lockstep; returns the five channels (S, n_steps, 3)."""
    dt = config["emulator"]["dt"]
    s = q0.shape[0]
    out = {key: np.empty((s, n_steps, 3)) for key in _CHANNELS}
    q, qd, current = q0.copy(), np.zeros_like(q0), np.zeros_like(q0)
    for t in range(n_steps):
        q_meas, qd_meas, tau_meas = rob.sense(q, qd, current, rng)
        tau_desired = desired_fn(t, dt, q_meas, qd_meas)
        tau_constrained = safety.constrain_torques_from_config(
            tau_desired, q_meas, qd_meas, config["safety"]
        )
        for key, val in zip(_CHANNELS, (q_meas, qd_meas, tau_meas, tau_constrained, tau_desired)):
            out[key][:, t] = val
        # a torque sent at t reaches the observation at t+1 at the earliest
        current = rob.actuate(current, tau_constrained)
        q, qd = rob.step(q, qd, current, dt)
    return out



def record(dataset: str, config: dict):
    """Record a dataset ("Sines" or "GPs") in the release format.

    Returns (arrays, metadata): arrays maps the five channels to float64
    (n_blocks * block_size, n_steps_recorded, 3); metadata holds every
    parameter, the seeds and each rollout's controller parameters."""
    if dataset not in CONTROLLERS:
        raise ValueError(f"dataset {dataset!r}: the emulator records {sorted(CONTROLLERS)}")
    em, layout = config["emulator"], config["layout"]
    ctrl_cfg = config["controllers"][dataset]
    block_size = splits.block_size(layout)
    n_steps = layout["n_steps_recorded"]
    rob = EmulatedRobot.from_config(em)
    rng = _dataset_rng(em, dataset)
    draw_parameters, build_controller = CONTROLLERS[dataset]
    distributions = ctrl_cfg["distributions"][: layout["n_blocks"]]
    block_params = [draw_parameters(ctrl_cfg, dist, block_size, rng) for dist in distributions]
    # All blocks advance in one lockstep batch: numpy's per-call overhead, not
    # arithmetic, dominates at 3 joints, so a wider batch is nearly free.
    params = {k: np.concatenate([bp[k] for bp in block_params]) for k in block_params[0]}
    desired_fn = build_controller(ctrl_cfg, params, n_steps, rng)
    n_rollouts = block_size * len(distributions)
    log.info("%s: recording %d blocks x %d rollouts x %d steps in lockstep",
             dataset, len(distributions), block_size, n_steps)
    q0 = np.tile(np.asarray(em["initial_position"], dtype=float), (n_rollouts, 1))
    arrays = _record_rollouts(rob, desired_fn, q0, config, n_steps, rng)
    metadata = {
        "source": "emulator",
        "note": "Recorded by transdyn's lab emulator, not by the real robot.",
        "dataset": dataset,
        "seed": [em["seed"], zlib.crc32(dataset.encode())],
        "emulator": em,
        "safety": config["safety"],
        "controllers": ctrl_cfg,
        "layout": layout,
        "true_parameters": rob.theta.tolist(),
        "cad_parameters": robot.cad_parameters().tolist(),
        "rollout_controller_parameters": {k: np.asarray(v).tolist() for k, v in params.items()},
        "block_distributions": distributions,
    }
    return arrays, metadata
