"""Intervals behind "better" and "higher": the transfer gap per label and the two best labels' difference."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from transdyn.evaluation import rankings


def _df(errors: dict) -> pd.DataFrame:
    """errors: {(label, split): per-rollout errors} -> the long table (real, Sines, mae, angle, p = 1)."""
    rows = []
    for (label, split), values in errors.items():
        for rollout, value in enumerate(values):
            rows.append(dict(variant="real", dataset="Sines", block=0, method=label.split("-")[0], label=label, p=1, h=1,
                             averaging=False, split=split, split_kind="iid" if split == "test_iid" else "transfer",
                             rollout=rollout, metric="mae", error_type="angle", error=value, baseline=1.0))
    return pd.DataFrame(rows)


def test_paired_difference_of_a_constant_shift():
    rng = np.random.default_rng(0)
    first = rng.uniform(1, 2, 10)
    out = rankings.paired_difference(first, first + 0.5, 999, rng)
    assert out["difference"] == pytest.approx(0.5) and out["low"] == pytest.approx(0.5)
    assert out["high"] == pytest.approx(0.5) and out["n_rollouts"] == 10
    # all 10 signs must agree to reach the observed mean: P = 2 / 2^10, so (k + 1) / 1000 is tiny
    assert out["p_value"] < 0.01


def test_paired_difference_without_a_difference():
    rng = np.random.default_rng(1)
    first = rng.uniform(1, 2, 30)
    noise = rng.standard_normal(30) * 0.1
    out = rankings.paired_difference(first, first + noise - noise.mean(), 999, rng)
    assert out["low"] < 0 < out["high"] and out["p_value"] > 0.5


def test_paired_difference_is_scipys_percentile_bootstrap_and_a_sampled_sign_flip():
    """The same generator calls: scipy's bootstrap draws the same B
    resamples of the rollouts, then B sign patterns are drawn."""
    from scipy import stats

    first, second = np.random.default_rng(3).lognormal(size=(2, 15))
    out = rankings.paired_difference(first, second, 999, np.random.default_rng(7))
    diff, rng = second - first, np.random.default_rng(7)
    interval = stats.bootstrap((diff,), np.mean, n_resamples=999, vectorized=True, method="percentile",
                               rng=rng).confidence_interval
    flips = rng.choice([-1.0, 1.0], size=(999, 15))
    reached = np.sum(np.abs((flips * diff).mean(axis=1)) >= abs(diff.mean()) * (1 - 1e-12))
    np.testing.assert_allclose([out["low"], out["high"]], [interval.low, interval.high], rtol=1e-12, atol=0)
    assert out["p_value"] == (reached + 1) / 1000 and out["difference"] == diff.mean()


def test_paired_difference_of_one_rollout():
    # every resample is the one rollout, and both sign patterns reach it: p = (B + 1) / (B + 1)
    out = rankings.paired_difference(np.array([1.0]), np.array([1.25]), 99, np.random.default_rng(0))
    assert (out["difference"], out["low"], out["high"]) == (0.25, 0.25, 0.25)
    assert out["p_value"] == 1.0 and out["n_rollouts"] == 1


def test_transfer_gap_interval_by_hand():
    df = _df({("linear-his1", "test_iid"): [1.0, 1.0], ("linear-his1", "test_transfer_1"): [3.0, 3.0],
              ("nn-his1", "test_iid"): [1.0, 2.0], ("nn-his1", "test_transfer_1"): [1.0, 2.0]})
    out = rankings.transfer_gap_intervals(df, n_bootstrap=200, seed=0).set_index("label")
    assert out.loc["linear-his1", ["gap", "low", "high", "ratio"]].tolist() == [2.0, 2.0, 2.0, 3.0]
    assert out.loc["linear-his1", "interval_excludes_0"]
    # nn: iid and transfer both {1, 2}: gap 0, and resampling each side gives an interval around it
    assert out.loc["nn-his1", "gap"] == 0.0 and out.loc["nn-his1", "low"] < 0 < out.loc["nn-his1", "high"]
    assert not out.loc["nn-his1", "interval_excludes_0"]


def test_best_pair_compares_the_two_best_labels_rollout_by_rollout():
    iid_best, iid_second = [1.0, 1.1, 0.9, 1.0], [2.0, 2.1, 1.9, 2.0]
    df = _df({("linear-his1", "test_iid"): iid_best, ("linear-his1", "test_transfer_1"): [5.0, 5.0, 5.0, 5.0],
              ("nn-his1", "test_iid"): iid_second, ("nn-his1", "test_transfer_1"): [4.0, 4.0, 4.0, 4.1],
              ("svgp-his1", "test_iid"): [9.0] * 4, ("svgp-his1", "test_transfer_1"): [9.0] * 4})
    ranks = rankings.average_ranks(df, error_types=("angle",))
    out = rankings.best_pair_differences(df, ranks, n_bootstrap=199, seed=0).set_index("kind")
    assert (out.loc["iid", "best"], out.loc["iid", "second"]) == ("linear-his1", "nn-his1")
    assert out.loc["iid", "difference"] == pytest.approx(1.0) and out.loc["iid", "low"] == pytest.approx(1.0)
    assert (out.loc["transfer", "best"], out.loc["transfer", "second"]) == ("nn-his1", "linear-his1")
    assert out.loc["transfer", "difference"] == pytest.approx(5.0 - 4.025)
