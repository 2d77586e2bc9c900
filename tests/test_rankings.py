"""average_ranks and rank_correlation on constructed error tables: shared
resampling of rollouts, resampling within each split, the percentile
interval, ties (all labels equal, diverged labels), missing rollouts and too
few labels."""

import warnings

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from transdyn.evaluation.rankings import average_ranks, rank_correlation
from transdyn.evaluation.tables import COLUMNS

TRANSFER = ("test_transfer_1", "test_transfer_2", "test_transfer_3")


def table(errors: dict, p=1, error_type="angle") -> pd.DataFrame:
    """errors: {label: {split: per-rollout errors}} -> the long table (COLUMNS)."""
    rows = []
    for label, per_split in errors.items():
        for split, values in per_split.items():
            for rollout, value in enumerate(np.asarray(values, dtype=float)):
                rows.append(dict(variant="real", dataset="Sines", block=0, method=label, label=label, p=p, h=1,
                                 averaging=False, split=split,
                                 test_block=int(split.split("_")[-1]) if "transfer" in split else 0,
                                 split_kind="iid" if split == "test_iid" else "transfer",
                                 rollout=rollout, metric="mae", error_type=error_type, error=value, baseline=1.0))
    return pd.DataFrame(rows, columns=list(COLUMNS))


def correlation(df, **kwargs):
    return rank_correlation(df, error_types=("angle",), **kwargs)


def test_every_label_is_resampled_on_the_same_rollouts():
    """A and B have perfectly correlated per-rollout errors, A always below B
    on iid and above on transfer, with a spread across rollouts far larger
    than the offset: resampled on the same rollouts their order never flips
    (tau = -1 in every resample); resampled independently it would flip."""
    spread = np.random.default_rng(1).uniform(0, 10, size=(4, 20))
    a = {"test_iid": spread[0], **{s: spread[k + 1] + 0.01 for k, s in enumerate(TRANSFER)}}
    b = {"test_iid": spread[0] + 0.01, **{s: spread[k + 1] for k, s in enumerate(TRANSFER)}}
    result = correlation(table({"A": a, "B": b}), n_bootstrap=300)
    assert result["tau"] == -1.0
    assert result["low"] == result["high"] == -1.0


def test_the_transfer_rollouts_are_resampled_within_each_split():
    """Errors constant within each transfer split: resampled within the
    splits, every resample has the point means (tau = 1 throughout); pooled
    across splits, draws rich in test_transfer_2 would put B ahead of A."""
    a = {"test_iid": np.full(6, 1.0), "test_transfer_1": np.full(6, 0.0),
         "test_transfer_2": np.full(6, 10.0), "test_transfer_3": np.full(6, 5.0)}
    b = {"test_iid": np.full(6, 2.0), "test_transfer_1": np.full(6, 10.0),
         "test_transfer_2": np.full(6, 0.5), "test_transfer_3": np.full(6, 5.0)}
    result = correlation(table({"A": a, "B": b}), n_bootstrap=300)
    assert result["tau"] == 1.0
    assert result["low"] == result["high"] == 1.0


def _random_errors(n_labels=4, n_rollouts=8, seed=3):
    rng = np.random.default_rng(seed)
    return {f"m{i}": {s: rng.gamma(2.0, 1.0 + 0.2 * i, size=n_rollouts) for s in ("test_iid",) + TRANSFER}
            for i in range(n_labels)}


def test_the_interval_is_the_2_5_and_97_5_percentiles_of_the_bootstrap_taus():
    """A plain reimplementation with the same generator calls: one draw per
    split (iid, then transfer_1..3), shared by every label; one p and one
    error type, so a label's average rank is its rank."""
    errors, n_boot, seed = _random_errors(), 200, 7
    result = correlation(table(errors), n_bootstrap=n_boot, seed=seed)

    labels = sorted(errors)
    rng = np.random.default_rng(seed)
    means = {}
    for kind, names in (("iid", ("test_iid",)), ("transfer", TRANSFER)):
        values = np.hstack([np.vstack([errors[lab][s] for lab in labels]) for s in names])
        draws, offset = [], 0
        for s in names:
            n = errors[labels[0]][s].size
            draws.append(rng.choice(np.arange(offset, offset + n), size=(n_boot, n)))
            offset += n
        columns = np.concatenate(draws, axis=1)                 # (B, n_columns)
        means[kind] = values[:, columns].mean(axis=2)           # (n_labels, B)
    taus = [stats.kendalltau(stats.rankdata(means["iid"][:, b]), stats.rankdata(means["transfer"][:, b]))[0]
            for b in range(n_boot)]
    low, high = np.percentile(taus, [2.5, 97.5])
    assert result["low"] == pytest.approx(low, abs=1e-12)
    assert result["high"] == pytest.approx(high, abs=1e-12)
    assert result["n_bootstrap"] == n_boot and result["n_labels"] == len(labels)
    point = stats.kendalltau(
        stats.rankdata([np.mean(errors[lab]["test_iid"]) for lab in labels]),
        stats.rankdata([np.mean(np.concatenate([errors[lab][s] for s in TRANSFER])) for lab in labels]))[0]
    assert result["tau"] == pytest.approx(point)
    assert low < high      # a real spread, not a degenerate case


def test_the_bootstrap_is_seeded():
    df = table(_random_errors())
    assert correlation(df, n_bootstrap=100, seed=5) == correlation(df, n_bootstrap=100, seed=5)


def test_all_labels_tied_give_nan_tau_and_interval():
    """Every label with identical errors: all ranks tie, Kendall tau-b is
    undefined (0/0), and rank_correlation reports NaN for the point estimate
    and for both ends of the interval (the comment beside the percentile
    line: tau is NaN where every label ties)."""
    same = {s: np.arange(1.0, 6.0) for s in ("test_iid",) + TRANSFER}
    df = table({"A": same, "B": same, "C": same})
    ranks = average_ranks(df, error_types=("angle",))
    assert (ranks["iid_rank"] == 2.0).all() and (ranks["transfer_rank"] == 2.0).all()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")    # scipy may warn about constant input; numpy's all-NaN percentile must not
        result = correlation(df, n_bootstrap=50)
    assert np.isnan(result["tau"]) and np.isnan(result["low"]) and np.isnan(result["high"])
    assert not [w for w in caught if "All-NaN" in str(w.message)]


def test_diverged_labels_tie_with_the_average_rank():
    finite = {s: np.full(4, 1.0) for s in ("test_iid",) + TRANSFER}
    diverged = {s: np.full(4, np.inf) for s in ("test_iid",) + TRANSFER}
    partly = dict(finite, test_iid=np.array([1.0, np.inf, 1.0, 1.0]))   # one diverged rollout: mean inf
    ranks = average_ranks(table({"A": finite, "B": diverged, "C": partly}), error_types=("angle",))
    assert ranks.loc["A", "iid_rank"] == 1.0
    assert ranks.loc["B", "iid_rank"] == ranks.loc["C", "iid_rank"] == 2.5
    assert ranks.loc["A", "transfer_rank"] == 1.5 == ranks.loc["C", "transfer_rank"]
    assert ranks.loc["B", "transfer_rank"] == 3.0


def test_the_rank_table_lists_by_iid_rank_and_breaks_its_ties_by_transfer_rank():
    """Labels in Figure 5's order: iid rank, then (for a tie) transfer rank,
    whatever order the table's rows came in."""
    def errors(iid, transfer):
        return {"test_iid": np.full(3, iid), **{s: np.full(3, transfer) for s in TRANSFER}}

    df = table({"Z": errors(1.0, 3.0), "A": errors(1.0, 5.0), "M": errors(2.0, 1.0), "B": errors(1.0, 4.0)})
    ranks = average_ranks(df, error_types=("angle",))
    assert ranks.index.tolist() == ["Z", "B", "A", "M"]
    assert ranks["iid_rank"].tolist() == [2.0, 2.0, 2.0, 4.0]
    assert ranks["transfer_rank"].tolist() == [2.0, 3.0, 4.0, 1.0]


def test_ranks_average_over_p_and_a_label_only_over_the_groups_it_has():
    at1 = table({"A": {"test_iid": [1.0], "test_transfer_1": [1.0]},
                 "B": {"test_iid": [2.0], "test_transfer_1": [2.0]}}, p=1)
    at10 = table({"A": {"test_iid": [3.0], "test_transfer_1": [3.0]},
                  "B": {"test_iid": [2.0], "test_transfer_1": [2.0]},
                  "C": {"test_iid": [9.0], "test_transfer_1": [0.0]}}, p=10)
    ranks = average_ranks(pd.concat([at1, at10], ignore_index=True), error_types=("angle",))
    assert ranks.loc["A", "iid_rank"] == 1.5 and ranks.loc["B", "iid_rank"] == 1.5
    assert ranks.loc["C", "iid_rank"] == 3.0 and ranks.loc["C", "n_groups"] == 1
    assert ranks.loc["C", "transfer_rank"] == 1.0


def test_a_label_lacking_rollouts_is_refused():
    errors = _random_errors(n_labels=3)
    errors["m1"]["test_iid"] = errors["m1"]["test_iid"][:-1]
    with pytest.raises(ValueError, match="iid: some models lack test rollouts"):
        correlation(table(errors), n_bootstrap=10)


def test_a_label_lacking_a_split_is_refused():
    errors = _random_errors(n_labels=3)
    del errors["m2"]["test_transfer_2"]
    with pytest.raises(ValueError, match="transfer: some models lack test rollouts") as info:
        correlation(table(errors), n_bootstrap=10)
    assert "m2" in str(info.value)


def test_fewer_than_two_labels_is_refused():
    errors = _random_errors(n_labels=1)
    with pytest.raises(ValueError, match="at least 2 method labels"):
        correlation(table(errors), n_bootstrap=10)


def test_a_gap_below_zero_excludes_zero_too():
    """interval_excludes_0 is two-sided: a transfer error clearly below iid
    (every resample) counts as excluding 0, like one clearly above."""
    from transdyn.evaluation.rankings import transfer_gap_intervals

    rows = []
    for label, (iid, transfer) in {"a": (2.0, 1.0), "b": (1.0, 2.0), "c": (1.0, 1.0)}.items():
        for split in ("test_iid", "test_transfer_1", "test_transfer_2", "test_transfer_3"):
            for r, wiggle in enumerate((0.99, 1.0, 1.01)):
                value = (iid if split == "test_iid" else transfer) * wiggle
                rows.append(dict(variant="real", dataset="Sines", block=0, method=label, label=label, p=1, h=1,
                                 averaging=False, split=split, split_kind="iid" if split == "test_iid" else "transfer",
                                 test_block=0, rollout=r, metric="mae", error_type="angle", error=value, baseline=1.0))
    gaps = transfer_gap_intervals(pd.DataFrame(rows), n_bootstrap=200, dataset="Sines").set_index("label")
    assert gaps.loc["a", "high"] < 0 and gaps.loc["a", "interval_excludes_0"]
    assert gaps.loc["b", "low"] > 0 and gaps.loc["b", "interval_excludes_0"]
    assert gaps.loc["c", "low"] <= 0 <= gaps.loc["c", "high"] and not gaps.loc["c", "interval_excludes_0"]


def test_the_paired_p_value_counts_the_observed_difference():
    """(k + 1) / (B + 1): with one random sign pattern that cannot reach the
    observed mean of 20 equal differences, k = 0 and p = 1 / 2, never 0."""
    from transdyn.evaluation.rankings import paired_difference

    out = paired_difference(np.zeros(20), np.ones(20), n_bootstrap=1, rng=np.random.default_rng(0))
    assert out["p_value"] == 0.5 and out["difference"] == 1.0


def test_the_best_pair_is_compared_at_every_p_both_have_on_the_ranked_slice_only():
    """best_pair_differences with its defaults: for iid and for transfer, the
    two best-ranked labels, at the p both have, paired by (split, rollout),
    on the real variant, the dataset asked, mae and angle only (the other
    variant, dataset, metric and error type differ, so any of them mixed in
    changes the numbers); the draws in order from one generator of seed 0."""
    from transdyn.evaluation.rankings import best_pair_differences, paired_difference

    rng = np.random.default_rng(11)
    has = {"A": (1, 10, 100), "B": (1, 10, 1000), "C": (1,)}
    splits = ("test_iid", *TRANSFER)
    errors = {(label, p, split): rng.random(4) for label, ps in has.items() for p in ps for split in splits}
    rows = []
    for (label, p, split), values in errors.items():
        for variant, dataset, metric, error_type, scale in (("real", "Sines", "mae", "angle", 1.0),
                                                             ("sim", "Sines", "mae", "angle", 3.0),
                                                             ("real", "GPs", "mae", "angle", 5.0),
                                                             ("real", "Sines", "rmse", "angle", 7.0),
                                                             ("real", "Sines", "mae", "velocity", 9.0)):
            for rollout, value in enumerate(values):
                rows.append(dict(variant=variant, dataset=dataset, block=0, method=label, label=label, p=p, h=1,
                                 averaging=False, split=split,
                                 test_block=int(split.split("_")[-1]) if "transfer" in split else 0,
                                 split_kind="iid" if split == "test_iid" else "transfer", rollout=rollout,
                                 metric=metric, error_type=error_type, error=scale * value, baseline=1.0))
    df = pd.DataFrame(rows, columns=list(COLUMNS)).sample(frac=1.0, random_state=0)   # row order plays no part
    ranks = pd.DataFrame({"iid_rank": [1.0, 2.0, 3.0], "transfer_rank": [3.0, 1.0, 2.0]}, index=["A", "B", "C"])
    got = best_pair_differences(df, ranks, dataset="Sines")
    draws = np.random.default_rng(0)
    expected = []
    for kind, best, second, ps, kind_splits in (("iid", "A", "B", (1, 10), ("test_iid",)),
                                                ("transfer", "B", "C", (1,), TRANSFER)):
        for p in ps:
            pair = [np.concatenate([errors[label, p, s] for s in sorted(kind_splits)]) for label in (best, second)]
            expected.append(dict(kind=kind, best=best, second=second, p=p,
                                 **paired_difference(pair[0], pair[1], 1000, draws)))
    pd.testing.assert_frame_equal(got, pd.DataFrame(expected))
    assert list(got.columns) == ["kind", "best", "second", "p", "difference", "low", "high", "p_value", "n_rollouts"]
    assert got["n_rollouts"].tolist() == [4, 4, 12]


def _slice_and_decoys(seed=5):
    """(the table without D, its real/Sines/mae/angle+velocity slice, the
    whole table): labels A, B, C, E-H at p 1 and 10 (C: the same error
    everywhere; B's transfer errors 1 higher), D at p 1 on the iid split only; the decoy rows (sim, GPs, rmse, torque) scaled, so that any of them
    mixed into the slice changes every number."""
    rng = np.random.default_rng(seed)
    rows = []
    cells = [(label, p) for label in "ABCEFGH" for p in (1, 10)] + [("D", 1)]
    for label, p in cells:
        for split in ("test_iid", *TRANSFER) if label != "D" else ("test_iid",):
            for error_type in ("angle", "velocity", "torque"):
                values = np.full(3, 0.5) if label == "C" else rng.random(3) + (split != "test_iid") * "AB".find(label)
                for variant, dataset, metric, scale in (("real", "Sines", "mae", 1.0), ("sim", "Sines", "mae", 3.0),
                                                        ("real", "GPs", "mae", 5.0), ("real", "Sines", "rmse", 7.0)):
                    for rollout, value in enumerate(values):
                        rows.append(dict(variant=variant, dataset=dataset, block=0, method=label, label=label, p=p,
                                         h=1, averaging=False, split=split,
                                         test_block=int(split.split("_")[-1]) if "transfer" in split else 0,
                                         split_kind="iid" if split == "test_iid" else "transfer", rollout=rollout,
                                         metric=metric, error_type=error_type, error=scale * value, baseline=1.0))
    full = pd.DataFrame(rows, columns=list(COLUMNS)).sample(frac=1.0, random_state=1)   # no row order to lean on
    ranked = full[(full["variant"] == "real") & (full["dataset"] == "Sines") & (full["metric"] == "mae")
                  & full["error_type"].isin(["angle", "velocity"]) & (full["label"] != "D")]
    return full[full["label"] != "D"], ranked, full


def test_ranks_and_tau_read_their_slice_only_with_their_defaults():
    """average_ranks and rank_correlation of the whole table (dataset named)
    are those of their slice: the real variant, mae, angle and velocity; the
    defaults are 1000 resamples of seed 0, and a rerun repeats the numbers."""
    whole, ranked, _ = _slice_and_decoys()
    ranks = average_ranks(whole, dataset="Sines")
    pd.testing.assert_frame_equal(ranks, average_ranks(ranked))
    assert ranks.index.name == "label" and list(ranks.columns[:2]) == ["iid_rank", "transfer_rank"]
    tau = rank_correlation(whole, dataset="Sines")
    assert tau == rank_correlation(ranked, n_bootstrap=1000, seed=0) == rank_correlation(ranked)
    assert tau["n_labels"] == 7 and tau["n_bootstrap"] == 1000 and isinstance(tau["p_value"], float)
    assert rank_correlation(ranked, seed=1) != tau   # the seed shows in the interval
    # the interval: the 2.5 and 97.5 percentiles of tau over resamples drawn iid first, then transfer
    from transdyn.evaluation.rankings import average_rank_matrix, kind_matrix, resampled_columns

    rng, resampled = np.random.default_rng(0), {}
    for kind in ("iid", "transfer"):
        cells, values, blocks = kind_matrix(ranked, kind)
        means = values[:, resampled_columns(blocks, 1000, rng)].mean(axis=2)
        groups = list(zip(cells.get_level_values("p"), cells.get_level_values("error_type")))
        resampled[kind] = average_rank_matrix(cells.get_level_values("label"), groups, means).reindex(ranks.index)
    taus = stats.kendalltau(resampled["iid"].to_numpy().T, resampled["transfer"].to_numpy().T, axis=1).statistic
    assert (tau["low"], tau["high"]) == tuple(np.nanpercentile(taus, [2.5, 97.5]))


def test_the_transfer_gap_reads_its_slice_and_its_interval_is_the_shared_draws_percentiles():
    """transfer_gap_intervals with its defaults on the whole table: the
    real/Sines/mae/angle slice only; gap = transfer - iid mean, ratio their
    quotient; low/high the 2.5/97.5 percentiles of the gap over the shared
    draws (iid first, then transfer, from one generator of seed 0, by
    kind_matrix and resampled_columns); a constant label's interval is [0, 0],
    which excludes nothing; a cell without transfer rollouts gets NaN."""
    from transdyn.evaluation.rankings import kind_matrix, resampled_columns, transfer_gap_intervals

    _, _, full = _slice_and_decoys()
    got = transfer_gap_intervals(full, dataset="Sines")
    angle = full[(full["variant"] == "real") & (full["dataset"] == "Sines") & (full["metric"] == "mae")
                 & (full["error_type"] == "angle")]
    cells, iid, iid_blocks = kind_matrix(angle, "iid")
    transfer_cells, transfer, transfer_blocks = kind_matrix(angle, "transfer")
    transfer = pd.DataFrame(transfer, index=transfer_cells).reindex(cells).to_numpy()
    rng = np.random.default_rng(0)
    iid_draws = iid[:, resampled_columns(iid_blocks, 1000, rng)].mean(axis=2)
    gaps = transfer[:, resampled_columns(transfer_blocks, 1000, rng)].mean(axis=2) - iid_draws
    assert got["label"].tolist() == ["A", "A", "B", "B", "C", "C", "D", *"EEFFGGHH"]
    assert got["p"].tolist() == [1, 10] * 3 + [1] + [1, 10] * 4
    np.testing.assert_array_equal(got["iid_mean"], iid.mean(axis=1))
    np.testing.assert_array_equal(got["gap"], got["transfer_mean"] - got["iid_mean"])
    np.testing.assert_array_equal(got["ratio"], got["transfer_mean"] / got["iid_mean"])
    np.testing.assert_array_equal(got["low"], np.percentile(gaps, 2.5, axis=1))
    np.testing.assert_array_equal(got["high"], np.percentile(gaps, 97.5, axis=1))
    constant = got[got["label"] == "C"]
    assert (constant["low"] == 0).all() and (constant["high"] == 0).all() and not constant["interval_excludes_0"].any()
    assert got.loc[got["label"] == "B", "interval_excludes_0"].all()   # B's transfer errors are 1 higher
    assert got[got["label"] == "D"][["transfer_mean", "gap", "low", "high"]].isna().all(axis=None)
    pd.testing.assert_frame_equal(got, transfer_gap_intervals(full, dataset="Sines", n_bootstrap=1000, seed=0))


def test_ranks_and_tau_of_another_variant_metric_and_error_type_read_that_slice():
    """The slice asked for is the one ranked, point estimate and resamples alike."""
    whole, _, full = _slice_and_decoys()
    sim_torque = whole[(whole["variant"] == "sim") & (whole["error_type"] == "torque")]
    assert rank_correlation(whole, variant="sim", error_types=("torque",), dataset="Sines", n_bootstrap=200) == \
        rank_correlation(sim_torque, variant="sim", error_types=("torque",), n_bootstrap=200)
    rmse = whole[(whole["metric"] == "rmse") & (whole["error_type"] != "torque")]
    assert rank_correlation(whole, metric="rmse", dataset="Sines", n_bootstrap=200) == \
        rank_correlation(rmse, metric="rmse", n_bootstrap=200)
    with_d = average_ranks(full, dataset="Sines")   # D: iid rollouts only, counted over its iid groups
    assert with_d.loc["D", "n_groups"] == 2 and np.isnan(with_d.loc["D", "transfer_rank"])


def test_the_rank_matrix_ranks_integer_means_as_averages_under_the_label_index():
    from transdyn.evaluation.rankings import average_rank_matrix

    ranks = average_rank_matrix(["a", "b", "c"], ["g", "g", "g"], np.array([[1], [1], [2]]))
    assert ranks.index.name == "label" and ranks[0].tolist() == [1.5, 1.5, 3.0]


def test_models_lacking_rollouts_are_named_by_the_first_three_of_them():
    from transdyn.evaluation.rankings import kind_matrix

    short = {label: {"test_iid": np.arange(1.0)} for label in "BCDE"}   # four models lack rollouts 1..5
    df = table({"A": {"test_iid": np.arange(6.0)}, **short})
    with pytest.raises(ValueError, match=r"iid: some models lack test rollouts the others have, e.g. \[[^]]*\]$") as err:
        kind_matrix(df, "iid")
    assert str(err.value).count("(") == 3


def test_a_best_pair_without_a_common_p_gives_the_empty_table_with_its_columns():
    from transdyn.evaluation.rankings import best_pair_differences

    df = pd.concat([table({"A": {s: [1.0, 2.0] for s in ("test_iid", *TRANSFER)}}, p=100),
                    table({"B": {s: [2.0, 3.0] for s in ("test_iid", *TRANSFER)}}, p=1000)])
    ranks = pd.DataFrame({"iid_rank": [1.0, 2.0], "transfer_rank": [1.0, 2.0]}, index=["A", "B"])
    got = best_pair_differences(df, ranks, n_bootstrap=10)
    assert got.empty and list(got.columns) == ["kind", "best", "second", "p", "difference", "low", "high",
                                               "p_value", "n_rollouts"]
