"""The robot driver's safety layer: desired torque -> constrained torque.

Implements the rules listed in docs/robot-and-emulator.md, "Safety layer" (the paper only says a
safety feature "overrides the desired torques when necessary", Sec. IV-A a):

1. clamp to +-max_torque;
2. subtract velocity damping kd * qdot (kd per joint);
3. clamp to +-max_torque again;
4. beyond a soft position limit, drop the torque component that pushes further
   out and add a PD pull back towards the limit;
5. clamp to +-max_torque a last time, so the motors never see more than their
   maximum (the PD pull of rule 4 alone could exceed it).

All arrays are (S, 3): S rollouts advancing in lockstep, 3 joints.
"""

from __future__ import annotations

import numpy as np


def _clamp(tau: np.ndarray, max_torque) -> np.ndarray:
    """Clamp (S, 3) torques [Nm] to +-max_torque (scalar or per joint)."""
    return np.clip(tau, -max_torque, max_torque)


def _soft_limit(tau, q, qdot, soft_lower, soft_upper, limit_kp, limit_kd):
    """Rule 4 on (S, 3) arrays: remove outward torque, add PD pull to the limit.

    Above the upper limit only non-positive (inward) torque survives, below the
    lower limit only non-negative; the PD term limit_kp * (limit - q) -
    limit_kd * qdot then pushes the joint back and damps its motion.
    """
    above = q > soft_upper
    below = q < soft_lower
    limit = np.where(above, soft_upper, soft_lower)
    pull = limit_kp * (limit - q) - limit_kd * qdot
    kept = np.where(above, np.minimum(tau, 0.0), np.maximum(tau, 0.0))
    return np.where(above | below, kept + pull, tau)


def constrain_torques(desired, q, qdot, *, max_torque, kd, soft_lower,
                      soft_upper, limit_kp, limit_kd) -> np.ndarray:
    """Apply the safety layer to desired torques.

    Args:
        desired: desired torque (S, 3) [Nm].
        q: joint angles (S, 3) [rad].
        qdot: joint velocities (S, 3) [rad/s].
        max_torque: motor limit [Nm], scalar or length 3.
        kd: damping gains, length 3 [Nms/rad].
        soft_lower, soft_upper: soft position limits, length 3 [rad].
        limit_kp: pull-back stiffness beyond a soft limit [Nm/rad], scalar or length 3.
        limit_kd: pull-back damping beyond a soft limit [Nms/rad], scalar or length 3.

    Returns:
        constrained torque (S, 3) [Nm], |tau| <= max_torque everywhere.
    """
    q = np.asarray(q, float)
    qdot = np.asarray(qdot, float)
    max_torque = np.asarray(max_torque, float)
    tau = _clamp(np.asarray(desired, float), max_torque)
    tau = _clamp(tau - np.asarray(kd, float) * qdot, max_torque)
    tau = _soft_limit(tau, q, qdot, np.asarray(soft_lower, float),
                      np.asarray(soft_upper, float), np.asarray(limit_kp, float),
                      np.asarray(limit_kd, float))
    return _clamp(tau, max_torque)


def constrain_torques_from_config(desired, q, qdot, safety_cfg: dict) -> np.ndarray:
    """`constrain_torques` with parameters from the config's `safety:` dict.

    Args:
        desired, q, qdot: as in `constrain_torques`, (S, 3).
        safety_cfg: keys max_torque, kd, soft_lower, soft_upper, limit_kp, limit_kd.

    Returns:
        constrained torque (S, 3) [Nm].
    """
    keys = ("max_torque", "kd", "soft_lower", "soft_upper", "limit_kp", "limit_kd")
    return constrain_torques(desired, q, qdot, **{k: safety_cfg[k] for k in keys})
