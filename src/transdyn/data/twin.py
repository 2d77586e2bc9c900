"""The simulated twin, as the paper made it.

Each rollout's measured torques are replayed open loop, from the rollout's
initial measured state, through the CAD model (Pinocchio's URDF inertias;
forward dynamics vectorized over rollouts, checked against Pinocchio's ABA in
the tests), with symplectic Euler at dt = 1 ms and the small viscous friction
the published twin used. No limits, no noise: the twin is exactly the CAD
model, which is why system identification is perfect on it.

Output channels, in the release format:
- measured_angles, measured_velocities: the simulated state;
- measured_torques, constrained_torques: the replayed torque, i.e. the torque
  the simulator applied from step t to t+1 (so the twin's action and its
  torque observation are the same signal);
- desired_torques: copied from the recording, for reference.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from transdyn.data import recordings, robot

log = logging.getLogger(__name__)


def twin_parameters(viscous_friction) -> np.ndarray:
    """(36,) CAD inertias with the twin's viscous friction and no Coulomb."""
    theta = robot.cad_parameters()
    theta[30:33] = viscous_friction
    return theta


def simulate(q0, qd0, torques, theta, dt: float = 0.001):
    """Open-loop replay: torques (S, T, 3) Nm applied from step t to t+1.

    Returns angles, velocities (S, T, 3); step 0 is the initial state."""
    s, n_steps, _ = torques.shape
    angles, velocities = np.empty((s, n_steps, 3)), np.empty((s, n_steps, 3))
    q, qd = np.array(q0, dtype=float), np.array(qd0, dtype=float)
    for t in range(n_steps):
        angles[:, t], velocities[:, t] = q, qd
        qdd = robot.forward_dynamics(q, qd, torques[:, t], theta)
        q, qd = robot.symplectic_euler_step(q, qd, qdd, dt)
    return angles, velocities


def make_twin(arrays: dict, viscous_friction, dt: float = 0.001):
    """The twin of a recording (dict of the five channels, (S, T, 3))."""
    torques = np.asarray(arrays["measured_torques"], dtype=float)
    theta = twin_parameters(viscous_friction)
    angles, velocities = simulate(
        arrays["measured_angles"][:, 0], arrays["measured_velocities"][:, 0], torques, theta, dt
    )
    twin = {
        "measured_angles": angles,
        "measured_velocities": velocities,
        "measured_torques": torques.copy(),
        "constrained_torques": torques.copy(),
        "desired_torques": np.array(arrays["desired_torques"], dtype=float),
    }
    metadata = {
        "variant": "sim",
        "model": "CAD (robot-properties-fingers finger.urdf), forward dynamics, symplectic Euler",
        "dt": dt,
        "viscous_friction": list(np.asarray(viscous_friction, dtype=float)),
        "replayed": "measured_torques",
    }
    return twin, metadata


def write_twin(real_path, out_path, twin_cfg: dict, dt: float) -> None:
    """The CAD twin of the recording at real_path, in the release format."""
    arrays = recordings.load_recording(real_path)
    start = time.perf_counter()
    sim, metadata = make_twin(arrays, twin_cfg["viscous_friction"], dt)
    n_rollouts, n_steps, _ = sim["measured_angles"].shape
    elapsed = time.perf_counter() - start
    log.info("twin of %s: %d rollouts x %d steps in %.1f s", real_path, n_rollouts, n_steps, elapsed)
    metadata["recording"] = str(real_path)
    metadata["recording_metadata"] = recordings.load_metadata(real_path)
    recordings.save_recording(out_path, sim, metadata)
