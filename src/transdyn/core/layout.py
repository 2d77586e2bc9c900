"""The block layout of a `_full` recording, in numbers: n_blocks blocks of
n_test + n_validation + n_training rollouts, one block per controller
distribution (the config's `layout`). A leaf module: recordings checks a
file's size with it, splits cuts the blocks with it."""

from __future__ import annotations

from typing import Mapping


def block_size(layout: Mapping) -> int:
    """Rollouts per block, B = n_test + n_validation + n_training."""
    return int(layout["n_test"] + layout["n_validation"] + layout["n_training"])


def expected_rollouts(layout: Mapping) -> int:
    """Rollouts S in a ``_full`` file: n_blocks x the block size."""
    return int(layout["n_blocks"]) * block_size(layout)
