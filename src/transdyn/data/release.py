"""The release's own split and twin files, used as published (``data.splits:
release``, ``data.twin: release``).

The release holds, beside the ``{dataset}_full.npz`` recordings, the six
split files of each dataset (``Sines_training.npz`` ... ``Sines_test_transfer_3.npz``)
and the simulated twin of Sines (``Sim_Sines_full.npz`` and its split files).
They are fetched like the ``_full`` files (``acquire.fetch_release_file``:
downloaded from Edmond or read from ``data.local_dir``), checked against the
same recording contract plus the layout's rollout counts, and copied into the
results tree unchanged, with a sidecar naming where they came from.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Mapping

from transdyn.core.layout import expected_rollouts
from transdyn.data import acquire
from transdyn.data.recordings import DEFAULT_MAX_BYTES, RecordingError, load_recording
from transdyn.core.paths import split_file
from transdyn.data.splits import split_names

log = logging.getLogger(__name__)

#: datasets whose simulated twin the release publishes
TWIN_DATASETS = ("Sines",)


def uses_release_twin(data: Mapping, dataset: str) -> bool:
    """True when the sim variant of dataset is the release's twin, not ours."""
    return data["twin"] == "release" and dataset in TWIN_DATASETS


def release_name(dataset: str, part: str, variant: str = "real") -> str:
    """The release's file name: Sines_full.npz, GPs_test_iid.npz, Sim_Sines_training.npz."""
    prefix = "Sim_" if variant == "sim" else ""
    return f"{prefix}{dataset}_{part}.npz"


def split_rollouts(layout: Mapping) -> dict[str, int]:
    """Rollouts each split file must hold under this layout."""
    counts = {"training": int(layout["n_training"]), "validation": int(layout["n_validation"])}
    return {name: counts.get(name, int(layout["n_test"])) for name in split_names(layout)}


def _fetched(data: Mapping, name: str) -> tuple[Path, dict]:
    """(local path, where it came from) of one release file."""
    path = acquire.fetch_release_file(data, name)
    return path, {"source": data["source"], **acquire.release_origin(data, name, path)}


def install_release_twin(data: Mapping, dataset: str, dest, layout: Mapping) -> Path:
    """Copy the release's ``Sim_{dataset}_full.npz`` to dest after the format and layout checks
    (and the size bound ``data.max_bytes``)."""
    name = release_name(dataset, "full", "sim")
    path, origin = _fetched(data, name)
    load_recording(path, n_rollouts=expected_rollouts(layout), min_steps=int(layout["n_prefix"]) + 1,
                   max_bytes=data.get("max_bytes", DEFAULT_MAX_BYTES))
    log.info("sim variant of %s: the release's own twin %s", dataset, name)
    return acquire.install(path, Path(dest), {**origin, "variant": "sim", "dataset": dataset})


def install_release_splits(data: Mapping, dataset: str, variant: str, out_dir, layout: Mapping) -> dict[str, Path]:
    """Copy the release's six split files of (dataset, variant) into out_dir, unchanged.

    Each must pass the recording contract with the layout's rollout count
    (and the size bound ``data.max_bytes``), and all must have the same
    number of steps (one recording cut six ways).
    Nothing is written unless every file passed."""
    checked, steps = {}, {}
    for split, n_rollouts in split_rollouts(layout).items():
        path, origin = _fetched(data, release_name(dataset, split, variant))
        arrays = load_recording(path, n_rollouts=n_rollouts, min_steps=1,
                                max_bytes=data.get("max_bytes", DEFAULT_MAX_BYTES))
        steps[split] = arrays["measured_angles"].shape[1]
        del arrays  # checked; only the shape is kept (the files are copied as they are)
        checked[split] = (path, origin)
    if len(set(steps.values())) != 1:
        raise RecordingError(f"{dataset} ({variant}) release split files differ in length: {steps} steps")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    for split, (path, origin) in checked.items():
        metadata = {**origin, "dataset": dataset, "split": split, "variant": variant}
        written[split] = acquire.install(path, split_file(out_dir, dataset, split), metadata)
    log.info("%s (%s): the release's split files, %d steps per rollout", dataset, variant, steps["training"])
    return written
