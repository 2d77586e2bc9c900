"""The metric registry: each metric per rollout against a hand computation,
its names in errors files, and a registered metric reaching the long table,
the rankings and MLflow's metrics by name alone."""

from __future__ import annotations

import numpy as np
import pytest

from transdyn.core.config import ConfigError, load_config, report_config
from transdyn.plan import validate
from transdyn.evaluation import metrics
from transdyn.evaluation.evaluate import (error_name, errors_by_metric, load_errors, parse_error_name,
                                          rollout_errors, save_errors)
from transdyn.evaluation.rankings import average_ranks
from transdyn.evaluation.tables import error_table, select, summary_table
from transdyn.tracking.records import _metrics as run_metrics

SPLITS = ("test_iid", "test_transfer_1", "test_transfer_2", "test_transfer_3")


def _two_rollouts():
    """Rollout 0: windows with angle residuals (1, 2, 3) and (3, 0, 0); rollout 1: one window (0, 0, 4)."""
    target = np.zeros((3, 9))
    predicted = np.zeros((3, 9))
    predicted[0, :3] = [1.0, -2.0, 3.0]
    predicted[1, :3] = [-3.0, 0.0, 0.0]
    predicted[2, :3] = [0.0, 0.0, 4.0]
    predicted[:, 3:6] = 1.0                       # every velocity residual 1
    return predicted, target, np.array([0, 0, 1])


def test_mae_and_rmse_per_rollout_by_hand():
    predicted, target, rollout = _two_rollouts()
    out = rollout_errors(predicted, target, rollout, 2, metrics=("mae", "rmse"))
    # mae: mean over windows of the mean |r| over joints
    np.testing.assert_allclose(out["mae/angle"], [(6 / 3 + 3 / 3) / 2, 4 / 3], rtol=1e-15)
    # rmse: sqrt of the mean over windows and joints of r^2
    np.testing.assert_allclose(out["rmse/angle"], [np.sqrt((1 + 4 + 9 + 9) / 6), np.sqrt(16 / 3)], rtol=1e-15)
    np.testing.assert_array_equal(out["mae/velocity"], [1.0, 1.0])
    np.testing.assert_array_equal(out["rmse/velocity"], [1.0, 1.0])
    np.testing.assert_array_equal(out["rmse/torque"], [0.0, 0.0])
    assert out["nonfinite_angle"].tolist() == [0, 0]


def test_a_diverged_window_is_inf_in_every_metric():
    predicted, target, rollout = _two_rollouts()
    predicted[2, 1] = np.nan
    out = rollout_errors(predicted, target, rollout, 2, metrics=("mae", "rmse"))
    assert out["mae/angle"][1] == out["rmse/angle"][1] == np.inf
    assert np.isfinite(out["rmse/angle"][0]) and out["nonfinite_angle"].tolist() == [0, 1]


def test_error_names_round_trip_and_names_without_a_metric_are_no_errors():
    assert error_name("rmse", "velocity") == "rmse/velocity"
    assert error_name("mae", "angle", baseline=True) == "mae/baseline_angle"
    for metric in ("mae", "rmse", "my_metric2"):
        for error_type in ("angle", "velocity", "torque"):
            for baseline in (False, True):
                assert parse_error_name(error_name(metric, error_type, baseline)) == (metric, error_type, baseline)
    assert parse_error_name("angle") is None and parse_error_name("baseline_torque") is None
    assert parse_error_name("nonfinite_angle") is None and parse_error_name("starts") is None
    arrays = {"mae/angle": np.ones(2), "mae/baseline_angle": np.full(2, 3.0), "angle": np.zeros(2)}
    assert list(errors_by_metric(arrays)) == ["mae"]
    ((error, baseline),) = errors_by_metric(arrays)["mae"].values()
    assert error.tolist() == [1, 1] and baseline.tolist() == [3, 3]


def test_registry_refuses_a_taken_or_malformed_name():
    with pytest.raises(ValueError, match="already registered"):
        metrics.register(metrics.Metric("mae", "again", lambda r: r.mean(axis=1)))
    with pytest.raises(ValueError, match="lower-case"):
        metrics.register(metrics.Metric("Bad/Name", "x", lambda r: r.mean(axis=1)))
    with pytest.raises(KeyError, match="not registered"):
        metrics.get("nope")


@pytest.fixture
def max_error_metric():
    """A metric a user adds: the rollout mean of the largest |residual| over joints."""
    metric = metrics.register(metrics.Metric("maxjoint", "largest joint error",
                                             lambda r: np.abs(r).max(axis=1)))
    yield metric
    del metrics.METRICS["maxjoint"]


def _errors_file(path, label_scale: float, metric_names):
    """Errors of a model whose prediction is the target plus label_scale on
    joint 0 of every error_type (the other joints exact), on 2 rollouts per split."""
    errors = {}
    for split in SPLITS:
        target = np.zeros((4, 9))
        predicted = target.copy()
        predicted[:, [0, 3, 6]] = label_scale * (2.0 if split != "test_iid" else 1.0)
        out = rollout_errors(predicted, target, np.array([0, 0, 1, 1]), 2, metrics=metric_names)
        baseline = rollout_errors(target + 5.0, target, np.array([0, 0, 1, 1]), 2, metrics=metric_names)
        out.update({error_name(m, c, True): baseline[error_name(m, c)] for m in metric_names
                    for c in ("angle", "velocity", "torque")})
        errors[split] = out
    meta = dict(variant="real", dataset="Sines", block=0, method="nn", p=1, h=int(label_scale), averaging=False,
                test_blocks={split: k for k, split in enumerate(SPLITS)})
    return save_errors(path, dict(errors=errors, metadata=meta))


def test_a_registered_metric_reaches_the_table_ranks_and_mlflow(max_error_metric, tmp_path):
    names = ("mae", "maxjoint")
    paths = [_errors_file(tmp_path / f"m{k}.npz", float(k), names) for k in (1, 2, 3)]
    errors, _ = load_errors(paths[0])
    assert {"mae/angle", "maxjoint/angle", "maxjoint/baseline_angle"} <= set(errors["test_iid"])
    df = error_table(paths)
    assert set(df["metric"]) == {"mae", "maxjoint"}
    # joint 0 off by k, joints 1-2 exact: mae = k/3, the largest joint error = k
    iid = df[(df["split"] == "test_iid") & (df["error_type"] == "angle")]
    for k in (1, 2, 3):
        rows = iid[(iid["label"] == f"nn-his{k}") & (iid["rollout"] == 0)].set_index("metric")["error"]
        assert rows["mae"] == pytest.approx(k / 3) and rows["maxjoint"] == pytest.approx(k)
    ranks = average_ranks(df, metric="maxjoint")
    assert ranks["iid_rank"].to_dict() == {"nn-his1": 1.0, "nn-his2": 2.0, "nn-his3": 3.0}
    with pytest.raises(ValueError, match="several metrics"):
        select(df)
    summary = summary_table(df)
    assert set(summary["metric"]) == {"mae", "maxjoint"}
    logged = run_metrics({"errors": errors, "seconds": 1.0}, {})
    assert logged["test_iid.maxjoint.angle"] == pytest.approx(1.0)
    assert logged["test_iid.mae.baseline_angle"] == pytest.approx(5.0)


def test_config_refuses_an_unknown_metric_or_a_rank_metric_not_computed():
    config = load_config()
    config["evaluation"]["metrics"] = ["mae", "r2"]
    with pytest.raises(ConfigError, match=r"'evaluation.metrics': \['r2'\] not registered"):
        validate(config)
    config = load_config()
    config["evaluation"]["metrics"] = ["mae"]
    config["report"]["rank_metric"] = "rmse"
    with pytest.raises(ConfigError, match=r"'report.rank_metric': 'rmse' is not in evaluation.metrics"):
        validate(config)


def test_the_aggregate_rule_sees_only_the_sections_it_reads():
    config = load_config()
    base = report_config(config)
    edited = load_config()
    edited["emulator"]["seed"] += 1
    edited["twin"]["viscous_friction"] = [0.5, 0.5, 0.5]
    edited["data"]["edmond"]["timeout_s"] = 1
    assert report_config(edited) == base
    edited["report"]["n_bootstrap"] += 1
    assert report_config(edited) != base


def test_registry_names_lower_case_letters_digits_and_underscores():
    metric = metrics.register(metrics.Metric("p95_abs2", "x", lambda r: np.abs(r).max(axis=1)))
    try:
        assert metrics.get("p95_abs2") is metric and "p95_abs2" in metrics.names()
    finally:
        del metrics.METRICS["p95_abs2"]
    for bad in ("Mae", "rmse-2", "a b", ""):
        with pytest.raises(ValueError, match="lower-case letters, digits and _ only"):
            metrics.register(metrics.Metric(bad, "x", lambda r: r.mean(axis=1)))
    assert "Mae" not in metrics.names()
