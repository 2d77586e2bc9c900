"""Cut a `_full` recording into the paper's training / validation / test splits.

A `_full` file holds ``n_blocks`` blocks of ``B = n_test + n_validation +
n_training`` rollouts, one block per controller distribution (docs/protocol.md,
"Splits"). Block 0 is the training distribution: its first ``n_test``
rollouts are the iid test set, the next ``n_validation`` the validation set
and the last ``n_training`` the training set. Block k >= 1 contributes only
its first ``n_test`` rollouts, as the transfer test set k. The first
``n_prefix`` recorded steps of every rollout are discarded (start-up
transient), so the release's 15000 steps become T = 14000.

Rotation (``benchmark.train_blocks``): training on block k >= 1 takes that
block's validation and training rollouts (the same positions within the
block as block 0's) as the extra splits ``validation_b{k}`` and
``training_b{k}``; its test sets are the blocks' test splits above, each
playing the role transdyn.core.grid.role_blocks gives it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transdyn.core.layout import block_size, expected_rollouts
from transdyn.data.recordings import load_metadata, load_recording, save_recording

#: Split names of the release (4 blocks: iid + 3 transfer sets).
SPLITS = (
    "training",
    "validation",
    "test_iid",
    "test_transfer_1",
    "test_transfer_2",
    "test_transfer_3",
)

_LAYOUT_KEYS = ("n_blocks", "n_test", "n_validation", "n_training", "n_prefix")


def _check_layout(layout: dict) -> None:
    """Refuse a layout with missing or non-positive counts, naming the key."""
    for key in _LAYOUT_KEYS:
        if key not in layout:
            raise KeyError(f"layout: missing key {key!r} (need {', '.join(_LAYOUT_KEYS)})")
        value = layout[key]
        # n_prefix may be 0 (keep every step); every count must be >= 1.
        lowest = 0 if key == "n_prefix" else 1
        if int(value) != value or value < lowest:
            raise ValueError(f"layout: {key} must be an integer >= {lowest}, got {value!r}")


def split_names(layout: dict) -> tuple[str, ...]:
    """Split names for this layout: SPLITS when n_blocks is 4 (the release)."""
    transfer = tuple(f"test_transfer_{k}" for k in range(1, int(layout["n_blocks"])))
    return ("training", "validation", "test_iid") + transfer


def training_split(block: int) -> str:
    """The training split of a training block: "training" (block 0, the
    release's name) or "training_b{k}"."""
    return "training" if int(block) == 0 else f"training_b{int(block)}"


def validation_split(block: int) -> str:
    """The validation split of a training block: "validation" or "validation_b{k}"."""
    return "validation" if int(block) == 0 else f"validation_b{int(block)}"


def test_split(block: int) -> str:
    """The split holding a block's test rollouts: "test_iid" (block 0) or "test_transfer_{k}"."""
    return "test_iid" if int(block) == 0 else f"test_transfer_{int(block)}"


def rotation_splits(train_blocks) -> tuple[str, ...]:
    """The extra split names the training blocks other than 0 need."""
    return tuple(name for b in train_blocks if int(b) != 0 for name in (training_split(b), validation_split(b)))


def split_indices(layout: dict, train_blocks=(0,)) -> dict[str, np.ndarray]:
    """Rollout indices of every split into the `_full` file.

    Returns {split: int64 array}, e.g. on the release (B = 50):
    test_iid 0..8, validation 9..11, training 12..49, test_transfer_k = 50k..50k+8;
    with train_blocks (1,): validation_b1 59..61, training_b1 62..99.
    """
    _check_layout(layout)
    size = block_size(layout)
    n_test, n_validation = int(layout["n_test"]), int(layout["n_validation"])
    test = np.arange(n_test, dtype=np.int64)
    indices = {
        "training": np.arange(n_test + n_validation, size, dtype=np.int64),
        "validation": np.arange(n_test, n_test + n_validation, dtype=np.int64),
        "test_iid": test,
    }
    for k in range(1, int(layout["n_blocks"])):
        indices[f"test_transfer_{k}"] = k * size + test
    for k in train_blocks:
        if not 0 <= int(k) < int(layout["n_blocks"]):
            raise ValueError(f"training block {k}: not a block of the layout (n_blocks = {layout['n_blocks']})")
        indices[training_split(k)] = int(k) * size + indices["training"]
        indices[validation_split(k)] = int(k) * size + indices["validation"]
    return indices


def _check_arrays(arrays: dict, layout: dict) -> None:
    """Refuse channels whose rollout or step count does not fit the layout."""
    n_rollouts = expected_rollouts(layout)
    n_prefix = int(layout["n_prefix"])
    for key, array in arrays.items():
        if array.ndim != 3:
            raise ValueError(f"channel {key!r}: expected (S, T, 3), got shape {array.shape}")
        if array.shape[0] != n_rollouts:
            raise ValueError(
                f"channel {key!r}: layout needs {n_rollouts} rollouts "
                f"(n_blocks x block size), got {array.shape[0]}"
            )
        if array.shape[1] <= n_prefix:
            raise ValueError(
                f"channel {key!r}: {array.shape[1]} steps, not more than n_prefix={n_prefix}"
            )


def split_recording(arrays: dict, layout: dict, train_blocks=(0,), names=None) -> dict[str, dict[str, np.ndarray]]:
    """Select each split's rollouts (names: only these splits) and drop the
    first n_prefix steps.

    arrays: {channel: (S_full, T_recorded, 3)}.
    Returns {split: {channel: (S_split, T_recorded - n_prefix, 3)}}, fresh
    contiguous copies (not views into the full recording).
    """
    _check_layout(layout)
    _check_arrays(arrays, layout)
    n_prefix = int(layout["n_prefix"])
    return {
        split: {key: np.ascontiguousarray(array[rollouts, n_prefix:]) for key, array in arrays.items()}
        for split, rollouts in split_indices(layout, train_blocks).items()
        if names is None or split in names
    }


def write_splits(full_path, out_dir, dataset: str, layout: dict, train_blocks=(0,), names=None) -> dict[str, Path]:
    """Write `{out_dir}/{dataset}_{split}.npz` for every split of a `_full`
    file, with the rotation's training and validation splits of
    train_blocks; names: only these splits (default all).

    Each file is written atomically and validated by recordings.save_recording;
    its JSON sidecar names the source, the rollouts taken and the source's own
    metadata (e.g. the emulator's seeds). Returns {split: path}.
    """
    _check_layout(layout)
    n_rollouts = expected_rollouts(layout)
    # load_recording refuses a file that does not fit the layout, naming it.
    full = load_recording(full_path, n_rollouts=n_rollouts, min_steps=int(layout["n_prefix"]) + 1)
    splits = split_recording(full, layout, train_blocks, names)
    indices = split_indices(layout, train_blocks)
    source_metadata = load_metadata(full_path)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for split, arrays in splits.items():
        metadata = {
            "dataset": dataset,
            "split": split,
            "source": str(full_path),
            "rollouts": indices[split].tolist(),
            "n_prefix": int(layout["n_prefix"]),
            "source_metadata": source_metadata,
        }
        paths[split] = save_recording(out_dir / f"{dataset}_{split}.npz", arrays, metadata=metadata)
    return paths
