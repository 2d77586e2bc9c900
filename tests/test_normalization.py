"""A normalization file is tied to its (p, h, averaging) cell: train_model
refuses one computed for another cell, and a file of another format version."""

import numpy as np
import pytest

from transdyn.stages import fitting
from transdyn.core.formats import FormatError
from transdyn.core.grid import Cell, ModelKey

from transdyn.data import recordings, splits
from transdyn.data.windows import Standardization, Windows, compute_standardization, windows_from_split
from transdyn.methods import Method


@pytest.fixture(scope="module")
def split_files(small_recordings, small_config, tmp_path_factory):
    """training, validation and test_iid split files of the small real recording."""
    folder = tmp_path_factory.mktemp("splits")
    parts = splits.split_recording(small_recordings["real"], small_config["layout"])
    return {name: recordings.save_recording(folder / f"{name}.npz", parts[name])
            for name in ("training", "validation", "test_iid")}


def _stats_file(split_files, tmp_path, p, h, avg, name="norm.npz"):
    obs, act = recordings.observations_actions(recordings.load_recording(split_files["training"]))
    path = tmp_path / name
    compute_standardization(Windows(obs, act, p, h, avg)).save(path)
    return path


def _train(split_files, norm, tmp_path, p, h, avg):
    out = tmp_path / "model"
    key = ModelKey("real", "Sines", 0, "linear", Cell(p, h, avg))
    fitting.train(key, {"max_windows": 2000}, {"seed": 0, "validation_stride": 50},
                  split_files["training"], split_files["validation"], norm, out)
    return out


def test_the_cell_is_stored_and_the_right_cell_trains(split_files, tmp_path):
    norm = _stats_file(split_files, tmp_path, 10, 2, True)
    stats = Standardization.load(norm)
    assert (stats.horizon, stats.history, stats.averaging) == (10, 2, True)
    out = _train(split_files, norm, tmp_path, 10, 2, True)
    # "trains": the saved model is of this cell, standardized by this file, and predicts finite values
    model = Method.load(out)
    assert model.cell_ == Cell(10, 2, True) and model.cell_.name == "p10_h2_avg"
    np.testing.assert_array_equal(model.stats_.input_mean, stats.input_mean)
    test = windows_from_split(split_files["test_iid"], 10, 2, True, starts="shared")
    assert np.isfinite(model.predict_windows(test, rows=np.arange(50))).all()


@pytest.mark.parametrize("asked", [(100, 2, True), (10, 5, True), (10, 2, False)],
                         ids=["wrong-p", "wrong-h", "wrong-averaging"])
def test_a_file_of_another_cell_is_refused(split_files, tmp_path, asked):
    norm = _stats_file(split_files, tmp_path, 10, 2, True)
    p, h, avg = asked
    with pytest.raises(ValueError) as info:
        _train(split_files, norm, tmp_path, p, h, avg)
    message = str(info.value)
    assert "\n" not in message and str(norm) in message
    assert "computed for p=10, h=2, averaging=True" in message
    assert f"asked for p={p}, h={h}, averaging={avg}" in message
    assert not (tmp_path / "model").exists()


def test_averaged_files_of_different_p_have_the_same_width_but_are_told_apart(split_files, tmp_path):
    """The case the stored cell exists for: the width alone cannot tell them apart."""
    a = Standardization.load(_stats_file(split_files, tmp_path, 10, 2, True, "a.npz"))
    b = Standardization.load(_stats_file(split_files, tmp_path, 100, 2, True, "b.npz"))
    assert a.input_mean.shape == b.input_mean.shape
    a.check_cell(10, 2, True, a.input_mean.size)
    with pytest.raises(ValueError, match="asked for p=100"):
        a.check_cell(100, 2, True, b.input_mean.size)


def _unversioned(split_files, tmp_path, p, h, avg):
    """A file as an earlier, unreleased transdyn wrote it: the four arrays, no format version."""
    stats = Standardization.load(_stats_file(split_files, tmp_path, p, h, avg, "new.npz"))
    path = tmp_path / "old.npz"
    np.savez(path, input_mean=stats.input_mean, input_std=stats.input_std,
             target_mean=stats.target_mean, target_std=stats.target_std)
    return path


def test_a_file_without_the_format_version_is_refused_and_nothing_trains(split_files, tmp_path):
    path = _unversioned(split_files, tmp_path, 10, 2, True)
    with pytest.raises(FormatError) as info:
        Standardization.load(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message and "no format version" in message
    assert "reads version 1 only" in message and "-R normalize" in message
    with pytest.raises(FormatError):
        _train(split_files, path, tmp_path, 10, 2, True)
    assert not (tmp_path / "model").exists()


def test_a_file_of_another_format_version_is_refused(split_files, tmp_path):
    stats = Standardization.load(_stats_file(split_files, tmp_path, 10, 2, True))
    path = tmp_path / "v2.npz"
    np.savez(path, input_mean=stats.input_mean, input_std=stats.input_std, target_mean=stats.target_mean,
             target_std=stats.target_std, horizon=10, history=2, averaging=True, format=2)
    with pytest.raises(FormatError, match=r"v2\.npz: a normalization file of format version 2; this transdyn "
                                          r"reads version 1 only"):
        Standardization.load(path)
