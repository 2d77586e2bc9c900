"""Stage 6: eq. (2) per rollout, shared start indices, errors files."""

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from transdyn.evaluation.evaluate import (evaluate_model, evaluate_split, git_commit, load_errors, rollout_errors,
                               save_errors)
from transdyn.methods import Method
from transdyn.methods.linear import LinearRidge
from transdyn.data.recordings import save_recording
from transdyn.data.windows import Windows, compute_standardization, windows_from_split

T = 1200  # shared starts t = 9 .. T-1001 = 199: 191 per rollout
N_STARTS = 191
ROLLOUTS = dict(training=3, validation=1, test_iid=2, test_transfer_1=2, test_transfer_2=2, test_transfer_3=2)
TEST_SPLITS = [s for s in ROLLOUTS if s.startswith("test")]


def _random_walk(rng, n_rollouts: int) -> dict:
    """Five release channels (S, T, 3): observations a random walk driven by the actions."""
    act = rng.normal(size=(n_rollouts, T, 3))
    obs = np.cumsum(0.01 * np.concatenate([act, act, act], axis=2)
                    + 0.001 * rng.normal(size=(n_rollouts, T, 9)), axis=1)
    return dict(measured_angles=obs[..., 0:3], measured_velocities=obs[..., 3:6],
                measured_torques=obs[..., 6:9], constrained_torques=act, desired_torques=act.copy())


@pytest.fixture(scope="module")
def split_files(tmp_path_factory):
    """{split: path} of a small random-walk dataset "Walk" (T = 1200)."""
    root, rng = tmp_path_factory.mktemp("splits"), np.random.default_rng(7)
    return {split: save_recording(root / f"Walk_{split}.npz", _random_walk(rng, n))
            for split, n in ROLLOUTS.items()}


def _fit_and_save(split_files, directory, p, h, avg=False):
    train = windows_from_split(split_files["training"], p, h, avg)
    val = windows_from_split(split_files["validation"], p, h, avg)
    model = LinearRidge(ridge=1e-3).fit(train, val, compute_standardization(train))
    model.save(directory)
    return model


# ---- eq. (2) -----------------------------------------------------------------

def _hand_example():
    """3 windows: two of rollout 0, one of rollout 1; target 0.5 everywhere.

    |error| per window (angle | velocity | torque joints):
      w0 (rollout 0): 1 2 3 | 0 0 0 | 3 3 3   -> means 2,   0, 3
      w1 (rollout 0): 3 0 0 | 6 0 0 | 3 3 3   -> means 1,   2, 3
      w2 (rollout 1): .3 .3 .3 | 1 2 6 | 0 0 0 -> means 0.3, 3, 0
    rollout 0: angle (2+1)/2 = 1.5, velocity (0+2)/2 = 1, torque 3;
    rollout 1: angle 0.3, velocity 3, torque 0.
    """
    error = np.array([[1, 2, 3, 0, 0, 0, 3, 3, 3],
                      [-3, 0, 0, 6, 0, 0, -3, -3, -3],
                      [0.3, 0.3, 0.3, 1, -2, 6, 0, 0, 0]], dtype=float)
    target = np.full((3, 9), 0.5)
    return target + error, target, np.array([0, 0, 1])


def test_rollout_errors_hand_computed():
    predicted, target, rollout = _hand_example()
    out = rollout_errors(predicted, target, rollout, n_rollouts=2)
    np.testing.assert_allclose(out["mae/angle"], [1.5, 0.3])
    np.testing.assert_allclose(out["mae/velocity"], [1.0, 3.0])
    np.testing.assert_allclose(out["mae/torque"], [3.0, 0.0])
    assert out["nonfinite_angle"].tolist() == [0, 0]


def test_nonfinite_prediction_makes_that_rollout_inf():
    predicted, target, rollout = _hand_example()
    predicted[1, 4] = np.nan      # velocity of rollout 0
    predicted[2, 0] = np.inf      # angle of rollout 1
    out = rollout_errors(predicted, target, rollout, n_rollouts=2)
    assert out["mae/velocity"].tolist() == [np.inf, 3.0]
    assert out["mae/angle"].tolist() == [1.5, np.inf]
    np.testing.assert_allclose(out["mae/torque"], [3.0, 0.0])   # other channels untouched
    assert out["nonfinite_velocity"].tolist() == [1, 0]
    assert out["nonfinite_angle"].tolist() == [0, 1]


def test_a_bad_variance_spoils_the_variance_metrics_only():
    """Eq. (2) reads the mean only: a variance of 0 (w0) or NaN (w1) in rollout
    0's angles makes nll +inf there, while mae keeps the hand example's 1.5."""
    predicted, target, rollout = _hand_example()
    variance = np.ones((3, 9))
    variance[0, 1], variance[1, 0] = 0.0, np.nan
    out = rollout_errors(predicted, target, rollout, 2, ("mae", "rmse", "nll"), variance=variance)
    np.testing.assert_allclose(out["mae/angle"], [1.5, 0.3])
    # rmse of rollout 0's angles: sqrt((1 + 4 + 9 + 9 + 0 + 0) / 6)
    np.testing.assert_allclose(out["rmse/angle"], [np.sqrt(23 / 6), 0.3])
    # rollout 1 untouched: residual -0.3 on each joint, variance 1
    half_log = 0.5 * np.log(2 * np.pi)
    assert out["nll/angle"][0] == np.inf
    np.testing.assert_allclose(out["nll/angle"][1], half_log + 0.5 * 0.09)
    # velocity variances are fine: residuals (0, 0, 0) and (-6, 0, 0) -> mean r^2/2 over joints 0 and 6
    np.testing.assert_allclose(out["nll/velocity"][0], half_log + 3.0)
    assert out["badvariance_angle"].tolist() == [2, 0] and out["badvariance_velocity"].tolist() == [0, 0]
    assert out["nonfinite_angle"].tolist() == [0, 0]     # the mean itself is finite


def test_a_bad_mean_still_spoils_every_metric_and_counts_apart_from_the_variance():
    predicted, target, rollout = _hand_example()
    predicted[2, 0] = np.nan                     # rollout 1's angle mean
    variance = np.ones((3, 9))
    variance[2, 0] = np.inf                      # and its variance
    out = rollout_errors(predicted, target, rollout, 2, ("mae", "nll"), variance=variance)
    assert out["mae/angle"].tolist() == [1.5, np.inf] and out["nll/angle"][1] == np.inf
    assert out["nonfinite_angle"].tolist() == [0, 1] and out["badvariance_angle"].tolist() == [0, 1]
    assert "badvariance_angle" not in rollout_errors(predicted, target, rollout, 2)


def test_rollout_errors_refuses_bad_input():
    predicted, target, rollout = _hand_example()
    with pytest.raises(ValueError, match="differ"):
        rollout_errors(predicted, target[:2], rollout, 2)
    with pytest.raises(ValueError, match="rollout ids"):
        rollout_errors(predicted, target, np.array([0, 0, 2]), 2)
    with pytest.raises(ValueError, match="no windows"):
        rollout_errors(predicted, target, rollout, 3)


# ---- shared start indices ------------------------------------------------------

def test_windows_share_starts_across_p_and_h():
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(2, T, 9)), rng.normal(size=(2, T, 3))
    sets = {(p, h): {tuple(r) for r in Windows(obs, act, p, h, False, starts="shared").index}
            for p in (1, 10, 100) for h in (1, 10)}
    reference = sets[(1, 1)]
    assert len(reference) == 2 * N_STARTS
    assert all(s == reference for s in sets.values())


def test_evaluate_model_uses_the_same_starts_for_every_setting(split_files, tmp_path):
    starts = {}
    for p in (1, 10, 100):
        for h in (1, 10):
            _fit_and_save(split_files, tmp_path / f"p{p}_h{h}", p, h)
            result = evaluate_model(tmp_path / f"p{p}_h{h}", {"test_iid": split_files["test_iid"]}, stride=1)
            starts[(p, h)] = result["errors"]["test_iid"]["starts"]
            assert result["n_windows"]["test_iid"] == ROLLOUTS["test_iid"] * N_STARTS
    for value in starts.values():
        np.testing.assert_array_equal(value, np.arange(9, T - 1000))


# ---- one model, end to end -------------------------------------------------------

META = dict(variant="real", dataset="Walk", budget="smoke", data_source="emulator",
            seeds=dict(emulator=1, model=0), git_commit="abc1234")


@pytest.fixture(scope="module")
def evaluated(split_files, tmp_path_factory):
    directory = tmp_path_factory.mktemp("models") / "linear"
    model = _fit_and_save(split_files, directory, p=10, h=1)
    paths = {s: split_files[s] for s in TEST_SPLITS}
    return model, directory, evaluate_model(directory, paths, stride=3, metadata=dict(META, method="linear"))


def test_evaluate_model_shapes_and_baseline(evaluated, split_files):
    model, _, result = evaluated
    assert set(result["errors"]) == set(TEST_SPLITS)
    n_starts = -(-N_STARTS // 3)  # stride 3 keeps every third start
    for split, errors in result["errors"].items():
        n = ROLLOUTS[split]
        assert result["n_windows"][split] == n * n_starts
        for name in ("angle", "velocity", "torque"):
            assert errors[f"mae/{name}"].shape == (n,) and errors[f"mae/baseline_{name}"].shape == (n,)
            assert np.all(np.isfinite(errors[f"mae/{name}"])) and np.all(errors[f"mae/baseline_{name}"] > 0)


def test_the_evaluation_time_is_measured_and_kept_in_the_errors_file(evaluated, split_files, tmp_path):
    _, directory, _ = evaluated
    paths = {s: split_files[s] for s in TEST_SPLITS}
    start = time.perf_counter()
    result = evaluate_model(directory, paths, stride=3, metadata=dict(META, method="linear"))
    wall = time.perf_counter() - start
    assert 0 < result["seconds"] <= wall          # load + predict, inside the call
    _, meta = load_errors(save_errors(tmp_path / "errors.npz", result))
    assert meta["evaluate_seconds"] == result["seconds"]   # what the record and MLflow read back


class _OffsetModel:
    """Predicts y_t + OFFSET: a model whose eq. (2) error is known by hand."""
    OFFSET = np.array([0.1, -0.2, 0.3, 1.0, 0.0, -1.0, 2.0, 2.0, -2.0])

    def predict_windows(self, windows, batch_size=4096):
        return windows.current(np.arange(windows.n)) + self.OFFSET


def test_evaluate_split_hand_computed():
    # one rollout of T = 1012 steps: shared starts t = 9, 10, 11; horizon p = 3
    n_steps, p = 1012, 3
    rng = np.random.default_rng(3)
    obs, act = rng.normal(size=(1, n_steps, 9)), rng.normal(size=(1, n_steps, 3))
    out = evaluate_split(_OffsetModel(), Windows(obs, act, p, 1, False, starts="shared"))
    assert out["starts"].tolist() == [9, 10, 11]
    y = obs[0]
    for name, joints in (("angle", (0, 1, 2)), ("velocity", (3, 4, 5)), ("torque", (6, 7, 8))):
        model_sum = baseline_sum = 0.0
        for t in (9, 10, 11):
            for j in joints:
                model_sum += abs(y[t + p, j] - (y[t, j] + _OffsetModel.OFFSET[j]))
                baseline_sum += abs(y[t + p, j] - y[t, j])      # no change: y_{t+p} predicted as y_t
        assert out[f"mae/{name}"].shape == (1,) and out[f"mae/baseline_{name}"].shape == (1,)
        assert out[f"mae/{name}"][0] == pytest.approx(model_sum / 9, rel=1e-12)
        assert out[f"mae/baseline_{name}"][0] == pytest.approx(baseline_sum / 9, rel=1e-12)
        assert out[f"nonfinite_{name}"].tolist() == [0]


def test_linear_beats_no_change_on_iid(evaluated):
    # the walk is driven linearly by the actions: a working pipeline must see it
    errors = evaluated[2]["errors"]["test_iid"]
    assert np.all(errors["mae/angle"] < 0.5 * errors["mae/baseline_angle"])


def test_errors_file_round_trip(evaluated, tmp_path):
    model, _, result = evaluated
    path = save_errors(tmp_path / "errors" / "p10_h1_raw.npz", result)
    errors, metadata = load_errors(path)
    assert set(errors) == set(result["errors"])
    for split, arrays in result["errors"].items():
        assert set(errors[split]) == set(arrays)
        for name, value in arrays.items():
            np.testing.assert_array_equal(errors[split][name], value)
    for key, value in META.items():
        assert metadata[key] == value
    assert (metadata["method"], metadata["p"], metadata["h"], metadata["averaging"]) == ("linear", 10, 1, False)
    assert metadata["stride"] == 3
    assert metadata["validation_score"] == pytest.approx(model.validation_score_)
    assert metadata["n_windows"] == result["n_windows"]
    assert [p.name for p in path.parent.iterdir()] == [path.name]   # no temp file left behind


def test_evaluate_model_refuses_contradictions(evaluated, split_files):
    _, directory, _ = evaluated
    with pytest.raises(ValueError, match="only test splits"):
        evaluate_model(directory, {"training": split_files["training"]}, stride=1)
    with pytest.raises(ValueError, match="p=100"):
        evaluate_model(directory, {"test_iid": split_files["test_iid"]}, stride=1, metadata=dict(p=100))


def test_evaluate_split_reports_divergence(split_files, tmp_path):
    model = _fit_and_save(split_files, tmp_path / "m", p=1, h=1)
    loaded = Method.load(tmp_path / "m")
    loaded.weights_ = loaded.weights_ * np.inf   # a diverged model
    windows = windows_from_split(split_files["test_iid"], 1, 1, False, starts="shared", stride=10)
    out = evaluate_split(loaded, windows)
    assert np.all(np.isinf(out["mae/angle"])) and np.all(out["nonfinite_angle"] > 0)
    # the no-change baseline does not depend on the model: the same as the healthy model's
    healthy = evaluate_split(model, windows)
    for name in ("angle", "velocity", "torque"):
        np.testing.assert_array_equal(out[f"mae/baseline_{name}"], healthy[f"mae/baseline_{name}"])
        assert np.all(np.isfinite(healthy[f"mae/{name}"]))


def test_git_commit_is_the_checkout_head():
    # the library runs from this checkout (tests run from the repository root)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent,
                          capture_output=True, text=True, check=True).stdout.strip()
    full = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent,
                          capture_output=True, text=True, check=True).stdout.strip()
    commit = git_commit()
    assert commit == head and full.startswith(commit)


# ---- what each check and each metadata field says ------------------------------------

def test_metadata_comes_from_the_model_when_nothing_is_given(split_files, tmp_path):
    _fit_and_save(split_files, tmp_path / "m", p=10, h=1, avg=True)
    model = Method.load(tmp_path / "m")
    result = evaluate_model(tmp_path / "m", {"test_iid": split_files["test_iid"]}, stride=4, metrics=("mae", "rmse"))
    meta = result["metadata"]
    assert set(meta) == {"method", "p", "h", "averaging", "stride", "validation_score", "fit_seconds", "convergence",
                         "seeds", "git_commit", "n_windows", "evaluate_seconds", "metrics",
                         "predict_us_per_window", "model_bytes", "n_parameters", "train_peak_rss_mb"}
    assert (meta["method"], meta["p"], meta["h"], meta["averaging"], meta["stride"]) == ("linear", 10, 1, True, 4)
    assert meta["validation_score"] == model.validation_score_ and meta["fit_seconds"] == model.fit_seconds_
    assert meta["convergence"] == model.convergence_ and meta["seeds"] == {"model": model.seed}
    assert meta["git_commit"] == git_commit()
    # the cost: linear at p = 10, h = 1 averaged has (12 + 3 + 1) x 9 weights (inputs, bias; outputs)
    assert meta["n_parameters"] == model.weights_.size == model.n_parameters_ > 0
    assert meta["model_bytes"] == sum(f.stat().st_size for f in (tmp_path / "m").rglob("*") if f.is_file())
    assert 0 < meta["predict_us_per_window"] < 1e6
    assert meta["n_windows"] == result["n_windows"] == {"test_iid": ROLLOUTS["test_iid"] * -(-N_STARTS // 4)}
    assert meta["evaluate_seconds"] == result["seconds"] > 0
    assert meta["metrics"] == ["mae", "rmse"]
    assert {"mae/angle", "rmse/angle", "mae/baseline_torque", "rmse/baseline_torque"} <= set(result["errors"]["test_iid"])


@pytest.mark.parametrize("key, value", [("method", "nn"), ("p", 100), ("h", 10), ("averaging", True), ("stride", 5)])
def test_evaluate_model_refuses_each_contradicting_field(evaluated, split_files, key, value):
    _, directory, _ = evaluated     # linear, p = 10, h = 1, raw; evaluated here with stride 1
    with pytest.raises(ValueError, match=rf"metadata {key}={value!r}, but the model in .* has"):
        evaluate_model(directory, {"test_iid": split_files["test_iid"]}, stride=1, metadata={key: value})


@pytest.mark.parametrize("shape, target_shape, rollout, n_rollouts, message", [
    ((3, 8), (3, 8), [0, 0, 1], 2, r"predicted: expected \(n, 9\), got \(3, 8\)"),
    ((3, 9, 1), (3, 9, 1), [0, 0, 1], 2, r"predicted: expected \(n, 9\), got \(3, 9, 1\)"),
    ((3, 9), (2, 9), [0, 0, 1], 2, r"target \(2, 9\) and predicted \(3, 9\) differ"),
    ((3, 9), (3, 9), [0, 1], 2, r"rollout: expected \(3,\), got \(2,\)"),
    ((3, 9), (3, 9), [0, 0, 2], 2, r"rollout ids must lie in \[0, 2\), got 0\.\.2"),
    ((3, 9), (3, 9), [-1, 0, 1], 2, r"rollout ids must lie in \[0, 2\), got -1\.\.1"),
    ((3, 9), (3, 9), [0, 0, 2], 3, r"rollouts \[1\] have no windows"),
])
def test_rollout_errors_refuses_bad_inputs_saying_which(shape, target_shape, rollout, n_rollouts, message):
    with pytest.raises(ValueError, match=message):
        rollout_errors(np.zeros(shape), np.zeros(target_shape), np.array(rollout), n_rollouts)


def test_nonfinite_counts_are_integers_and_errors_float64():
    predicted = np.zeros((3, 9), dtype=np.float32)
    predicted[0, 4] = np.inf
    out = rollout_errors(predicted, np.ones((3, 9), dtype=np.float32), [0, 0, 1], 2)
    assert out["nonfinite_velocity"].dtype == np.int64 and out["nonfinite_velocity"].tolist() == [1, 0]
    assert out["mae/angle"].dtype == np.float64 and out["mae/angle"].tolist() == [1.0, 1.0]
    assert out["mae/velocity"].tolist() == [np.inf, 1.0]


def test_load_errors_refuses_a_file_that_is_not_an_errors_file(tmp_path):
    np.savez(tmp_path / "other.npz", angle=np.ones(2))
    with pytest.raises(KeyError, match=r"other\.npz: not an errors file, no key 'metadata'"):
        load_errors(tmp_path / "other.npz")


def test_bad_metadata_leaves_no_errors_file(evaluated, tmp_path):
    _, _, result = evaluated
    with pytest.raises(TypeError, match="not JSON serializable"):
        save_errors(tmp_path / "e.npz", dict(result, metadata={"bad": object()}))
    assert list(tmp_path.iterdir()) == []
