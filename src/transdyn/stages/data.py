"""The data stages: the sim twin, the splits, a rotation block's splits and
the normalization statistics of each grid cell (transdyn.stages.STAGES)."""

from __future__ import annotations

import logging
from pathlib import Path

from transdyn.core.grid import Cell
from transdyn.core.paths import declared_as_written, split_file
from transdyn.data import recordings, release, windows
from transdyn.data.acquire import check_declared_sidecar
from transdyn.data import splits as data_splits   # `splits`: the split rule's output
from transdyn.data.twin import write_twin

log = logging.getLogger(__name__)


def twin(recording, npz, dataset: str, data: dict, twin_options: dict, dt: float, layout: dict,
         meta=None) -> None:
    """rule twin: the sim variant of dataset at npz (and its sidecar, meta:
    recordings.metadata_path of npz): the release's own twin where
    ``data.twin`` is release and the release has one (Sines), else our CAD
    twin of the real recording (transdyn.data.twin.write_twin)."""
    check_declared_sidecar(meta, npz)
    if release.uses_release_twin(data, dataset):
        release.install_release_twin(data, dataset, npz, layout)
        return
    if data["twin"] == "release":
        log.warning("the release has no twin of %s (only of %s): simulating it (data.twin)",
                    dataset, ", ".join(release.TWIN_DATASETS))
    write_twin(recording, npz, twin_options, dt)


def _splits_dir(declared, dataset: str, names) -> Path:
    """The folder of a rule's declared split files, which must be exactly
    the files of the splits `names` there (core.paths.split_file)."""
    out_dir = Path(next(iter(declared))).parent
    declared_as_written(declared, [split_file(out_dir, dataset, name) for name in names], "splits")
    return out_dir


def split(recording, splits, dataset: str, variant: str, data: dict, layout: dict) -> None:
    """rule split: the six splits of (dataset, variant), the files splits
    (the rule's declared outputs, one folder): the release's own files where
    ``data.splits`` is release (and, for sim, the twin is the release's too),
    else cut from the ``_full`` recording."""
    out_dir = _splits_dir(splits, dataset, data_splits.split_names(layout))
    published = variant == "real" or release.uses_release_twin(data, dataset)
    if data["splits"] == "release" and published:
        release.install_release_splits(data, dataset, variant, out_dir, layout)
    else:
        data_splits.write_splits(recording, out_dir, dataset, layout)


def split_block(recording, training, validation, dataset: str, data: dict, layout: dict, block) -> None:
    """rule split_block: the training and validation splits of rotation block
    `block` (>= 1), the files training and validation, cut from the ``_full``
    recording by the release's own rule whatever data.splits says: the
    release publishes block 0's splits only (the tests check that its
    published splits are this rule's cut)."""
    block = int(block)
    names = (data_splits.training_split(block), data_splits.validation_split(block))
    out_dir = _splits_dir([training, validation], dataset, names)
    if data["splits"] == "release":
        log.info("block %d of %s: cut from the recording (the release publishes block 0's splits only)",
                 block, dataset)
    data_splits.write_splits(recording, out_dir, dataset, layout, train_blocks=(block,), names=names)


def normalize(training, normalization, cells) -> None:
    """rule normalize: standardization statistics of the training windows
    (never materialized), one file of normalization per [p, h, "avg" | "raw"]
    of cells, from one load of the split."""
    observations, actions = recordings.observations_actions(recordings.load_recording(training))
    for out_path, cell in zip(normalization, map(Cell.parse, cells)):
        train = windows.Windows(observations, actions, cell.p, cell.h, cell.averaging)
        windows.compute_standardization(train).save(out_path)
        log.info("%s: %d training windows, input dim %d -> %s", cell.name, train.n, train.input_dim, out_path)
