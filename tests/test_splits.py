"""Splits select exactly the protocol's rollouts (docs/protocol.md, "Splits") and drop the start-up prefix."""

import numpy as np
import pytest

from transdyn.data import recordings
from transdyn.data.splits import SPLITS, split_indices, split_names, split_recording, write_splits

CHANNELS = ("measured_angles", "measured_velocities", "measured_torques",
            "constrained_torques", "desired_torques")
RELEASE = {"n_blocks": 4, "n_test": 9, "n_validation": 3, "n_training": 38,
           "n_steps_recorded": 15000, "n_prefix": 1000}
SMALL = {"n_blocks": 3, "n_test": 2, "n_validation": 1, "n_training": 4, "n_prefix": 5}

# Every value encodes (channel k, rollout i, step s) as 1000 k + i + s / 1e5.
STEP_SCALE = 1e5


def labelled_recording(n_rollouts, n_steps):
    """{channel: (S, T, 3)} whose values identify channel, rollout and step."""
    rollout = np.arange(n_rollouts)[:, None, None]
    step = np.arange(n_steps)[None, :, None]
    base = rollout + step / STEP_SCALE + np.zeros((1, 1, 3))
    return {key: 1000.0 * k + base for k, key in enumerate(CHANNELS)}


def decode(array, channel_number):
    """(S, T, 3) labelled values -> rollout (S, T, 3), step (S, T, 3) ints."""
    value = array - 1000.0 * channel_number
    rollout = np.floor(value + 1e-9)
    step = np.rint((value - rollout) * STEP_SCALE)
    return rollout.astype(int), step.astype(int)


def test_release_indices_match_facts():
    indices = split_indices(RELEASE)
    assert tuple(indices) == SPLITS == split_names(RELEASE)
    np.testing.assert_array_equal(indices["test_iid"], np.arange(0, 9))
    np.testing.assert_array_equal(indices["validation"], np.arange(9, 12))
    np.testing.assert_array_equal(indices["training"], np.arange(12, 50))
    for k in (1, 2, 3):
        np.testing.assert_array_equal(indices[f"test_transfer_{k}"], np.arange(50 * k, 50 * k + 9))


def test_small_layout_indices():
    indices = split_indices(SMALL)        # blocks of 7: [test 2 | validation 1 | training 4]
    assert tuple(indices) == ("training", "validation", "test_iid", "test_transfer_1", "test_transfer_2")
    np.testing.assert_array_equal(indices["test_iid"], [0, 1])
    np.testing.assert_array_equal(indices["validation"], [2])
    np.testing.assert_array_equal(indices["training"], [3, 4, 5, 6])
    np.testing.assert_array_equal(indices["test_transfer_1"], [7, 8])
    np.testing.assert_array_equal(indices["test_transfer_2"], [14, 15])


@pytest.mark.parametrize("layout, n_steps", [(RELEASE, RELEASE["n_prefix"] + 3), (SMALL, 12)])
def test_split_recording_selects_rollouts_and_drops_prefix(layout, n_steps):
    n_rollouts = layout["n_blocks"] * (layout["n_test"] + layout["n_validation"] + layout["n_training"])
    splits = split_recording(labelled_recording(n_rollouts, n_steps), layout)
    indices = split_indices(layout)
    assert set(splits) == set(indices)
    for split, arrays in splits.items():
        assert set(arrays) == set(CHANNELS)
        for k, key in enumerate(CHANNELS):
            array = arrays[key]
            assert array.shape == (indices[split].size, n_steps - layout["n_prefix"], 3)
            rollout, step = decode(array, k)
            np.testing.assert_array_equal(rollout[:, 0, 0], indices[split])
            # First remaining step is step n_prefix; steps stay in order.
            np.testing.assert_array_equal(step[0, :, 0], np.arange(layout["n_prefix"], n_steps))
            assert (rollout == rollout[:, :1, :1]).all() and (step == step[:1, :, :1]).all()


def test_split_recording_refuses_wrong_sizes():
    with pytest.raises(ValueError, match="rollouts"):
        split_recording(labelled_recording(20, 12), SMALL)
    with pytest.raises(ValueError, match="n_prefix"):
        split_recording(labelled_recording(21, 5), SMALL)
    with pytest.raises(KeyError, match="n_prefix"):
        split_indices({k: v for k, v in SMALL.items() if k != "n_prefix"})


def test_write_splits_round_trip(tmp_path):
    full = labelled_recording(21, 12)
    full_path = tmp_path / "Toy_full.npz"
    np.savez(full_path, **full)
    paths = write_splits(full_path, tmp_path / "splits", "Toy", SMALL)
    expected = split_recording(full, SMALL)
    for split, path in paths.items():
        assert path.name == f"Toy_{split}.npz"
        loaded = recordings.load_recording(path)
        for key in CHANNELS:
            np.testing.assert_array_equal(loaded[key], expected[split][key])
        metadata = recordings.load_metadata(path)
        assert metadata["split"] == split and metadata["n_prefix"] == SMALL["n_prefix"]
        assert metadata["rollouts"] == split_indices(SMALL)[split].tolist()


def test_write_splits_refuses_layout_mismatch(tmp_path):
    full_path = tmp_path / "Toy_full.npz"
    np.savez(full_path, **labelled_recording(20, 12))
    with pytest.raises(recordings.RecordingError):
        write_splits(full_path, tmp_path / "splits", "Toy", SMALL)
    assert not (tmp_path / "splits").exists() or not any((tmp_path / "splits").iterdir())
