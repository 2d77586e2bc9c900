"""The workflow's steps as plain functions over files (Snakemake's scripts and
the CLI call these; each reads its inputs, validates them, writes atomically)."""

from __future__ import annotations

import logging
import time

from transdyn import figures, recordings, twin, windows

log = logging.getLogger(__name__)


def write_twin(real_path, out_path, twin_cfg: dict, dt: float) -> None:
    """The CAD twin of the recording at real_path, in the release format."""
    arrays = recordings.load_recording(real_path)
    start = time.perf_counter()
    sim, metadata = twin.make_twin(arrays, twin_cfg["viscous_friction"], dt)
    n_rollouts, n_steps, _ = sim["measured_angles"].shape
    elapsed = time.perf_counter() - start
    log.info("twin of %s: %d rollouts x %d steps in %.1f s", real_path, n_rollouts, n_steps, elapsed)
    metadata["recording"] = str(real_path)
    metadata["recording_metadata"] = recordings.load_metadata(real_path)
    recordings.save_recording(out_path, sim, metadata)


def write_normalization(training_path, out_paths, settings) -> None:
    """Standardization statistics of the training windows (never materialized),
    one file per (p, h, "avg" | "raw") in settings, from one load of the split."""
    arrays = recordings.load_recording(training_path)
    observations, actions = recordings.observations_actions(arrays)
    for out_path, (horizon, history, avg) in zip(out_paths, settings):
        train = windows.Windows(observations, actions, int(horizon), int(history), avg == "avg")
        windows.compute_standardization(train).save(out_path)
        log.info("p=%s h=%s %s: %d training windows, input dim %d -> %s",
                 horizon, history, avg, train.n, train.input_dim, out_path)


def source_label(source: str) -> str:
    """How figures name the data, so emulated data is never taken for real."""
    return {"emulator": "lab emulator, not the real robot",
            "edmond": "real robot (Edmond release)",
            "local": "local files in the release format"}[source]


def write_data_figures(real_path, sim_path, figure2_path, overlay_path,
                       layout, distributions, rollout: int, source: str) -> None:
    real = recordings.load_recording(real_path)
    sim = recordings.load_recording(sim_path)
    label = source_label(source)
    figures.figure2(real, layout, distributions, rollout, figure2_path, label)
    figures.twin_overlay(real, sim, rollout, overlay_path, label)
