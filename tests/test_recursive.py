"""Recursive rollouts of one-step models (transdyn.evaluation.recursive):
exact against the closed-form multi-step prediction of a known linear
system, diverging rollouts reported, and the errors file of a rollout."""

import re

import numpy as np
import pandas as pd
import pytest

from transdyn.data import recordings
from transdyn.data.windows import Windows, compute_standardization
from transdyn.evaluation.recursive import evaluate_rollouts, rollout
from transdyn.evaluation.tables import COLUMNS, diverged_table
from transdyn.core.grid import Cell
from transdyn.evaluation.label_sets import label
from transdyn.methods import Method, get


def _linear_system(n_rollouts=6, n_steps=1300, seed=0):
    """y_{t+1} = A y_t + B u_t, A stable (spectral radius 0.95), u white."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((9, 9)))
    a = q @ np.diag(np.linspace(0.5, 0.95, 9)) @ q.T
    b = 0.1 * rng.standard_normal((9, 3))
    u = rng.standard_normal((n_rollouts, n_steps, 3))
    y = np.zeros((n_rollouts, n_steps, 9))
    y[:, 0] = rng.standard_normal((n_rollouts, 9))
    for t in range(n_steps - 1):
        y[:, t + 1] = y[:, t] @ a.T + u[:, t] @ b.T
    return a, b, y, u


def _closed_form(a, b, y, u, rollout_ids, t, horizon):
    """y_{t+P} = A^P y_t + sum_j A^{P-1-j} B u_{t+j}."""
    out = y[rollout_ids, t] @ np.linalg.matrix_power(a, horizon).T
    for j in range(horizon):
        out += u[rollout_ids, t + j] @ (np.linalg.matrix_power(a, horizon - 1 - j) @ b).T
    return out


@pytest.fixture(scope="module")
def system_and_model():
    a, b, y, u = _linear_system()
    train = Windows(y, u, 1, 1, False)
    model = get("linear")(seed=0, ridge=0.0, jitter=1e-12)
    model.fit(train, Windows(y[:2], u[:2], 1, 1, False, stride=7), compute_standardization(train))
    return a, b, y, u, model


def test_one_step_fit_is_exact(system_and_model):
    a, b, y, u, model = system_and_model
    windows = Windows(y, u, 1, 1, False, starts=np.arange(9, 200))
    rows = np.arange(windows.n)
    np.testing.assert_allclose(model.predict_windows(windows), windows.targets(rows), atol=1e-9)


@pytest.mark.parametrize("horizon", [10, 100])
def test_rollout_of_a_linear_system_is_its_closed_form(system_and_model, horizon):
    a, b, y, u, model = system_and_model
    starts = np.arange(9, y.shape[1] - 1001, 37)
    predicted = rollout(model, y, u, starts, [1, horizon])
    rollout_ids, t = np.repeat(np.arange(y.shape[0]), starts.size), np.tile(starts, y.shape[0])
    exact = _closed_form(a, b, y, u, rollout_ids, t, horizon)
    scale = np.abs(exact).max()
    np.testing.assert_allclose(predicted[horizon], exact, atol=1e-8 * scale)
    # the first step is the direct one-step prediction of the same windows
    windows = Windows(y, u, 1, 1, False, starts=starts)
    np.testing.assert_allclose(predicted[1], model.predict_windows(windows), atol=1e-12)
    # and not the recorded future: feeding back predictions is what is tested
    assert not np.allclose(predicted[horizon], _closed_form(a, b, y, u, rollout_ids, t, 1))


def test_rollout_with_history_and_averaging_matches_a_step_by_step_loop(system_and_model):
    """h = 3 with averaged inputs: the batched rollout equals a plain loop that
    rebuilds each window's inputs from a per-window trajectory."""
    a, b, y, u, _ = system_and_model
    train = Windows(y, u, 1, 3, True)
    model = get("linear")(seed=0, ridge=0.0, jitter=1e-12)
    model.fit(train, Windows(y[:2], u[:2], 1, 3, True, stride=7), compute_standardization(train))
    starts = np.array([9, 400, 1000])
    predicted = rollout(model, y, u, starts, [5])[5]
    for row, (r, t) in enumerate((r, t) for r in range(y.shape[0]) for t in starts):
        trajectory = list(y[r, t - 2:t + 1])
        for k in range(5):
            hist = np.array(trajectory[-3:])
            inputs = np.concatenate([u[r, t + k - 2:t + k + 1].mean(0), hist.mean(0)])[None]
            trajectory.append(model.predict(inputs, hist[-1:])[0])
        np.testing.assert_allclose(predicted[row], trajectory[-1], rtol=1e-10, atol=1e-12)


def test_rollout_refuses_a_multi_step_model_and_late_starts(system_and_model):
    a, b, y, u, model = system_and_model
    with pytest.raises(ValueError, match="start indices must lie in"):
        rollout(model, y, u, np.array([y.shape[1] - 5]), [10])
    direct = get("linear")(seed=0)
    direct.cell_ = Cell(10, 1, False)
    with pytest.raises(ValueError, match="one-step model"):
        rollout(direct, y, u, np.array([9]), [10])


def test_evaluate_rollouts_reports_a_diverging_model(system_and_model, tmp_path):
    """An unstable one-step model (its predicted change scaled by 10: the
    map's eigenvalues reach 1 - 10 x 0.5 = -4) overflows within 1000 steps:
    every test rollout scores inf and the windows are counted, none dropped;
    the stable model's are finite."""
    a, b, y, u, model = system_and_model
    model.save(tmp_path / "stable")
    unstable = get("linear")(seed=0)
    unstable.__dict__.update(model.__dict__)
    unstable.weights_ = 10.0 * model.weights_
    unstable.save(tmp_path / "unstable")
    # a test split: the recording's channels, long enough for the shared starts
    arrays = {"measured_angles": y[..., 0:3], "measured_velocities": y[..., 3:6], "measured_torques": y[..., 6:9],
              "constrained_torques": u, "desired_torques": u}
    split = recordings.save_recording(tmp_path / "Toy_test_iid.npz", arrays, metadata={"split": "test_iid"})
    for name, finite in (("stable", True), ("unstable", False)):
        results = evaluate_rollouts(tmp_path / name, {"test_iid": split}, stride=50, horizons=[10, 1000])
        errors = results[1000]["errors"]["test_iid"]
        assert np.isfinite(errors["mae/angle"]).all() == finite, name
        if not finite:
            assert np.isinf(errors["mae/angle"]).all() and (errors["nonfinite_angle"] > 0).all()
        meta = results[1000]["metadata"]
        assert meta["method"] == "rec-linear" and meta["p"] == 1000 and meta["h"] == 1
        assert results[10]["n_windows"]["test_iid"] == y.shape[0] * errors["starts"].size


def test_rec_labels():
    assert label("rec-linear", 10, False) == "rec-linear-his10"
    assert label("rec-nn", 1, True) == "rec-avg-nn-his1"
    assert label("rec-sysid-ls", 1, False) == "rec-sysid-ls"


def test_rollouts_only_to_horizons_of_the_benchmark_grid():
    """A rollout ranks beside the direct models of its horizon: with the
    grid at p = 1 only, the smoke config's rollouts to 10 are not made."""
    import copy

    from transdyn.core.config import load_config
    from transdyn.plan import recursive_horizons, recursive_keys
    from smoke_run import SMOKE

    config = load_config(SMOKE)
    assert recursive_horizons(config) == [10]
    keys = recursive_keys(config, "linear")
    assert ("real/Sines/b0/rec-linear/p10_h1_raw", "real/Sines/b0/linear/p1_h1_raw") in [
        (rolled.path, one_step.path) for rolled, one_step in keys]
    narrow = copy.deepcopy(config)
    narrow["benchmark"]["horizons"] = [1]
    assert recursive_horizons(narrow) == [] and recursive_keys(narrow) == []


def test_the_diverged_table_counts_per_split_kind_every_recursive_label_and_every_label_that_diverged():
    def rows(label, split, errors, metric="mae", error_type="angle"):
        return [dict(variant="real", dataset="Sines", block=0, method=label, label=label, p=10, h=1, averaging=False,
                     split=split, test_block=int(split[-1]) if "transfer" in split else 0,
                     split_kind="transfer" if "transfer" in split else "iid", rollout=k, metric=metric,
                     error_type=error_type, error=e, baseline=1.0) for k, e in enumerate(errors)]

    inf = float("inf")
    df = pd.DataFrame(
        rows("rec-a", "test_iid", [1.0, 2.0]) + rows("rec-a", "test_transfer_1", [1.0, 1.0, 3.0])
        + rows("b", "test_iid", [1.0, 1.0]) + rows("b", "test_transfer_1", [inf, 1.0]) + rows("b", "test_transfer_2", [inf, inf])
        + rows("c", "test_iid", [1.0, 1.0]) + rows("c", "test_transfer_1", [1.0, 1.0])
        + rows("c", "test_iid", [inf, inf], metric="rmse") + rows("c", "test_iid", [inf, inf], error_type="velocity"),
        columns=list(COLUMNS))
    table = diverged_table(df, "mae")
    got = {(r.label, r.split_kind): (r.n_rollouts, r.diverged) for r in table.itertuples()}
    # c diverged only in another metric and another error type: not listed
    assert got == {("b", "iid"): (2, 0), ("b", "transfer"): (4, 3), ("rec-a", "iid"): (2, 0),
                   ("rec-a", "transfer"): (3, 0)}
    assert table["label"].tolist() == ["b", "b", "rec-a", "rec-a"] and table["p"].eq(10).all()


# ---- what evaluate_rollouts reports besides the errors ---------------------------

@pytest.fixture(scope="module")
def averaged_model_and_splits(system_and_model, tmp_path_factory):
    """An h = 3 averaged one-step model saved with known training facts, and
    two test splits of the linear system (its recordings' channels)."""
    a, b, y, u, _ = system_and_model
    root = tmp_path_factory.mktemp("rollouts")
    train = Windows(y, u, 1, 3, True)
    model = get("linear")(seed=3, ridge=0.0, jitter=1e-12)
    model.fit(train, Windows(y[:2], u[:2], 1, 3, True, stride=7), compute_standardization(train))
    model.fit_seconds_, model.train_peak_rss_mb_ = 1.25, 12.5
    model.save(root / "model")
    splits = {}
    for role, rows in (("test_iid", slice(0, 3)), ("test_transfer_1", slice(3, 5))):
        arrays = {"measured_angles": y[rows, :, 0:3], "measured_velocities": y[rows, :, 3:6],
                  "measured_torques": y[rows, :, 6:9], "constrained_torques": u[rows], "desired_torques": u[rows]}
        splits[role] = recordings.save_recording(root / f"Toy_{role}.npz", arrays, metadata={"split": role})
    return Method.load(root / "model"), root / "model", splits


class _Clock:
    """time.perf_counter advancing 1 s a call: a rollout of a split then takes exactly 1 s."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        self.now += 1.0
        return self.now


def test_a_rollouts_result_and_metadata_are_the_models_facts_and_its_own(averaged_model_and_splits, monkeypatch):
    """Each P's result: the errors of every split on the shared starts at the
    stride (exact for this exact one-step model), every metric asked for, its
    seconds (P / max P of each split's rollout, summed over the splits) and its
    metadata: the one-step model's facts, the caller's (but method and p),
    its own counts and costs."""
    from transdyn.core.revision import git_commit
    from transdyn.data.windows import start_indices
    from transdyn.evaluation import recursive
    from transdyn.data.recordings import observations_actions
    from transdyn.evaluation.evaluate import directory_bytes, input_example, rollout_errors

    model, model_dir, splits = averaged_model_and_splits
    monkeypatch.setattr(recursive.time, "perf_counter", _Clock())
    given = {"method": "ignored", "p": 999, "dataset": "Toy", "variant": "real", "block": 0}
    results = evaluate_rollouts(model_dir, splits, stride=50, horizons=[100, 10], metadata=given,
                                metrics=("mae", "rmse"))
    assert sorted(results) == [10, 100]
    length = recordings.load_recording(splits["test_iid"])["measured_angles"].shape[1]
    starts = start_indices(length, 100, 3, "shared", 50)
    n_windows = {"test_iid": 3 * starts.size, "test_transfer_1": 2 * starts.size}
    for p, result in results.items():
        assert set(result) == {"errors", "n_windows", "seconds", "input_example", "metadata"}
        assert result["n_windows"] == n_windows and result["seconds"] == pytest.approx(2 * p / 100)
        for split, errors in result["errors"].items():
            np.testing.assert_array_equal(errors["starts"], starts)
            obs, act = observations_actions(recordings.load_recording(splits[split]))
            rows, t = np.repeat(np.arange(obs.shape[0]), starts.size), np.tile(starts, obs.shape[0])
            expected = rollout_errors(rollout(model, obs, act, starts, [p])[p], obs[rows, t + p], rows,
                                      obs.shape[0], ("mae", "rmse"))
            for name in ("mae/angle", "rmse/angle", "mae/torque"):
                np.testing.assert_array_equal(errors[name], expected[name])
            assert errors["mae/angle"].shape == (obs.shape[0],)
        # the one-step model's input (p = 1) on the first split's shared starts, as its MLflow model takes it
        obs, act = observations_actions(recordings.load_recording(splits["test_iid"]))
        assert result["input_example"] == input_example(Windows(obs, act, 1, 3, True, starts="shared"))
        total = sum(n_windows.values())
        assert result["metadata"] == {
            "method": "rec-linear", "p": p, "h": 3, "averaging": True, "stride": 50,
            "recursive_of": str(model_dir), "validation_score": model.validation_score_, "fit_seconds": 1.25,
            "convergence": model.convergence_, "seeds": {"model": 3}, "git_commit": git_commit(),
            "dataset": "Toy", "variant": "real", "block": 0, "n_windows": n_windows,
            "evaluate_seconds": result["seconds"], "metrics": ["mae", "rmse"],
            "predict_us_per_window": 1e6 * result["seconds"] / total, "model_bytes": directory_bytes(model_dir),
            "n_parameters": model.n_parameters_, "train_peak_rss_mb": 12.5}


def test_no_test_split_scores_nothing_and_costs_nothing_per_window(averaged_model_and_splits):
    """No test split: no windows, no seconds, and no cost per window (not a division by zero)."""
    _, model_dir, _ = averaged_model_and_splits
    result = evaluate_rollouts(model_dir, {}, stride=50, horizons=[10])[10]
    assert result["errors"] == {} and result["n_windows"] == {} and result["seconds"] == 0.0
    assert result["input_example"] is None and result["metadata"]["predict_us_per_window"] is None


def test_rollout_refuses_channels_of_the_wrong_shape(system_and_model):
    """Observations (S, T, 9) and actions (S, T, 3), each checked on its own."""
    a, b, y, u, model = system_and_model
    starts = np.array([9])
    for obs, act in ((y[0], u), (y[..., :8], u), (y, u[..., :2]), (y, u[:, :-1])):
        with pytest.raises(ValueError, match=r"observations \(S, T, 9\) and actions \(S, T, 3\) expected, "
                                             f"got {re.escape(str(obs.shape))} and {re.escape(str(act.shape))}"):
            rollout(model, obs, act, starts, [2])


def test_a_diverging_rollout_warns_of_nothing_and_batches_change_nothing(system_and_model):
    """Overflow and invalid values of a diverging model are counted by the
    scoring, not warned about, whatever the caller's numpy settings; the
    batch size only splits the work (to the last bit but BLAS's rounding)."""
    import warnings

    a, b, y, u, model = system_and_model
    unstable = get("linear")(seed=0)
    unstable.__dict__.update(model.__dict__)
    unstable.weights_ = 10.0 * model.weights_
    starts = np.arange(9, 200, 13)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        diverged = rollout(unstable, y, u, starts, [1000])[1000]
    assert not np.isfinite(diverged).all()
    whole = rollout(model, y, u, starts, [1, 50])
    for batch_size in (1, 7, 10_000):
        parts = rollout(model, y, u, starts, [1, 50], batch_size=batch_size)
        for p in (1, 50):
            np.testing.assert_allclose(parts[p], whole[p], rtol=1e-12, atol=1e-14)   # BLAS rounds by batch
