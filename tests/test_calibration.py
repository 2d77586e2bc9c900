"""Calibration of predicted distributions: NLL and coverage against a
hand-made Gaussian case, the nn ensemble's distribution, and what evaluate,
the tables and the reliability figure make of a probabilistic model."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from transdyn.data.windows import Windows, compute_standardization
from transdyn.evaluation import metrics
from transdyn.evaluation.evaluate import evaluate_split, rollout_errors
from transdyn.reporting.figures import reliability_figure
from transdyn.evaluation.tables import calibration_table
from transdyn.methods import Method, get

N = 200_000   # windows of the Gaussian case: coverage's sampling error ~ sqrt(0.09 / (3 N)) = 0.0004


def _gaussian_case(sigma_true=0.3, seed=0):
    """Residuals of a model whose errors are N(0, sigma_true^2) on every joint."""
    rng = np.random.default_rng(seed)
    target = rng.normal(0.0, sigma_true, size=(N, 9))
    return np.zeros((N, 9)), target, np.repeat([0, 1], N // 2)


def test_nll_by_hand():
    residual, variance = np.array([[0.0, 1.0, 2.0]]), np.array([[1.0, 4.0, 0.25]])
    expected = np.mean([0.5 * np.log(2 * np.pi * v) + 0.5 * r ** 2 / v for r, v in zip(residual[0], variance[0])])
    np.testing.assert_allclose(metrics.gaussian_nll(residual, variance), [expected], rtol=1e-15)
    # coverage50: |r| <= 0.6745 sigma; r = 0 in, r = 1 (sigma 2) in, r = 2 (sigma 0.5) out
    np.testing.assert_allclose(metrics.covered(residual, variance, 0.5), [2 / 3])


@pytest.mark.parametrize("sigma_claimed,covers", [(0.3, True), (0.15, False)])
def test_a_correct_predictor_covers_its_levels_an_overconfident_one_does_not(sigma_claimed, covers):
    predicted, target, rollout = _gaussian_case()
    variance = np.full_like(target, sigma_claimed ** 2)
    out = rollout_errors(predicted, target, rollout, 2, ("coverage50", "coverage90", "nll", "sharpness", "mae"),
                         variance=variance)
    tolerance = 5 * np.sqrt(0.09 / (3 * N / 2))     # 5 sampling standard errors per rollout
    if covers:
        np.testing.assert_allclose(out["coverage90/angle"], 0.9, atol=tolerance)
        np.testing.assert_allclose(out["coverage50/angle"], 0.5, atol=tolerance)
        # the expected NLL of a correct Gaussian: 0.5 log(2 pi sigma^2) + 0.5
        np.testing.assert_allclose(out["nll/angle"], 0.5 * np.log(2 * np.pi * 0.09) + 0.5, atol=0.01)
    else:
        # half the std: the 90 % interval holds P(|Z| < 0.82) = 0.59 of the targets
        assert (out["coverage90/angle"] < 0.9 - 100 * tolerance).all()
        np.testing.assert_allclose(out["coverage90/angle"], 2 * 0.7940 - 1, atol=0.01)
    np.testing.assert_allclose(out["sharpness/angle"], sigma_claimed, rtol=1e-9)   # a mean of N equal values


def test_distribution_metrics_only_where_a_variance_is_given():
    predicted, target, rollout = _gaussian_case()
    out = rollout_errors(predicted[:100], target[:100], np.zeros(100, int), 1, ("mae", "nll"))
    assert "mae/angle" in out and "nll/angle" not in out
    variance = np.full((100, 9), 0.09)
    variance[3, 0] = 0.0                      # a non-positive variance: nll is +inf, eq. (2) is not touched
    out = rollout_errors(predicted[:100], target[:100], np.zeros(100, int), 1, ("mae", "nll"), variance=variance)
    assert np.isinf(out["nll/angle"]).all() and out["badvariance_angle"][0] == 1 and np.isfinite(out["nll/velocity"])
    assert out["nonfinite_angle"][0] == 0
    np.testing.assert_allclose(out["mae/angle"], np.abs(target[:100, :3] - predicted[:100, :3]).mean(), rtol=1e-12)


# ---- the nn ensemble -----------------------------------------------------------------

BUDGET = dict(n_members=3, grid=dict(lr=[3e-3], l2=[0.0], layers=[1], units=[32]), batch_size=256, max_epochs=3,
              patience=3, max_batches_per_epoch=10, device="cpu")


@pytest.fixture(scope="module")
def ensemble(small_splits):
    torch.set_num_threads(1)
    obs, act = small_splits["real"]["training"]
    train = Windows(obs, act, 10, 1, False)
    validation = Windows(*small_splits["real"]["validation"], 10, 1, False)
    model = get("nn-ensemble")(seed=0, **BUDGET).fit(train, validation, compute_standardization(train))
    test = Windows(*small_splits["real"]["test_iid"], 10, 1, False, starts="shared", stride=5)
    return model, test


def test_ensemble_is_its_members_mean_and_variance(ensemble):
    model, test = ensemble
    rows = np.arange(0, test.n, 3)
    inputs, current = test.inputs(rows), test.current(rows)
    members = np.stack([m.predict(inputs, current) for m in model.members_])
    mean, variance = model.predict_distribution(inputs, current)
    np.testing.assert_allclose(mean, members.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(variance, members.var(axis=0), rtol=1e-12)
    np.testing.assert_allclose(model.predict(inputs, current), mean, rtol=1e-12)
    assert [m.seed for m in model.members_] == [0, 1, 2]
    assert (variance[:, :3] > 0).all()                                  # independently seeded: they differ
    assert model.n_parameters_ == sum(m.n_parameters_ for m in model.members_)
    assert {e["member"] for e in model.training_log_} == {0, 1, 2}


def test_stacked_members_equal_their_separate_fits(ensemble, small_splits):
    """The ensemble's members, trained side by side as one stacked network,
    equal `nn` fitted alone with the same seeds, to float32 round-off: the
    same epochs (each member's plateau rule), validation losses and
    predictions; an nn alone is no stack, so the sums run in another order."""
    model, test = ensemble
    train = Windows(*small_splits["real"]["training"], 10, 1, False)
    validation = Windows(*small_splits["real"]["validation"], 10, 1, False)
    stats = compute_standardization(train)
    member = {k: v for k, v in BUDGET.items() if k != "n_members"}
    rows = np.arange(0, test.n, 5)
    for k, stacked in enumerate(model.members_):
        alone = get("nn")(seed=k, **member).fit(train, validation, stats)
        assert [e["epoch"] for e in stacked.training_log_] == [e["epoch"] for e in alone.training_log_]
        np.testing.assert_allclose([e["val_loss"] for e in stacked.training_log_],
                                   [e["val_loss"] for e in alone.training_log_], rtol=1e-4)
        np.testing.assert_allclose(stacked.predict_windows(test, rows), alone.predict_windows(test, rows),
                                   rtol=1e-4, atol=1e-5)
        assert stacked.validation_score_ == pytest.approx(alone.validation_score_, rel=1e-4)
        assert stacked.convergence_["checks"] == alone.convergence_["checks"]


def test_a_member_stopped_by_its_plateau_leaves_the_stack(small_splits):
    """patience 1, min_delta 5 %: the members stop after different numbers of
    epochs; those still in the stack train on exactly as alone."""
    train = Windows(*small_splits["real"]["training"], 10, 1, False)
    validation = Windows(*small_splits["real"]["validation"], 10, 1, False)
    stats = compute_standardization(train)
    member = dict(BUDGET, max_epochs=15, patience=1, lr_cuts=0, min_delta=0.05)
    member.pop("n_members")
    model = get("nn-ensemble")(seed=0, n_members=3, **member).fit(train, validation, stats)
    epochs = [len(m.training_log_) for m in model.members_]
    assert len(set(epochs)) > 1 and max(epochs) < 15, epochs
    for k, stacked in enumerate(model.members_):
        alone = get("nn")(seed=k, **member).fit(train, validation, stats)
        assert len(alone.training_log_) == epochs[k] and alone.convergence_["converged"] is True
        np.testing.assert_allclose([e["val_loss"] for e in stacked.training_log_],
                                   [e["val_loss"] for e in alone.training_log_], rtol=1e-4)


def test_member_zero_is_the_cells_nn_model_taken_over(ensemble, small_splits):
    """An ensemble given the cell's nn model (the same seed and member
    hyper-parameters) keeps it as member 0 untrained and predicts exactly as
    the ensemble that trained all its members; another seed is refused."""
    model, test = ensemble
    train = Windows(*small_splits["real"]["training"], 10, 1, False)
    validation = Windows(*small_splits["real"]["validation"], 10, 1, False)
    stats = compute_standardization(train)
    member = {k: v for k, v in BUDGET.items() if k != "n_members"}
    nn_model = get("nn")(seed=0, **member).fit(train, validation, stats)
    reused = get("nn-ensemble")(seed=0, **BUDGET)
    reused.reuse_member(nn_model)
    reused.fit(train, validation, stats)
    assert reused.members_[0] is nn_model and [m.seed for m in reused.members_] == [0, 1, 2]
    rows = np.arange(0, test.n, 5)
    for k in (1, 2):    # stacked two by two instead of three: the same members
        np.testing.assert_allclose(reused.members_[k].predict_windows(test, rows),
                                   model.members_[k].predict_windows(test, rows), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="member 0 can only be an nn model of seed 0"):
        get("nn-ensemble")(seed=0, **BUDGET).reuse_member(get("nn")(seed=1, **member))
    other_stats = compute_standardization(Windows(*small_splits["real"]["validation"], 10, 1, False))
    with pytest.raises(ValueError, match="standardized differently"):
        stale = get("nn-ensemble")(seed=0, **BUDGET)
        stale.reuse_member(nn_model)
        stale.fit(train, validation, other_stats)


def test_ensemble_save_load_and_refusals(ensemble, tmp_path):
    model, test = ensemble
    model.save(tmp_path / "ensemble")
    loaded = Method.load(tmp_path / "ensemble")
    rows = np.arange(0, test.n, 7)
    for a, b in zip(model.predict_windows_distribution(test, rows), loaded.predict_windows_distribution(test, rows)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="n_members must be >= 2"):
        get("nn-ensemble")(n_members=1)
    with pytest.raises(NotImplementedError, match="predicts no distribution"):
        get("nn")().predict_distribution(np.zeros((1, 1)), np.zeros((1, 9)))


def test_evaluate_scores_a_distribution_and_a_reliability_curve(ensemble, tmp_path):
    model, test = ensemble
    names = ("mae", "nll", "coverage50", "coverage90", "sharpness")
    out = evaluate_split(model, test, metrics=names)
    for name in names:
        assert out[f"{name}/angle"].shape == (test.n_rollouts,), name
    assert np.isnan(out["nll/baseline_angle"]).all() and np.isfinite(out["mae/baseline_angle"]).all()
    curve = out["reliability_angle"]
    assert curve.shape == (len(metrics.RELIABILITY_LEVELS),) and (np.diff(curve) >= 0).all()
    # by hand from the same predictions: the curve pools every window and joint at each level; the
    # coverage metrics are per-rollout means at 0.5 and 0.9, whose window-weighted mean is the pooled share
    rows = np.arange(test.n)
    mean, variance = model.predict_windows_distribution(test, rows)
    residual, var = test.targets(rows)[:, :3] - mean[:, :3], variance[:, :3]
    np.testing.assert_allclose(curve, [metrics.covered(residual, var, level).mean()
                                       for level in metrics.RELIABILITY_LEVELS], rtol=1e-12)
    windows_per_rollout = np.bincount(test.index[:, 0], minlength=test.n_rollouts)
    for name, level in (("coverage50", 0.5), ("coverage90", 0.9)):
        pooled = np.average(out[f"{name}/angle"], weights=windows_per_rollout)
        assert pooled == pytest.approx(metrics.covered(residual, var, level).mean(), rel=1e-12), name


def test_calibration_table_puts_iid_and_transfer_side_by_side():
    rows = []
    for label, metric_values in (("svgp-his1", {"nll": (1.0, 3.0), "coverage90": (0.9, 0.6), "mae": (0.1, 0.4)}),
                                 ("linear-his1", {"mae": (0.2, 0.3)})):
        for metric, (iid, transfer) in metric_values.items():
            for split, kind, value in (("test_iid", "iid", iid), ("test_transfer_1", "transfer", transfer)):
                rows.append(dict(variant="real", dataset="Sines", block=0, label=label, p=1, split=split,
                                 split_kind=kind, metric=metric, error_type="angle", error=value, baseline=np.nan))
    table = calibration_table(pd.DataFrame(rows))
    assert table["label"].tolist() == ["svgp-his1"]          # only the labels with a distribution
    row = table.iloc[0]
    assert (row["nll_iid"], row["nll_transfer"], row["coverage90_iid"], row["coverage90_transfer"]) == (
        1.0, 3.0, 0.9, 0.6)
    assert (row["mae_iid"], row["mae_transfer"]) == (0.1, 0.4)


def test_reliability_figure(tmp_path):
    levels = metrics.RELIABILITY_LEVELS
    table = pd.DataFrame([dict(variant="real", dataset="Sines", block=0, method="svgp", label="svgp-his1", p=p,
                               split_kind=kind, error_type="angle", level=level,
                               observed=level if kind == "iid" else 0.6 * level)
                          for p in (1, 10) for kind in ("iid", "transfer") for level in levels])
    path = reliability_figure(table, tmp_path / "reliability.png", "test", "Sines")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
