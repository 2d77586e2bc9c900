"""Stage 7: tables, the paper's Figures 4 and 5, rank correlation, findings
(the paper's statements tested on this run), HTML report.

Everything here reads only errors files (transdyn.evaluation.evaluate.save_errors),
gathered into one long table by `error_table`: one row per (model, split,
test rollout, error type); `model_table` keeps one row per model (how its
training ended). Split kinds: "iid" is test_iid, "transfer" pools
the rollouts of test_transfer_1..3 (the paper's "transfer test set").
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on CI or a cluster node
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy import stats  # noqa: E402

from transdyn.evaluation.evaluate import ERROR_TYPES, check_test_split, git_commit, load_errors  # noqa: E402
from transdyn.data.recordings import write_atomically  # noqa: E402

COLUMNS = ("variant", "dataset", "method", "label", "p", "h", "averaging", "split", "split_kind",
           "rollout", "error_type", "error", "baseline")
_MODEL_KEYS = ("variant", "dataset", "method", "p", "h", "averaging")
KIND_COLORS = {"iid": "tab:blue", "transfer": "tab:orange"}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EMULATOR_WARNING = "These data come from the lab emulator, not from the real robot"


# ---- labels and the long table --------------------------------------------------

def method_label(method: str, history: int, averaging: bool) -> str:
    """The paper's name of a method setting, e.g. "avg-nn-his10", "linear-his1".

    System identification methods ("sysid-*") only take h = 1, so they carry
    no history suffix (the paper's Figure 4 names them plainly).
    """
    label = f"avg-{method}" if averaging else method
    if method.startswith("sysid-"):
        return label
    return f"{label}-his{int(history)}"


def split_kind(split: str) -> str:
    """"iid" for test_iid, "transfer" for test_transfer_k."""
    check_test_split(split)
    return "iid" if split == "test_iid" else "transfer"


def _check_model_keys(path, meta: dict) -> None:
    for key in _MODEL_KEYS:
        if key not in meta:
            raise KeyError(f"{path}: metadata lacks {key!r} (need {', '.join(_MODEL_KEYS)})")


def _data_of(meta: dict) -> str:
    """Which data an errors file was evaluated on (its results tree's label)."""
    return str(meta.get("data_label") or meta.get("data_source") or "unknown")


def _loaded(paths):
    """(path, errors, metadata) of each errors file, its model keys checked.

    Files evaluated on different data (the emulator's, the real release...)
    are refused: a table or ranking over both would compare nothing."""
    first = None
    for path in paths:
        errors, meta = load_errors(path)
        _check_model_keys(path, meta)
        if first is None:
            first = (path, _data_of(meta))
        elif _data_of(meta) != first[1]:
            raise ValueError(f"{path} was evaluated on data {_data_of(meta)!r}, {first[0]} on {first[1]!r}: "
                             f"results of different data are never combined")
        yield path, errors, meta


def _file_table(errors: dict, meta: dict) -> pd.DataFrame:
    """The long-format rows of one errors file."""
    fixed = {key: meta[key] for key in _MODEL_KEYS}
    fixed["label"] = method_label(meta["method"], meta["h"], meta["averaging"])
    frames = []
    for split in sorted(errors):
        for error_type in ERROR_TYPES:
            error = errors[split][error_type]
            frames.append(pd.DataFrame(dict(
                fixed, split=split, split_kind=split_kind(split), rollout=np.arange(error.size),
                error_type=error_type, error=error, baseline=errors[split][f"baseline_{error_type}"])))
    return pd.concat(frames, ignore_index=True)


def error_table(paths) -> pd.DataFrame:
    """Long table of per-rollout errors from errors files, columns COLUMNS.

    error: eq. (2) of the model (inf where it diverged); baseline: the
    no-change prediction's error on the same windows. Two files for the same
    (variant, dataset, label, p) are refused: they would be averaged together.
    """
    return _error_table(_loaded(paths))


def _error_table(loaded) -> pd.DataFrame:
    frames, seen = [], {}
    for path, errors, meta in loaded:
        frame = _file_table(errors, meta)
        key = tuple(frame.loc[0, ["variant", "dataset", "label", "p"]])
        if key in seen:
            raise ValueError(f"{path} and {seen[key]} both hold (variant, dataset, label, p) = {key}")
        seen[key] = path
        frames.append(frame)
    if not frames:
        raise ValueError("error_table: no errors files given")
    df = pd.concat(frames, ignore_index=True)[list(COLUMNS)]
    return df.astype(dict(p="int64", h="int64", averaging="bool", rollout="int64",
                          error="float64", baseline="float64"))


def _select(df: pd.DataFrame, variant=None, dataset=None, error_types=None) -> pd.DataFrame:
    """Rows of one variant / dataset / some error types; dataset None means
    "the only one": mixing Sines and GPs in one ranking would be meaningless."""
    if variant is not None:
        df = df[df["variant"] == variant]
    if error_types is not None:
        df = df[df["error_type"].isin(error_types)]
    if dataset is not None:
        df = df[df["dataset"] == dataset]
    elif df["dataset"].nunique() > 1:
        raise ValueError(f"several datasets {sorted(df['dataset'].unique())}: pass dataset=")
    if df.empty:
        raise ValueError(f"no rows for variant={variant!r}, dataset={dataset!r}, error_types={error_types}")
    return df


# ---- summaries -------------------------------------------------------------------

_SUMMARY_KEYS = ["variant", "dataset", "label", "p", "split_kind", "error_type"]


def summary_table(df: pd.DataFrame) -> pd.DataFrame:
    """Mean and median per-rollout error per (variant, dataset, label, p,
    split_kind, error_type); transfer pools the three transfer splits' rollouts.
    Columns: the keys, mean, median, baseline_mean, n_rollouts."""
    grouped = df.groupby(_SUMMARY_KEYS, sort=True)
    return grouped.agg(mean=("error", "mean"), median=("error", "median"),
                       baseline_mean=("baseline", "mean"), n_rollouts=("error", "size")).reset_index()


def transfer_gap(df: pd.DataFrame) -> pd.DataFrame:
    """Per (variant, dataset, label, p, error_type): iid_mean, transfer_mean,
    gap = transfer_mean - iid_mean (physical units) and ratio = transfer / iid."""
    summary = summary_table(df)
    keys = [k for k in _SUMMARY_KEYS if k != "split_kind"]
    wide = summary.pivot_table(index=keys, columns="split_kind", values="mean", aggfunc="first")
    out = pd.DataFrame({"iid_mean": wide.get("iid"), "transfer_mean": wide.get("transfer")})
    out["gap"] = out["transfer_mean"] - out["iid_mean"]
    out["ratio"] = out["transfer_mean"] / out["iid_mean"]
    return out.reset_index()


# ---- ranks -----------------------------------------------------------------------

def _kind_matrix(df: pd.DataFrame, kind: str) -> tuple[pd.MultiIndex, np.ndarray, list[np.ndarray]]:
    """Errors of one split kind as a matrix, for exact and bootstrapped means.

    Returns cells: MultiIndex (label, p, error_type) of the rows; values
    (n_cells, n_columns), the columns being the kind's test rollouts, split by
    split (transfer: the three splits' rollouts side by side, so a row mean
    pools them); blocks: the column positions of each split, for resampling
    within a split.
    """
    part = df[df["split_kind"] == kind]
    wide = part.pivot_table(index=["label", "p", "error_type"], columns=["split", "rollout"],
                            values="error", aggfunc="first").sort_index(axis=1)
    if wide.isna().to_numpy().any():
        # A model evaluated on fewer rollouts than the others would be
        # compared on different test data.
        missing = wide.index[wide.isna().any(axis=1)].tolist()
        raise ValueError(f"{kind}: some models lack test rollouts the others have, e.g. {missing[:3]}")
    splits = wide.columns.get_level_values("split")
    blocks = [np.flatnonzero(splits == s) for s in pd.unique(splits)]
    return wide.index, wide.to_numpy(dtype=np.float64), blocks


def _average_ranks(cells: pd.MultiIndex, means: np.ndarray) -> pd.DataFrame:
    """Rank labels within each (p, error_type) group, then average per label.

    cells (n_cells,) (label, p, error_type); means (n_cells, B), B resamples.
    Returns (n_labels, B) average ranks, index label. A label is averaged
    over the groups it appears in only.
    """
    labels = cells.get_level_values("label")
    groups = pd.MultiIndex.from_arrays([cells.get_level_values("p"), cells.get_level_values("error_type")])
    ranks = np.empty_like(means)
    for group in groups.unique():
        rows = np.flatnonzero(groups == group)
        # "average" gives tied labels the mean of the ranks they span; inf
        # (diverged) sorts last like any large error.
        ranks[rows] = stats.rankdata(means[rows], axis=0, method="average")
    return pd.DataFrame(ranks, index=labels).groupby(level=0).mean()


def average_ranks(df: pd.DataFrame, variant="real", error_types=("angle", "velocity"),
                  dataset=None) -> pd.DataFrame:
    """The paper's Figure 5 ranks: per label, iid_rank and transfer_rank.

    Labels are ranked by mean error (rank 1 = best, ties averaged) within
    each (p, error_type, split_kind) group, then the ranks are averaged over
    p and error types. Choice (what Figure 5 needs): a label is averaged only
    over the groups where it exists, and is ranked only against the labels
    present at that p, so system identification (no p = 1000) gets the mean
    of its ranks at p <= 100. Index label; columns iid_rank, transfer_rank,
    n_groups (groups averaged), sorted by iid_rank.
    """
    df = _select(df, variant, dataset, error_types)
    out = {}
    for kind in ("iid", "transfer"):
        cells, values, _ = _kind_matrix(df, kind)
        out[f"{kind}_rank"] = _average_ranks(cells, values.mean(axis=1, keepdims=True))[0]
        if kind == "iid":
            out["n_groups"] = pd.Series(cells.get_level_values("label")).value_counts()
    ranks = pd.DataFrame(out)[["iid_rank", "transfer_rank", "n_groups"]]
    ranks.index.name = "label"
    return ranks.sort_values(["iid_rank", "transfer_rank"])


def rank_correlation(df: pd.DataFrame, n_bootstrap: int = 1000, seed: int = 0, variant="real",
                     error_types=("angle", "velocity"), dataset=None) -> dict:
    """Kendall tau between the iid and transfer average-rank orderings.

    Point estimate: scipy.stats.kendalltau (tau-b, ties allowed) of
    average_ranks' two columns. Interval: percentile bootstrap (2.5, 97.5):
    each resample draws the test rollouts of every split with replacement,
    the same draw for every model (they are scored on the same rollouts), and
    recomputes the means, ranks and tau. Seeded by `seed`.
    Returns tau, p_value, low, high, n_bootstrap, n_labels.
    """
    df = _select(df, variant, dataset, error_types)
    rng = np.random.default_rng(seed)
    point = average_ranks(df, variant=None, error_types=None)
    if len(point) < 2:
        raise ValueError(f"rank correlation needs at least 2 method labels, got {list(point.index)}")
    tau, p_value = stats.kendalltau(point["iid_rank"], point["transfer_rank"])
    resampled = {}
    for kind in ("iid", "transfer"):
        cells, values, blocks = _kind_matrix(df, kind)
        columns = np.concatenate([rng.choice(block, size=(n_bootstrap, block.size)) for block in blocks], axis=1)
        means = values[:, columns].mean(axis=2)                         # (n_cells, B)
        resampled[kind] = _average_ranks(cells, means).reindex(point.index)
    taus = np.array([stats.kendalltau(resampled["iid"][b], resampled["transfer"][b])[0]
                     for b in range(n_bootstrap)])
    # tau is undefined (NaN) for a resample where every label ties.
    low, high = np.nanpercentile(taus, [2.5, 97.5]) if np.isfinite(taus).any() else (np.nan, np.nan)
    return dict(tau=float(tau), p_value=float(p_value), low=float(low), high=float(high),
                n_bootstrap=int(n_bootstrap), n_labels=int(len(point)))


# ---- models and their convergence ----------------------------------------------------

MODEL_COLUMNS = ("variant", "dataset", "method", "label", "p", "h", "averaging", "converged", "tail_improvement",
                 "criterion", "validation_score", "fit_seconds")


def _model_row(meta: dict) -> dict:
    """One errors file's model: its grid cell and how its training ended."""
    # Files written before convergence was recorded: unknown, never assumed converged.
    convergence = meta.get("convergence") or {}
    return dict({key: meta[key] for key in _MODEL_KEYS},
                label=method_label(meta["method"], meta["h"], meta["averaging"]),
                converged=convergence.get("converged"), tail_improvement=convergence.get("tail_improvement"),
                criterion=convergence.get("criterion"), validation_score=meta.get("validation_score"),
                fit_seconds=meta.get("fit_seconds"))


def model_table(paths) -> pd.DataFrame:
    """One row per errors file, columns MODEL_COLUMNS. converged is True,
    False (the validation score was still improving when the budget ran out)
    or None (not reported); tail_improvement: the relative improvement of the
    validation loss over the last half of the budget (None if not reported)."""
    return _model_table(_loaded(paths))


def _model_table(loaded) -> pd.DataFrame:
    frame = pd.DataFrame([_model_row(meta) for _, _, meta in loaded], columns=list(MODEL_COLUMNS))
    frame["converged"] = frame["converged"].astype(object).where(frame["converged"].notna(), None)
    return frame


def error_and_model_tables(paths) -> tuple[pd.DataFrame, pd.DataFrame]:
    """error_table and model_table of the same files, each file read once."""
    loaded = list(_loaded(paths))
    return _error_table(loaded), _model_table(loaded)


def _is_known(value) -> bool:
    return value is not None and not pd.isna(value)


def _is_false(value) -> bool:
    """converged == False, for Python and numpy booleans; None is unknown."""
    return _is_known(value) and not bool(value)


def convergence_table(models: pd.DataFrame) -> pd.DataFrame:
    """Per method: models, converged, not_converged, unknown, max_tail_improvement."""
    flags = models["converged"]
    frame = models.assign(is_true=flags.map(lambda v: _is_known(v) and bool(v)), is_false=flags.map(_is_false),
                          tail=pd.to_numeric(models["tail_improvement"], errors="coerce"))
    out = frame.groupby("method").agg(models=("label", "size"), converged=("is_true", "sum"),
                                      not_converged=("is_false", "sum"), max_tail_improvement=("tail", "max"))
    out.insert(3, "unknown", out["models"] - out["converged"] - out["not_converged"])
    return out.reset_index()


def unconverged_models(models: pd.DataFrame) -> pd.DataFrame:
    """The models whose training ended unconverged (converged == False), one
    row per grid cell, the largest tail_improvement (how much the validation
    loss still fell over the last half of the budget) first."""
    keep = models[models["converged"].map(_is_false)]
    columns = ["variant", "dataset", "method", "p", "h", "averaging", "tail_improvement", "criterion"]
    return keep.sort_values("tail_improvement", ascending=False)[columns].reset_index(drop=True)


def _unconverged(models, pairs) -> dict[str, str]:
    """{label: "k of n models"} for the (variant, label) pairs with
    unconverged models (converged == False); models None: none known."""
    if models is None or models.empty:
        return {}
    wanted = set(pairs)
    keep = [(v, lab) in wanted for v, lab in zip(models["variant"], models["label"])]
    out = {}
    for label, group in models[keep].groupby("label"):
        n_false = int(group["converged"].map(_is_false).sum())
        if n_false:
            out[label] = f"{n_false} of {len(group)} models"
    return out


# ---- findings: the paper's statements, tested on this run -------------------------------
# Each threshold is read off the statement's wording and fixed a priori; none
# is tuned to make this run's results agree with the paper.

#: (a) "near-perfect": under 1 % of the no-change baseline's error, i.e. 99 %
#: of what there is to predict is predicted.
SYSID_SIM_MAX = 0.01
#: (a) "poor on real": at least an order of magnitude worse than on sim.
SYSID_REAL_FACTOR = 10.0
#: (b) a trend, not a law: one series in ten may break it (e.g. an exact fit
#: whose error is round-off at every horizon).
GROWTH_MIN_FRACTION = 0.9
#: (e) "for every method": every (label, p) cell, no exception.
TRANSFER_MIN_FRACTION = 1.0
#: (e) a bootstrap bound at 1 within float round-off is a perfect agreement.
_TAU_ONE = 1.0 - 1e-9

HOLDS, FAILS, UNCONVERGED, UNTESTABLE = "holds", "does not hold", "not converged at this budget", "not testable"
FINDING_COLUMNS = ("id", "statement", "statistic", "value", "verdict", "note")
LINEAR_HIS10 = ("linear-his10", "linear-sgd-his10")

STATEMENTS = {
    "a": ("System identification is near-perfect on simulated data and poor on real data",
          "for the system-identification label with the best real average iid rank: mean iid angle error / "
          f"baseline's, averaged over p, on sim (holds: < {SYSID_SIM_MAX:g}) and real (holds: > "
          f"{SYSID_REAL_FACTOR:g} x sim); its real average iid rank (holds: worse half, > (n_labels + 1) / 2)"),
    "b": ("Errors grow with the horizon",
          "fraction of (variant, label, split kind) series of mean angle errors whose error at the largest p "
          f"exceeds the one at the smallest p (holds: >= {GROWTH_MIN_FRACTION:g}); fraction non-decreasing in p"),
    "c": ("Neural networks are best on iid data",
          "the label with the best average iid rank on real (angle and velocity, Figure 5); holds if nn-his* "
          "or avg-nn-his*"),
    "d": ("linear-his10 is best on transfer data",
          "the label with the best average transfer rank on real (angle and velocity, Figure 5); holds if "
          "linear-his10 or linear-sgd-his10"),
    "e": ("Transfer error exceeds iid error for every method, and the iid and transfer orderings differ",
          "fraction of (label, p) cells on real with transfer mean angle error > iid (holds: >= "
          f"{TRANSFER_MIN_FRACTION:g}); Kendall tau of the average-rank orderings with its 95 % bootstrap "
          "interval (holds: upper bound < 1)"),
}


def _finding(key: str, value: str, verdict: str, note: str = "") -> dict:
    return dict(zip(FINDING_COLUMNS, (key, *STATEMENTS[key], value, verdict, note)))


def _verdict(holds: bool, blamed: dict) -> str:
    """A failed statement whose blamed labels did not finish training is not
    refuted, only untested at this budget."""
    return HOLDS if holds else (UNCONVERGED if blamed else FAILS)


def _blame_note(blamed: dict) -> str:
    return "; ".join(f"{label}: {what} not converged" for label, what in sorted(blamed.items()))


def _normalized_iid(means: pd.DataFrame, variant: str, label: str) -> float:
    """Mean iid angle error / the baseline's, averaged over the label's horizons."""
    rows = means[(means["variant"] == variant) & (means["label"] == label) & (means["split_kind"] == "iid")]
    return float((rows["mean"] / rows["baseline_mean"]).mean())


def _finding_a(means, ranks, models) -> dict:
    sysid = [lab for lab in sorted(means["label"].unique()) if lab.startswith("sysid-")
             and {"real", "sim"} <= set(means.loc[means["label"] == lab, "variant"])]
    if ranks is None or not sysid:
        return _finding("a", "", UNTESTABLE, "needs a sysid-* label on both real and sim")
    best = min(sysid, key=lambda lab: (ranks.loc[lab, "iid_rank"], lab))
    sim, real = _normalized_iid(means, "sim", best), _normalized_iid(means, "real", best)
    rank, half = float(ranks.loc[best, "iid_rank"]), (len(ranks) + 1) / 2
    holds = sim < SYSID_SIM_MAX and real > SYSID_REAL_FACTOR * sim and rank > half
    value = (f"{best}: sim {sim:.3g}, real {real:.3g} x baseline; real average iid rank {rank:.2f} "
             f"of {len(ranks)} labels (median rank {half:g})")
    blamed = _unconverged(models, [("real", best), ("sim", best)])
    return _finding("a", value, _verdict(holds, blamed), _blame_note(blamed))


def _horizon_series(means: pd.DataFrame) -> pd.DataFrame:
    """Mean angle error per (variant, label, split_kind) x p; series with one p dropped."""
    wide = means.pivot_table(index=["variant", "label", "split_kind"], columns="p", values="mean",
                             aggfunc="first").sort_index(axis=1)
    return wide[wide.notna().sum(axis=1) >= 2]


def _finding_b(means, models) -> dict:
    wide = _horizon_series(means)
    if wide.empty:
        return _finding("b", "", UNTESTABLE, "needs at least two horizons")
    grows, monotone = [], []
    for values in wide.to_numpy():
        v = values[~np.isnan(values)]
        grows.append(bool(v[-1] > v[0]))
        monotone.append(bool(np.all(v[1:] >= v[:-1])))   # inf >= inf holds, unlike diff >= 0
    grows = np.array(grows)
    frac_grow, frac_monotone = float(grows.mean()), float(np.mean(monotone))
    offenders = [(v, lab) for (v, lab, _), ok in zip(wide.index, grows) if not ok]
    holds = frac_grow >= GROWTH_MIN_FRACTION
    blamed = {} if holds else _unconverged(models, offenders)
    # Lack of training is the verdict only if excusing every offender with
    # unconverged models would make the statement hold; converged
    # counterexamples refute it whatever the others do.
    excused = sum(lab in blamed for _, lab in offenders)
    if (grows.sum() + excused) / grows.size < GROWTH_MIN_FRACTION:
        blamed = {}
    value = (f"{frac_grow:.3f} of {len(wide)} series grow from their smallest to their largest p "
             f"(horizons {', '.join(map(str, wide.columns))}); {frac_monotone:.3f} non-decreasing")
    shown = ", ".join(f"{v}/{lab}" for v, lab in sorted(set(offenders))[:6])
    note = "; ".join(n for n in (f"not growing: {shown}" if offenders else "", _blame_note(blamed)) if n)
    return _finding("b", value, _verdict(holds, blamed), note)


def _best(ranks: pd.DataFrame, kind: str) -> tuple[str, list[str]]:
    """The best label by average `kind` rank (ties: the other rank, then the
    name) and every label tied with it on the `kind` rank."""
    other = "transfer_rank" if kind == "iid_rank" else "iid_rank"
    ordered = ranks.assign(name=ranks.index).sort_values([kind, other, "name"])
    tied = list(ordered.index[ordered[kind] == ordered[kind].iloc[0]])
    return ordered.index[0], tied


def _ranking_finding(key, ranks, models, kind, family) -> dict:
    """(c) and (d): is the best label by `kind` rank on real in `family`?"""
    if ranks is None or not family:
        return _finding(key, "", UNTESTABLE, "needs real data and a label of the named family")
    best, tied = _best(ranks, kind)
    holds = best in family
    blamed = {} if holds else _unconverged(models, [("real", lab) for lab in family])
    value = f"best: {best} (rank {ranks.loc[best, kind]:.2f} of {len(ranks)} labels)"
    winner = _unconverged(models, [("real", best)])
    notes = [f"tied with {', '.join(t for t in tied if t != best)}" if len(tied) > 1 else "",
             _blame_note(blamed), f"the winner has unconverged models ({_blame_note(winner)})" if winner else ""]
    return _finding(key, value, _verdict(holds, blamed), "; ".join(n for n in notes if n))


def _is_nn(label: str) -> bool:
    return re.fullmatch(r"(avg-)?nn-his\d+", label) is not None


def _finding_e(means, corr, models) -> dict:
    real = means[means["variant"] == "real"]
    wide = real.pivot_table(index=["label", "p"], columns="split_kind", values="mean", aggfunc="first")
    if not corr or not np.isfinite(corr.get("high", np.nan)) or not {"iid", "transfer"} <= set(wide.columns):
        return _finding("e", "", UNTESTABLE, "needs real iid and transfer errors and the rank correlation")
    wide = wide.dropna(subset=["iid", "transfer"])
    above = (wide["transfer"] > wide["iid"]).to_numpy()
    fraction = float(above.mean())
    holds = fraction >= TRANSFER_MIN_FRACTION and corr["high"] < _TAU_ONE
    offenders = sorted({lab for (lab, _), ok in zip(wide.index, above) if not ok})
    blamed = {} if holds else _unconverged(models, [("real", lab) for lab in offenders])
    if corr["high"] >= _TAU_ONE or not set(offenders) <= set(blamed):
        blamed = {}   # orderings that agree, or a converged counterexample: refuted, not untrained
    value = (f"{fraction:.3f} of {len(wide)} cells; tau {corr['tau']:.3f} "
             f"[{corr['low']:.3f}, {corr['high']:.3f}]")
    notes = [f"transfer <= iid: {', '.join(offenders[:6])}" if offenders else "", _blame_note(blamed)]
    return _finding("e", value, _verdict(holds, blamed), "; ".join(n for n in notes if n))


def _real_ranks(df: pd.DataFrame) -> pd.DataFrame | None:
    """Figure 5's average ranks on real data, None where there is none."""
    if not (df["variant"] == "real").any():
        return None
    return average_ranks(df, variant="real", error_types=("angle", "velocity"))


def findings(df: pd.DataFrame, models: pd.DataFrame | None, corr: dict | None, dataset=None) -> pd.DataFrame:
    """The paper's statements (a)-(e) tested on this run's errors of one
    dataset: columns FINDING_COLUMNS, verdict one of HOLDS, FAILS,
    UNCONVERGED, UNTESTABLE. models: model_table() (None: convergence
    unknown); corr: rank_correlation() of the same dataset, or None."""
    df = _select(df, dataset=dataset)
    means = summary_table(df[df["error_type"] == "angle"])
    if models is not None and dataset is not None:
        models = models[models["dataset"] == dataset]
    ranks = _real_ranks(df)
    labels = [] if ranks is None else list(ranks.index)
    return pd.DataFrame([
        _finding_a(means, ranks, models), _finding_b(means, models),
        _ranking_finding("c", ranks, models, "iid_rank", [lab for lab in labels if _is_nn(lab)]),
        _ranking_finding("d", ranks, models, "transfer_rank", [lab for lab in labels if lab in LINEAR_HIS10]),
        _finding_e(means, corr, models)], columns=list(FINDING_COLUMNS))


# ---- figures ---------------------------------------------------------------------

def _save_figure(fig, path) -> Path:
    """PNG written atomically, so an interrupted job leaves no half figure."""
    path = Path(path)
    try:
        write_atomically({path: lambda temp: fig.savefig(temp, format="png", dpi=110, bbox_inches="tight")})
    finally:
        plt.close(fig)
    return path


#: An error below this fraction of its row's median nonzero error is an exact
#: fit (the CAD model on its own simulated twin: round-off of the same
#: integration), not a model's accuracy. Angles are recorded at a 3.5e-5 rad
#: encoder resolution, so no honest error sits nine orders of magnitude below
#: the typical one; on a log axis such a value would stretch the range.
ZERO_RELATIVE = 1e-9
#: Log-axis margin, a factor each side of a row's drawn errors and baseline
#: medians, so that the outermost whiskers stay off the frame.
Y_MARGIN = 1.5
ZERO_LABEL = "exact zero (below axis)"
ZERO_NOTE = f"\u25bc {ZERO_LABEL}"
ZERO_GID = "exact_zero"   # lets tests and readers of the Figure find the markers


def _zero_level(row: pd.DataFrame) -> float:
    """Errors at or below this are exact zeros (ZERO_RELATIVE of the row's
    median positive finite error; inf when nothing is positive)."""
    error = row["error"].to_numpy()
    positive = error[np.isfinite(error) & (error > 0)]
    return ZERO_RELATIVE * float(np.median(positive)) if positive.size else np.inf


def _row_ylim(row: pd.DataFrame, zero_level: float) -> tuple[float, float] | None:
    """One y-range for a row of panels (real and sim compare at a glance):
    its drawn errors and baseline medians, widened by Y_MARGIN."""
    error = row["error"].to_numpy()
    drawn = error[np.isfinite(error) & (error > zero_level)]
    medians = row.groupby(["variant", "split_kind"])["baseline"].median().to_numpy()
    values = np.concatenate([drawn, medians[np.isfinite(medians) & (medians > 0)]])
    if not values.size:
        return None
    return float(values.min()) / Y_MARGIN, float(values.max()) * Y_MARGIN


def _mark_zeros(ax, positions: list[float], kind: str) -> None:
    """Downward triangles on the axis floor: a log axis has no 0 to put them at."""
    ax.plot(positions, np.full(len(positions), 0.03), "v", transform=ax.get_xaxis_transform(),
            color=KIND_COLORS[kind], markeredgecolor="black", clip_on=False, gid=ZERO_GID)


def _box_panel(ax, panel: pd.DataFrame, labels: list[str], zero_level: float) -> int:
    """iid and transfer box plots of per-rollout angle errors per label;
    exact zeros (<= zero_level) are marked, not boxed. Returns the markers drawn."""
    n_zero = 0
    for kind, shift in (("iid", -0.2), ("transfer", 0.2)):
        values, positions, zeros = [], [], []
        for i, label in enumerate(labels):
            error = panel.loc[(panel["label"] == label) & (panel["split_kind"] == kind), "error"].to_numpy()
            finite = error[np.isfinite(error)]   # diverged rollouts are flagged in the tick label
            drawn = finite[finite > zero_level]
            if drawn.size:
                values.append(drawn)
                positions.append(i + shift)
            if drawn.size < finite.size:
                zeros.append(i + shift)
        if values:
            ax.boxplot(values, positions=positions, widths=0.35, patch_artist=True, manage_ticks=False,
                       boxprops=dict(facecolor=KIND_COLORS[kind], alpha=0.6),
                       medianprops=dict(color="black"), flierprops=dict(markersize=3))
        if zeros:
            _mark_zeros(ax, zeros, kind)
            n_zero += len(zeros)
        baseline = panel.loc[panel["split_kind"] == kind, "baseline"]
        if baseline.size:  # the same windows for every label: one line per kind
            ax.axhline(baseline.median(), color=KIND_COLORS[kind], ls="--", lw=0.8)
    if panel.empty:
        ax.text(0.5, 0.5, "no models at this setting", transform=ax.transAxes, ha="center", color="gray")
    diverged = set(panel.loc[~np.isfinite(panel["error"]), "label"])
    ax.set_xlim(-0.6, len(labels) - 0.4)   # room for the outer boxes and ticks
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels([f"{lab} \u2020" if lab in diverged else lab for lab in labels], rotation=60, ha="right")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")
    return n_zero


def draw_figure4(df: pd.DataFrame, caption: str, dataset=None):
    """figure4's matplotlib Figure, not saved (tests inspect its axes)."""
    df = _select(df, dataset=dataset, error_types=("angle",))
    variants = [v for v in ("real", "sim") if v in set(df["variant"])] or sorted(df["variant"].unique())
    horizons = sorted(df["p"].unique())
    labels = sorted(df["label"].unique())
    fig, axes = plt.subplots(len(horizons), len(variants), squeeze=False, sharey="row",
                             figsize=(max(6.0, 0.45 * len(labels)) * len(variants), 3.2 * len(horizons)))
    n_zero = 0
    for r, p in enumerate(horizons):
        row = df[df["p"] == p]
        zero_level = _zero_level(row)
        ylim = _row_ylim(row, zero_level)
        for c, variant in enumerate(variants):
            ax = axes[r, c]
            n_zero += _box_panel(ax, row[row["variant"] == variant], labels, zero_level)
            if ylim is not None:
                ax.set_ylim(*ylim)
            ax.set_title(f"{variant}, p = {p}")
            if c == 0:
                ax.set_ylabel("angle error per rollout [rad]")
    handles = [Patch(color=color, alpha=0.6, label=kind) for kind, color in KIND_COLORS.items()]
    note = "dashed: no-change baseline median; \u2020: diverged on some rollouts"
    if n_zero:
        handles.append(Line2D([], [], marker="v", ls="", color="gray", markeredgecolor="black", label=ZERO_LABEL))
        note += f"; {ZERO_NOTE}"
    fig.legend(handles=handles, loc="upper right")
    fig.suptitle(f"Figure 4 - {caption}\n({note})")
    fig.tight_layout()
    return fig


def figure4(df: pd.DataFrame, path, caption: str, dataset=None) -> Path:
    """The paper's Figure 4: per-rollout angle errors (rad, log scale).

    Rows: horizons p; columns: variants (real, sim); per label an iid (blue)
    and a transfer (orange) box, the no-change baseline's median as dashed
    lines. Labels marked with a dagger diverged on some rollouts (not drawn).
    Each row's y-range spans its nonzero errors and baseline medians, the
    same for real and sim; exact zeros (ZERO_RELATIVE) are downward
    triangles on the axis floor instead of boxes.
    caption: the budget and data source, shown as the title.
    """
    return _save_figure(draw_figure4(df, caption, dataset), path)


def figure5(ranks: pd.DataFrame, path, caption: str) -> Path:
    """The paper's Figure 5: average ranks (lower is better), methods on the
    x axis ordered by iid rank (top panel) and by transfer rank (bottom);
    blue dot = iid rank, orange dot = transfer rank. ranks: average_ranks()."""
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.5 * len(ranks)), 7.5))
    for ax, order in zip(axes, ("iid_rank", "transfer_rank")):
        ordered = ranks.sort_values([order, "iid_rank" if order == "transfer_rank" else "transfer_rank"])
        x = np.arange(len(ordered))
        for kind, color in KIND_COLORS.items():
            ax.plot(x, ordered[f"{kind}_rank"], "o", color=color, label=f"{kind} rank")
        ax.set_xticks(x)
        ax.set_xticklabels(ordered.index, rotation=60, ha="right")
        ax.set_ylabel("average rank (lower is better)")
        ax.set_title(f"ordered by {order.replace('_', ' ')}")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"Figure 5 - {caption}")
    fig.tight_layout()
    return _save_figure(fig, path)


# ---- report ----------------------------------------------------------------------

def _png_data_uri(path) -> str:
    """A PNG file as a data: URI, so the report works when moved alone."""
    data = Path(path).read_bytes()
    if not data.startswith(_PNG_MAGIC):
        raise ValueError(f"{path}: not a PNG file; the report embeds PNG figures only")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _tau_text(corr: dict | None) -> str:
    if not corr:
        return "<p>Rank correlation: not computed.</p>"
    return (f"<p class='tau'>Kendall &tau; between iid and transfer average-rank orderings: "
            f"<b>{corr['tau']:.3f}</b> (95% bootstrap interval [{corr['low']:.3f}, {corr['high']:.3f}], "
            f"{corr['n_bootstrap']} resamples of the test rollouts, {corr['n_labels']} methods).</p>")


def _described(source: str) -> str:
    """The source's name with what it is, e.g. "edmond: real robot (Edmond release)"."""
    from transdyn.config import source_label

    try:
        return f"{source}: {source_label(source)}"
    except KeyError:
        return source


def _header(context: dict) -> list[str]:
    """Title, budget, data source (with the emulator box)."""
    esc = html.escape
    source = str(context.get("data_source", "unknown"))
    parts = [f"<h1>{esc(context.get('title', 'transdyn report'))}</h1>",
             f"<p><b>Budget:</b> {esc(str(context.get('budget', 'unknown')))} &nbsp; "
             f"<b>Data source:</b> {esc(_described(source))} &nbsp; "
             f"<b>Code commit:</b> {esc(str(context.get('git_commit') or git_commit()))}</p>"]
    if source == "emulator":
        parts.append(f"<div class='warning'>{EMULATOR_WARNING}.</div>")
    if context.get("provenance_note"):
        parts.append(f"<p class='note'><b>Data checksums:</b> {esc(str(context['provenance_note']))}</p>")
    return parts


_VERDICT_CLASS = {HOLDS: "holds", FAILS: "fails", UNCONVERGED: "unconverged", UNTESTABLE: "untestable"}


def _finding_cell(column: str, value) -> str:
    css = f" class='verdict {_VERDICT_CLASS.get(value, '')}'" if column == "verdict" else ""
    return f"<td{css}>{html.escape(str(value))}</td>"


def _findings_html(found: pd.DataFrame | None) -> list[str]:
    """findings() rows (any datasets) as a table, the verdict colour-coded:
    the first thing a reader sees is what this run does and does not confirm."""
    if found is None or found.empty:
        return []
    esc = html.escape
    columns = [c for c in ("dataset", *FINDING_COLUMNS) if c in found.columns]
    rows = ["<tr>" + "".join(f"<th>{esc(c)}</th>" for c in columns) + "</tr>"]
    for record in found[columns].to_dict("records"):
        rows.append("<tr>" + "".join(_finding_cell(c, v) for c, v in record.items()) + "</tr>")
    return ["<h2>Findings: the paper's statements, tested on this run</h2>",
            "<table class='findings'>", *rows, "</table>"]


def _notes(context: dict) -> list[str]:
    """Budget notes and the Kendall tau."""
    esc = html.escape
    parts = []
    notes = context.get("budget_notes") or {}
    if notes:
        parts.append("<h2>What this budget trims (compared with the paper)</h2><ul>")
        parts += [f"<li><b>{esc(str(k))}</b>: {esc(str(v))}</li>" for k, v in notes.items()]
        parts.append("</ul>")
    parts.append(_tau_text(context.get("rank_correlation")))
    return parts


def _body(tables: dict, figures: dict, context: dict) -> list[str]:
    """Figures (embedded), tables, MLflow links, timings."""
    esc = html.escape
    parts = []
    for name, path in figures.items():
        parts.append(f"<figure><img src=\"{_png_data_uri(path)}\" alt=\"{esc(name)}\">"
                     f"<figcaption>{esc(name)}</figcaption></figure>")
    for name, table in tables.items():
        parts.append(f"<h2>{esc(name)}</h2>" + table.to_html(float_format=lambda v: f"{v:.4g}", border=0))
    links = context.get("mlflow_links") or []
    note = context.get("tracking_note")
    if note:   # tracking failed or was off: one line instead of the links
        parts.append(f"<h2>MLflow runs</h2><p class='note tracking'>{esc(str(note))}</p>")
    elif links:
        parts.append("<h2>MLflow runs</h2><ul>")
        parts += [f"<li><a href=\"{esc(str(url))}\">{esc(str(label))}</a></li>" for label, url in links]
        parts.append("</ul>")
    timings = context.get("timings")
    if timings is not None:
        parts.append("<h2>Per-rule timings</h2>" + timings.to_html(index=False, border=0))
    return parts


_STYLE = ("body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}"
          "table{border-collapse:collapse;font-size:0.85em}td,th{padding:2px 8px;border-bottom:1px solid #ddd}"
          ".warning{border:3px solid #c00;background:#fee;padding:0.8em;font-weight:bold;font-size:1.2em}"
          "img{max-width:100%}.verdict{font-weight:bold;white-space:nowrap}"
          ".holds{background:#d4edda;color:#155724}.fails{background:#f8d7da;color:#721c24}"
          ".unconverged{background:#fff3cd;color:#856404}.untestable{color:#666}")


def write_report(path, tables: dict, figures: dict, context: dict) -> Path:
    """A self-contained HTML report, written atomically.

    tables: {name: DataFrame}; figures: {name: PNG path} (embedded as base64);
    context: budget, data_source ("emulator" adds a warning box), findings
    (findings() rows, any datasets, shown first), budget_notes {setting:
    what is trimmed}, rank_correlation (rank_correlation()'s dict),
    mlflow_links [(label, url)], tracking_note (one line shown instead of
    the links when tracking failed or was off), timings (DataFrame), optional title and
    git_commit, provenance_note (one line under the header, e.g. files with
    no pinned checksum).
    """
    page = ["<!DOCTYPE html><html><head><meta charset='utf-8'>",
            f"<title>{html.escape(context.get('title', 'transdyn report'))}</title>",
            f"<style>{_STYLE}</style></head><body>",
            *_header(context), *_findings_html(context.get("findings")), *_notes(context),
            *_body(tables, figures, context), "</body></html>"]
    text = "\n".join(page) + "\n"
    path = Path(path)
    write_atomically({path: lambda temp: temp.write_text(text, encoding="utf-8")})
    return path


def write_csv(df: pd.DataFrame, path, index: bool = False) -> Path:
    """A table as CSV, written atomically (for results/tables/)."""
    path = Path(path)
    write_atomically({path: lambda temp: df.to_csv(temp, index=index)})
    return path


__all__ = ["method_label", "split_kind", "error_table", "summary_table", "transfer_gap", "average_ranks",
           "rank_correlation", "model_table", "error_and_model_tables", "convergence_table", "findings",
           "draw_figure4", "figure4", "figure5", "write_report", "write_csv", "EMULATOR_WARNING"]
