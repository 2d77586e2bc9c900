"""The workflow's steps as plain functions over files (Snakemake's scripts and
the CLI call these; each reads its inputs, validates them, writes atomically)."""

from __future__ import annotations

import logging
import os
import time

from transdyn.evaluation import figures

from transdyn.data import recordings, twin, windows
from transdyn.config import source_label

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


def write_sim_recording(real_path, out_path, dataset: str, data: dict, twin_cfg: dict, dt: float,
                        layout: dict) -> None:
    """The sim variant of dataset: the release's own twin where ``data.twin``
    is release and the release has one (Sines), else our CAD twin of real_path."""
    from transdyn.data import release

    if release.uses_release_twin(data, dataset):
        release.install_release_twin(data, dataset, out_path, layout)
        return
    if data["twin"] == "release":
        log.warning("the release has no twin of %s (only of %s): simulating it (data.twin)",
                    dataset, ", ".join(release.TWIN_DATASETS))
    write_twin(real_path, out_path, twin_cfg, dt)


def write_split_files(full_path, out_dir, dataset: str, variant: str, data: dict, layout: dict) -> None:
    """The six splits of (dataset, variant): the release's own files where
    ``data.splits`` is release (and, for sim, the twin is the release's too),
    else cut from the ``_full`` recording at full_path."""
    from transdyn.data import release, splits

    published = variant == "real" or release.uses_release_twin(data, dataset)
    if data["splits"] == "release" and published:
        release.install_release_splits(data, dataset, variant, out_dir, layout)
    else:
        splits.write_splits(full_path, out_dir, dataset, layout)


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


def write_data_figures(real_path, sim_path, figure2_path, overlay_path,
                       layout, distributions, rollout: int, source: str) -> None:
    real = recordings.load_recording(real_path)
    sim = recordings.load_recording(sim_path)
    label = source_label(source)
    figures.figure2(real, layout, distributions, rollout, figure2_path, label)
    figures.twin_overlay(real, sim, rollout, overlay_path, label)


#: what torch (OpenMP) and TensorFlow read, at import, for their CPU thread pools
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "TF_NUM_INTRAOP_THREADS", "TF_NUM_INTEROP_THREADS")


def limit_threads(threads: int | None) -> None:
    """Hold torch and TensorFlow to the CPUs the scheduler gave this job.

    By default each takes every core: with -j2 on two cores, two jobs of two
    spinning threads each. Must run before the method's module imports torch
    or TensorFlow. Where the user set any of these variables, all are left
    alone (torch reads MKL_NUM_THREADS before OMP_NUM_THREADS: a partial
    override would contradict the user's choice).
    """
    if not threads or any(name in os.environ for name in THREAD_VARIABLES):
        return
    for name in THREAD_VARIABLES:
        os.environ[name] = str(int(threads))


def train_model(method: str, hyperparameters: dict, training: dict, training_path, validation_path,
                normalization_path, out_dir, horizon: int, history: int, averaging: bool,
                threads: int | None = None) -> None:
    """Fit one registered method on one grid cell and save it to out_dir
    (threads: CPU threads torch / TensorFlow may use; None = their default)."""
    from transdyn.methods import get

    limit_threads(threads)

    train = windows.windows_from_split(training_path, horizon, history, averaging)
    validation = windows.windows_from_split(validation_path, horizon, history, averaging,
                                            stride=int(training["validation_stride"]))
    stats = windows.Standardization.load(normalization_path)
    stats.check_cell(horizon, history, averaging, train.input_dim, path=normalization_path)
    model = get(method)(seed=int(training["seed"]), **hyperparameters)
    log.info("%s at p=%d h=%d averaging=%s: %d training / %d validation windows, input dim %d",
             method, horizon, history, averaging, train.n, validation.n, train.input_dim)
    start = time.perf_counter()
    model.fit(train, validation, stats)
    model.fit_seconds_ = time.perf_counter() - start
    log.info("fitted in %.1f s; validation mean |error| %.4g", model.fit_seconds_, model.validation_score_)
    model.save(out_dir)
