"""The release's own split and twin files (data.splits / data.twin: release),
read from a local directory in the release's layout, and the rule that keeps
results of different data apart."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from transdyn.evaluation import evaluate, tables

from transdyn.stages import data as data_stages

from transdyn.data import release
from transdyn.data.acquire import AcquireError
from transdyn.core.config import ConfigError, check_consistency
from transdyn.core.grid import results_name
from transdyn.data.recordings import CHANNELS, RecordingError, load_metadata, load_recording
from transdyn.data.splits import SPLITS

# 4 blocks x (2 test + 1 validation + 3 training) rollouts of 60 steps; 10 discarded
LAYOUT = {"n_blocks": 4, "n_test": 2, "n_validation": 1, "n_training": 3, "n_steps_recorded": 60, "n_prefix": 10}


def _savez(path, arrays):
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


def _reference_splits(full: dict) -> dict:
    """The release's extraction, by hand for this layout: drop 10 steps; block
    0 = 2 test, 1 validation, 3 training; blocks 1-3 give their first 2."""
    cut = {k: v[:, 10:] for k, v in full.items()}
    out = {"test_iid": {k: v[0:2] for k, v in cut.items()}, "validation": {k: v[2:3] for k, v in cut.items()},
           "training": {k: v[3:6] for k, v in cut.items()}}
    for block in (1, 2, 3):
        out[f"test_transfer_{block}"] = {k: v[6 * block:6 * block + 2] for k, v in cut.items()}
    return out


@pytest.fixture
def release_dir(tmp_path):
    """A local copy of a (tiny) release: Sines and its twin, full and split files."""
    root = tmp_path / "release"
    root.mkdir()
    rng = np.random.default_rng(3)
    for name in ("Sines", "Sim_Sines"):
        full = {key: rng.normal(size=(24, 60, 3)) for key in CHANNELS}
        _savez(root / f"{name}_full.npz", full)
        for split, part in _reference_splits(full).items():
            _savez(root / f"{name}_{split}.npz", part)
    return root


def _data(root, **overrides) -> dict:
    return {"source": "local", "local_dir": str(root), "splits": "release", "twin": "release", **overrides}


def test_release_splits_are_copied_unchanged_with_their_origin(release_dir, tmp_path):
    out = tmp_path / "splits"
    written = release.install_release_splits(_data(release_dir), "Sines", "real", out, LAYOUT)
    assert sorted(written) == sorted(SPLITS)
    for split, path in written.items():
        assert path.read_bytes() == (release_dir / f"Sines_{split}.npz").read_bytes()
        meta = load_metadata(path)
        assert meta["source"] == "local" and meta["file"] == f"Sines_{split}.npz" and meta["split"] == split
        assert meta["local_path"] == str((release_dir / f"Sines_{split}.npz").resolve())
    sim = release.install_release_splits(_data(release_dir), "Sines", "sim", tmp_path / "sim", LAYOUT)
    assert sim["training"].read_bytes() == (release_dir / "Sim_Sines_training.npz").read_bytes()


def _split_files(folder: Path) -> list[Path]:
    """What the split rule declares: every split of Sines in folder."""
    return [folder / f"Sines_{split}.npz" for split in SPLITS]


def test_the_split_stage_refuses_outputs_it_would_not_write(release_dir, tmp_path):
    files = _split_files(tmp_path / "derived")
    files[0] = tmp_path / "derived" / "Sines_train.npz"
    with pytest.raises(ValueError, match=r"output splits: the rule declares .*Sines_train.npz.*but the stage writes"):
        data_stages.split(release_dir / "Sines_full.npz", files, "Sines", "real", _data(release_dir, splits="derive"),
                          LAYOUT)
    assert not (tmp_path / "derived").exists()   # refused before anything was written


def test_derived_splits_equal_the_published_ones(release_dir, tmp_path):
    """derive (cut the _full file) and release (the published files) give the same arrays."""
    data = _data(release_dir, splits="derive")
    data_stages.split(release_dir / "Sines_full.npz", _split_files(tmp_path / "derived"), "Sines", "real", data, LAYOUT)
    for split in SPLITS:
        derived = load_recording(tmp_path / "derived" / f"Sines_{split}.npz")
        with np.load(release_dir / f"Sines_{split}.npz") as published:
            for key in CHANNELS:
                np.testing.assert_array_equal(derived[key], published[key])


def test_split_with_the_wrong_rollout_count_writes_nothing(release_dir, tmp_path):
    with np.load(release_dir / "Sines_validation.npz") as part:
        _savez(release_dir / "Sines_validation.npz", {k: np.concatenate([part[k], part[k]]) for k in CHANNELS})
    out = tmp_path / "splits"
    with pytest.raises(RecordingError, match=r"Sines_validation.npz.*1 rollouts|Sines_validation.npz.*expected 1"):
        release.install_release_splits(_data(release_dir), "Sines", "real", out, LAYOUT)
    assert not out.exists() or not any(out.iterdir())


def test_splits_of_different_lengths_are_refused(release_dir, tmp_path):
    with np.load(release_dir / "Sines_test_iid.npz") as part:
        _savez(release_dir / "Sines_test_iid.npz", {k: part[k][:, :40] for k in CHANNELS})
    with pytest.raises(RecordingError, match=r"differ in length: .*'test_iid': 40"):
        release.install_release_splits(_data(release_dir), "Sines", "real", tmp_path / "splits", LAYOUT)


def test_missing_release_file_names_it_and_local_dir(release_dir, tmp_path):
    (release_dir / "Sines_test_transfer_2.npz").unlink()
    with pytest.raises(AcquireError, match=r"Sines_test_transfer_2.npz not found: data.local_dir"):
        release.install_release_splits(_data(release_dir), "Sines", "real", tmp_path / "splits", LAYOUT)


def test_release_twin_for_sines_and_simulated_twin_for_gps(release_dir, tmp_path, caplog):
    dest = tmp_path / "sim" / "Sines_full.npz"
    data_stages.twin(None, dest, "Sines", _data(release_dir), {"viscous_friction": [0.01] * 3},
                                 0.001, LAYOUT)
    assert dest.read_bytes() == (release_dir / "Sim_Sines_full.npz").read_bytes()
    assert load_metadata(dest)["variant"] == "sim" and load_metadata(dest)["file"] == "Sim_Sines_full.npz"
    assert release.uses_release_twin(_data(release_dir), "Sines")
    assert not release.uses_release_twin(_data(release_dir), "GPs")
    assert not release.uses_release_twin(_data(release_dir, twin="simulate"), "Sines")


def test_sim_splits_are_derived_when_the_twin_is_ours(release_dir, tmp_path):
    """splits: release with twin: simulate cuts our twin; the published Sim_ splits are not used."""
    data = _data(release_dir, twin="simulate")
    data_stages.split(release_dir / "Sim_Sines_full.npz", _split_files(tmp_path / "sim"), "Sines", "sim", data, LAYOUT)
    meta = load_metadata(tmp_path / "sim" / "Sines_training.npz")
    assert meta["source"] == str(release_dir / "Sim_Sines_full.npz") and meta["rollouts"] == [3, 4, 5]


@pytest.mark.parametrize("key", ["splits", "twin"])
def test_release_files_need_a_release(default_config, key):
    config = copy.deepcopy(default_config)
    config["data"][key] = "release"
    with pytest.raises(ConfigError, match=rf"data.{key}.*edmond or local"):
        check_consistency(config)


def test_results_label_defaults_to_the_source(default_config):
    config = copy.deepcopy(default_config)
    assert results_name(config) == "emulator"
    config["data"]["source"] = "edmond"
    assert results_name(config) == "edmond"
    config["data"]["name"] = "edmond-v2"
    assert results_name(config) == "edmond-v2"


def _errors_file(path, label):
    tests = [split for split in SPLITS if split.startswith("test_")]
    errors = {split: {**{f"mae/{k}": np.array([0.5, 0.7]) for k in ("angle", "velocity", "torque")},
                      **{f"mae/baseline_{k}": np.ones(2) for k in ("angle", "velocity", "torque")}}
              for split in tests}
    meta = dict(variant="real", dataset="Sines", block=0, method="linear", p=1, h=1, averaging=False,
                data_source=label, results_name=label, test_blocks={split: k for k, split in enumerate(tests)})
    return evaluate.save_errors(path, dict(errors=errors, metadata=meta))


def test_errors_of_different_data_are_never_combined(tmp_path):
    emulated = _errors_file(tmp_path / "a.npz", "emulator")
    real = _errors_file(tmp_path / "b.npz", "edmond")
    assert len(tables.error_table([emulated])) == 4 * 3 * 2
    with pytest.raises(ValueError, match=r"b.npz was evaluated on data 'edmond', .*a.npz on 'emulator'"):
        tables.error_table([emulated, real])
    assert json.loads(json.dumps(evaluate.load_errors(real)[1]))["results_name"] == "edmond"
