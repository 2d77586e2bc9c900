"""Figures of the recordings: the paper's Figure 2 and a twin-vs-recording overlay."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on CI or a cluster node
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

JOINT_COLORS = ("tab:blue", "tab:orange", "tab:green")


def _save(fig, path) -> None:
    """Write atomically so an interrupted job leaves no half-written figure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)


def _plot_joints(ax, time_s, values, ylabel):
    for j in range(values.shape[1]):
        ax.plot(time_s, values[:, j], color=JOINT_COLORS[j], lw=0.8, label=f"joint {j}")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def figure2(arrays: dict, layout: dict, distributions, rollout: int, path, label: str, dt=0.001):
    """Angles (left) and desired torques (right) of one rollout per block.

    arrays: the five channels (S, T, 3) of a closed-loop `_full` recording;
    distributions: (range, frequency) of each block, as in the config."""
    block = layout["n_test"] + layout["n_validation"] + layout["n_training"]
    prefix = layout["n_prefix"]
    fig, axes = plt.subplots(len(distributions), 2, figsize=(11, 2.2 * len(distributions)),
                             sharex=True, squeeze=False)
    for b, dist in enumerate(distributions):
        s = b * block + rollout
        angles = arrays["measured_angles"][s, prefix:]
        torques = arrays["desired_torques"][s, prefix:]
        time_s = np.arange(angles.shape[0]) * dt
        _plot_joints(axes[b, 0], time_s, angles, f"{'/'.join(dist)}\nangle [rad]")
        _plot_joints(axes[b, 1], time_s, torques, "desired torque [Nm]")
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    fig.suptitle(f"Figure 2: closed-loop recordings, rollout {rollout} of each block ({label})")
    _save(fig, path)


def twin_overlay(real: dict, sim: dict, rollout: int, path, label: str, dt=0.001, seconds=2.0):
    """Angles of one rollout, recording vs its CAD twin, from the first step."""
    n = min(int(seconds / dt), real["measured_angles"].shape[1])
    time_s = np.arange(n) * dt
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(time_s, real["measured_angles"][rollout, :n, j], color="black", lw=1.0,
                label=f"recording ({label})")
        ax.plot(time_s, sim["measured_angles"][rollout, :n, j], color="tab:red", lw=1.0,
                ls="--", label="CAD twin (same measured torques, open loop)")
        ax.set_ylabel(f"joint {j} [rad]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    gap = np.abs(real["measured_angles"][rollout, :n] - sim["measured_angles"][rollout, :n])
    fig.suptitle(f"Recording vs twin, rollout {rollout}: mean |angle gap| over {seconds:g} s "
                 f"= {gap.mean():.3g} rad")
    _save(fig, path)
