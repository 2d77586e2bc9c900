"""Rankings: the paper's Figure 5 average ranks and the Kendall tau between
the iid and transfer orderings, with a bootstrap interval over test rollouts.

Both read the long error table (transdyn.evaluation.tables.error_table).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from transdyn.evaluation.inference import sampled_sign_flip
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.evaluation.tables import select


def kind_matrix(df: pd.DataFrame, kind: str, value: str = "error") -> tuple[pd.MultiIndex, np.ndarray, list[np.ndarray]]:
    """Errors (or another column, e.g. "baseline") of one split kind as a
    matrix, for exact and bootstrapped means.

    Returns cells: MultiIndex (label, p, error_type) of the rows; values
    (n_cells, n_columns), the columns being the kind's test rollouts, split by
    split (transfer: the three splits' rollouts side by side, so a row mean
    pools them); blocks: the column positions of each split, for resampling
    within a split.
    """
    part = df[df["split_kind"] == kind]
    wide = part.pivot_table(index=["label", "p", "error_type"], columns=["split", "rollout"],
                            values=value, aggfunc="first").sort_index(axis=1)
    if wide.isna().to_numpy().any():
        # A model evaluated on fewer rollouts than the others would be
        # compared on different test data.
        missing = wide.index[wide.isna().any(axis=1)].tolist()
        raise ValueError(f"{kind}: some models lack test rollouts the others have, e.g. {missing[:3]}")
    splits = wide.columns.get_level_values("split")
    blocks = [np.flatnonzero(splits == s) for s in pd.unique(splits)]
    return wide.index, wide.to_numpy(dtype=np.float64), blocks


def average_rank_matrix(labels, groups, means: np.ndarray) -> pd.DataFrame:
    """Rank labels within each group, then average per label.

    labels, groups (n_cells,): each cell's label and group (e.g. (p,
    error_type)); means (n_cells, B), B resamples. Returns (n_labels, B)
    average ranks, index label. A label is averaged over the groups it
    appears in only.
    """
    groups = pd.Index(groups)
    ranks = np.empty_like(means, dtype=np.float64)
    for group in groups.unique():
        rows = np.flatnonzero(groups == group)
        # "average" gives tied labels the mean of the ranks they span; inf
        # (diverged) sorts last like any large error.
        ranks[rows] = stats.rankdata(means[rows], axis=0, method="average")
    return pd.DataFrame(ranks, index=pd.Index(labels, name="label")).groupby(level=0).mean()


def _average_ranks(cells: pd.MultiIndex, means: np.ndarray) -> pd.DataFrame:
    """average_rank_matrix over the (p, error_type) groups of cells (label, p, error_type)."""
    groups = pd.MultiIndex.from_arrays([cells.get_level_values("p"), cells.get_level_values("error_type")])
    return average_rank_matrix(cells.get_level_values("label"), groups, means)


def average_ranks(df: pd.DataFrame, variant="real", error_types=("angle", "velocity"),
                  dataset=None, metric=DEFAULT_METRIC) -> pd.DataFrame:
    """The paper's Figure 5 ranks: per label, iid_rank and transfer_rank.

    Labels are ranked by mean error (rank 1 = best, ties averaged) within
    each (p, error_type, split_kind) group, then the ranks are averaged over
    p and error types. Choice (what Figure 5 needs): a label is averaged only
    over the groups where it exists, and is ranked only against the labels
    present at that p, so system identification (no p = 1000) gets the mean
    of its ranks at p <= 100. Index label; columns iid_rank, transfer_rank,
    n_groups (groups averaged), sorted by iid_rank. metric: the registered
    metric ranked by (default eq. (2); the config's report.rank_metric).
    """
    df = select(df, variant, dataset, error_types, metric)
    out = {}
    for kind in ("iid", "transfer"):
        cells, values, _ = kind_matrix(df, kind)
        out[f"{kind}_rank"] = _average_ranks(cells, values.mean(axis=1, keepdims=True))[0]
        if kind == "iid":
            out["n_groups"] = pd.Series(cells.get_level_values("label")).value_counts()
    ranks = pd.DataFrame(out)[["iid_rank", "transfer_rank", "n_groups"]]
    ranks.index.name = "label"
    return ranks.sort_values(["iid_rank", "transfer_rank"])


def rank_correlation(df: pd.DataFrame, n_bootstrap: int = 1000, seed: int = 0, variant="real",
                     error_types=("angle", "velocity"), dataset=None, metric=DEFAULT_METRIC) -> dict:
    """Kendall tau between the iid and transfer average-rank orderings.

    Point estimate: scipy.stats.kendalltau (tau-b, ties allowed) of
    average_ranks' two columns. Interval: percentile bootstrap (2.5, 97.5):
    each resample draws the test rollouts of every split with replacement,
    the same draw for every model (they are scored on the same rollouts), and
    recomputes the means, ranks and tau. Seeded by `seed`.
    Returns tau, p_value, low, high, n_bootstrap, n_labels.
    """
    df = select(df, variant, dataset, error_types, metric)
    rng = np.random.default_rng(seed)
    point = average_ranks(df, variant=None, error_types=None, metric=None)
    if len(point) < 2:
        raise ValueError(f"rank correlation needs at least 2 method labels, got {list(point.index)}")
    tau, p_value = stats.kendalltau(point["iid_rank"], point["transfer_rank"])
    resampled = {}
    for kind in ("iid", "transfer"):
        cells, values, blocks = kind_matrix(df, kind)
        means = values[:, resampled_columns(blocks, n_bootstrap, rng)].mean(axis=2)                         # (n_cells, B)
        resampled[kind] = _average_ranks(cells, means).reindex(point.index)
    # scipy's per-row tau, as the point estimate's (so that a zero-spread interval holds it to the last bit)
    taus = stats.kendalltau(resampled["iid"].to_numpy().T, resampled["transfer"].to_numpy().T, axis=1).statistic
    # tau is undefined (NaN) for a resample where every label ties.
    low, high = np.nanpercentile(taus, [2.5, 97.5]) if np.isfinite(taus).any() else (np.nan, np.nan)
    return dict(tau=float(tau), p_value=float(p_value), low=float(low), high=float(high),
                n_bootstrap=int(n_bootstrap), n_labels=int(len(point)))



# ---- intervals for "better" and "higher" ---------------------------------------------------

def resampled_columns(blocks, n_bootstrap: int, rng) -> np.ndarray:
    """(n_bootstrap, n_columns) column draws: each split's rollouts with replacement."""
    # By hand: scipy.stats.bootstrap resamples a sample whole, not split by
    # split, and cannot share one set of draws across the many cells that use it.
    return np.concatenate([rng.choice(block, size=(n_bootstrap, block.size)) for block in blocks], axis=1)


def transfer_gap_intervals(df: pd.DataFrame, n_bootstrap: int = 1000, seed: int = 0, variant="real",
                           dataset=None, metric=DEFAULT_METRIC, error_type: str = "angle") -> pd.DataFrame:
    """Per (label, p): the transfer gap, mean transfer minus mean iid error,
    with a 95 % percentile bootstrap interval: the iid and the transfer test
    rollouts are drawn with replacement (within each split), the same draw
    for every model. Columns label, p, iid_mean, transfer_mean, gap, low,
    high, ratio (transfer / iid), interval_excludes_0."""
    df = select(df, variant, dataset, (error_type,), metric)
    rng = np.random.default_rng(seed)
    cells, iid, iid_blocks = kind_matrix(df, "iid")
    transfer_cells, transfer, transfer_blocks = kind_matrix(df, "transfer")
    transfer = pd.DataFrame(transfer, index=transfer_cells).reindex(cells).to_numpy()
    iid_draws = iid[:, resampled_columns(iid_blocks, n_bootstrap, rng)].mean(axis=2)
    transfer_draws = transfer[:, resampled_columns(transfer_blocks, n_bootstrap, rng)].mean(axis=2)
    low, high = np.percentile(transfer_draws - iid_draws, [2.5, 97.5], axis=1)
    out = pd.DataFrame({"label": cells.get_level_values("label"), "p": cells.get_level_values("p"),
                        "iid_mean": iid.mean(axis=1), "transfer_mean": transfer.mean(axis=1)})
    out["gap"] = out["transfer_mean"] - out["iid_mean"]
    out["low"], out["high"] = low, high
    out["ratio"] = out["transfer_mean"] / out["iid_mean"]
    out["interval_excludes_0"] = (out["low"] > 0) | (out["high"] < 0)
    return out


def paired_difference(first: np.ndarray, second: np.ndarray, n_bootstrap: int, rng) -> dict:
    """Mean of second - first over paired rollouts, its 95 % paired percentile
    bootstrap interval, and the two-sided sign-flip permutation p-value of
    "no difference" ((k + 1) / (B + 1), inference.sampled_sign_flip), drawn
    from rng in that order."""
    diff = np.asarray(second, float) - np.asarray(first, float)
    # By hand: scipy.stats.bootstrap(method="percentile") draws these resamples and agrees to 1e-12
    # (tests/test_intervals.py), but refuses one rollout, and gives inf where a diverged rollout gives NaN here.
    draws = diff[rng.integers(0, diff.size, size=(n_bootstrap, diff.size))].mean(axis=1)
    low, high = np.percentile(draws, [2.5, 97.5])
    return dict(difference=float(diff.mean()), low=float(low), high=float(high),
                p_value=float(sampled_sign_flip(diff, n_bootstrap, rng)), n_rollouts=int(diff.size))


def best_pair_differences(df: pd.DataFrame, ranks: pd.DataFrame, n_bootstrap: int = 1000, seed: int = 0,
                          variant="real", dataset=None, metric=DEFAULT_METRIC, error_type: str = "angle"
                          ) -> pd.DataFrame:
    """Is the best label really better than the runner-up? For iid and for
    transfer, the two labels with the best average rank (ranks:
    average_ranks()), compared at every p where both exist: the paired
    difference of their per-rollout errors (runner-up minus best, > 0 when
    the best is better), with paired_difference's interval and p-value."""
    df = select(df, variant, dataset, (error_type,), metric)
    rng = np.random.default_rng(seed)
    rows = []
    for kind in ("iid", "transfer"):
        best, second = ranks.sort_values(f"{kind}_rank").index[:2]
        part = df[df["split_kind"] == kind]
        for p in sorted(set(part.loc[part["label"] == best, "p"]) & set(part.loc[part["label"] == second, "p"])):
            cell = part[part["p"] == p].pivot_table(index=["split", "rollout"], columns="label", values="error")
            rows.append(dict(kind=kind, best=best, second=second, p=int(p),
                             **paired_difference(cell[best].to_numpy(), cell[second].to_numpy(), n_bootstrap, rng)))
    return pd.DataFrame(rows, columns=["kind", "best", "second", "p", "difference", "low", "high", "p_value",
                                       "n_rollouts"])
