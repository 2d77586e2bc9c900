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


def write_normalization(training_path, out_path, horizon: int, history: int, averaging: bool) -> None:
    """Standardization statistics of the training windows (never materialized)."""
    train = windows.windows_from_split(training_path, horizon, history, averaging)
    stats = windows.compute_standardization(train)
    log.info("p=%d h=%d averaging=%s: %d training windows, input dim %d",
             horizon, history, averaging, train.n, train.input_dim)
    stats.save(out_path)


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
