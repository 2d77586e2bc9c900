"""The long error table: every errors file's per-rollout errors in one
DataFrame (one row per model, split, test rollout, metric and error type), the model
table (how each model's training ended) and the summaries built on them.

Split kinds: "iid" is test_iid, "transfer" pools the rollouts of
test_transfer_1..3 (the paper's "transfer test set"). Splits are roles
relative to the model's training block (column block): test_iid holds the
block's own test rollouts, test_transfer_k block k's (column test_block).
"""

from __future__ import annotations

import hashlib
import itertools
import json

import numpy as np
import pandas as pd
from scipy import stats

from transdyn.core.grid import RECURSIVE_PREFIX
from transdyn.evaluation.evaluate import ERROR_TYPES, RELIABILITY, errors_by_metric, load_errors, split_kind
from transdyn.evaluation import label_sets
from transdyn.evaluation.metrics import RELIABILITY_LEVELS

COLUMNS = ("variant", "dataset", "block", "method", "label", "p", "h", "averaging", "split", "split_kind",
           "test_block", "rollout", "metric", "error_type", "error", "baseline")
_MODEL_KEYS = ("variant", "dataset", "method", "p", "h", "averaging")


#: what every errors file's metadata names (evaluate writes them all)
_REQUIRED_KEYS = _MODEL_KEYS + ("block", "test_blocks")


def _check_model_keys(path, meta: dict) -> None:
    for key in _REQUIRED_KEYS:
        if key not in meta:
            raise KeyError(f"{path}: metadata lacks {key!r} (need {', '.join(_REQUIRED_KEYS)})")


def _data_of(meta: dict) -> str:
    """Which data an errors file was evaluated on (its results tree's label)."""
    return str(meta.get("results_name") or meta.get("data_source") or "unknown")


def _loaded(paths, more=()):
    """(path, errors, metadata) of each errors file, then of each of `more`
    (already read: a reference's models, (name, errors, metadata)), its model
    keys checked.

    Files evaluated on different data (the emulator's, the real release...)
    are refused: a table or ranking over both would compare nothing."""
    first = None
    for path, errors, meta in itertools.chain(((path, *load_errors(path)) for path in paths), more):
        _check_model_keys(path, meta)
        if first is None:
            first = (path, _data_of(meta))
        elif _data_of(meta) != first[1]:
            raise ValueError(f"{path} was evaluated on data {_data_of(meta)!r}, {first[0]} on {first[1]!r}: "
                             f"results of different data are never combined")
        yield path, errors, meta


def _block(meta: dict) -> int:
    """The training block of an errors file."""
    return int(meta["block"])


def _test_blocks(meta: dict, splits) -> dict[str, int]:
    """{split: block of its test rollouts}."""
    return {split: int(meta["test_blocks"][split]) for split in splits}


def _file_table(errors: dict, meta: dict) -> pd.DataFrame:
    """The long-format rows of one errors file."""
    fixed = {key: meta[key] for key in _MODEL_KEYS}
    fixed["label"] = label_sets.label(meta["method"], meta["h"], meta["averaging"])
    fixed["block"] = _block(meta)
    test_blocks = _test_blocks(meta, errors)
    frames = []
    for split in sorted(errors):
        for metric, per_type in errors_by_metric(errors[split]).items():
            for error_type, (error, baseline) in per_type.items():
                frames.append(pd.DataFrame(dict(
                    fixed, split=split, split_kind=split_kind(split), test_block=test_blocks[split],
                    rollout=np.arange(error.size),
                    metric=metric, error_type=error_type, error=error, baseline=baseline)))
    return pd.concat(frames, ignore_index=True)


def error_table(paths) -> pd.DataFrame:
    """Long table of per-rollout errors from errors files, columns COLUMNS.

    metric: a registered metric (transdyn.evaluation.metrics; "mae" is
    eq. (2)); error: the model's (inf where it diverged); baseline: the
    no-change prediction's on the same windows. Two files for the same
    (variant, dataset, block, label, p) are refused: they would be averaged together.
    """
    return _error_table(_loaded(paths))


def _error_table(loaded) -> pd.DataFrame:
    frames, seen = [], {}
    for path, errors, meta in loaded:
        frame = _file_table(errors, meta)
        key = tuple(frame.loc[0, ["variant", "dataset", "block", "label", "p"]])
        if key in seen:
            raise ValueError(f"{path} and {seen[key]} both hold (variant, dataset, block, label, p) = {key}")
        seen[key] = path
        frames.append(frame)
    if not frames:
        raise ValueError("error_table: no errors files given")
    df = pd.concat(frames, ignore_index=True)[list(COLUMNS)]
    return df.astype(dict(block="int64", test_block="int64", p="int64", h="int64", averaging="bool", rollout="int64",
                          error="float64", baseline="float64"))


def select(df: pd.DataFrame, variant=None, dataset=None, error_types=None, metric=None, block=None) -> pd.DataFrame:
    """Rows of one variant / dataset / metric / training block / some error
    types; dataset, metric or block None means "the only one": mixing Sines
    and GPs, two metrics or two training blocks in one ranking would be
    meaningless."""
    if metric is not None:
        df = df[df["metric"] == metric]
    elif df["metric"].nunique() > 1:
        raise ValueError(f"several metrics {sorted(df['metric'].unique())}: pass metric=")
    if variant is not None:
        df = df[df["variant"] == variant]
    if error_types is not None:
        df = df[df["error_type"].isin(error_types)]
    if dataset is not None:
        df = df[df["dataset"] == dataset]
    elif df["dataset"].nunique() > 1:
        raise ValueError(f"several datasets {sorted(df['dataset'].unique())}: pass dataset=")
    if block is not None:
        df = df[df["block"] == int(block)]
    elif df["block"].nunique() > 1:
        raise ValueError(f"several training blocks {sorted(df['block'].unique())}: pass block=")
    if df.empty:
        raise ValueError(f"no rows for variant={variant!r}, dataset={dataset!r}, block={block!r}, "
                         f"metric={metric!r}, error_types={error_types}")
    return df


# ---- summaries -------------------------------------------------------------------

_SUMMARY_KEYS = ["variant", "dataset", "block", "label", "p", "split_kind", "metric", "error_type"]


def summary_table(df: pd.DataFrame) -> pd.DataFrame:
    """Mean and median per-rollout error per (variant, dataset, block, label,
    p, split_kind, error_type); transfer pools the three transfer splits' rollouts.
    Columns: the keys, mean, median, baseline_mean, n_rollouts."""
    grouped = df.groupby(_SUMMARY_KEYS, sort=True)
    return grouped.agg(mean=("error", "mean"), median=("error", "median"),
                       baseline_mean=("baseline", "mean"), n_rollouts=("error", "size")).reset_index()


def transfer_gap(df: pd.DataFrame) -> pd.DataFrame:
    """Per (variant, dataset, block, label, p, error_type): iid_mean, transfer_mean,
    gap = transfer_mean - iid_mean (physical units) and ratio = transfer / iid."""
    summary = summary_table(df)
    keys = [k for k in _SUMMARY_KEYS if k != "split_kind"]
    wide = summary.pivot_table(index=keys, columns="split_kind", values="mean", aggfunc="first")
    out = pd.DataFrame({"iid_mean": wide.get("iid"), "transfer_mean": wide.get("transfer")})
    out["gap"] = out["transfer_mean"] - out["iid_mean"]
    out["ratio"] = out["transfer_mean"] / out["iid_mean"]
    return out.reset_index()


_MODEL_CELL = ["variant", "dataset", "block", "method", "label", "p", "h", "averaging"]
_SHIFT_KEYS = ["variant", "dataset", "block", "p", "h", "averaging", "split"]


def shift_errors(df: pd.DataFrame, shift: pd.DataFrame, metric: str, error_type: str = "angle") -> pd.DataFrame:
    """Each model's error per test split next to that split's measured shift
    (transdyn.evaluation.shift, rule shift) for the model's input layout:
    error = mean per-rollout error, ratio = error / the same model's test_iid
    error (1 on test_iid itself). shift: the shift CSVs' rows."""
    chosen = df[(df["metric"] == metric) & (df["error_type"] == error_type)]
    per_split = (chosen.groupby(_MODEL_CELL + ["split", "test_block"], sort=True)["error"].mean()
                 .rename("error").reset_index())
    iid = per_split[per_split["split"] == "test_iid"].set_index(_MODEL_CELL)["error"].rename("iid_error")
    out = per_split.join(iid, on=_MODEL_CELL)
    out["ratio"] = out["error"] / out["iid_error"]
    measured = shift[_SHIFT_KEYS + ["mmd2", "p_value", "outside_box"]].astype({"averaging": bool, "block": "int64"})
    out = out.astype({"averaging": bool}).merge(measured, on=_SHIFT_KEYS, how="left")
    return out.assign(metric=metric, error_type=error_type)


def diverged_table(df: pd.DataFrame, metric: str, error_type: str = "angle") -> pd.DataFrame:
    """Per (variant, dataset, block, label, p, split_kind): test rollouts and
    how many of them diverged (a non-finite prediction somewhere: error inf),
    for every recursive label ("rec-*") and every label with a diverged
    rollout. Reported, never dropped: a diverged rollout ranks last."""
    chosen = df[(df["metric"] == metric) & (df["error_type"] == error_type)]
    keys = ["variant", "dataset", "block", "label", "p", "split_kind"]
    out = chosen.assign(diverged=~np.isfinite(chosen["error"])).groupby(keys, sort=True).agg(
        n_rollouts=("error", "size"), diverged=("diverged", "sum")).reset_index()
    recursive = out["label"].str.startswith(RECURSIVE_PREFIX)
    shown = recursive | out.groupby(["variant", "dataset", "block", "label"])["diverged"].transform("sum").gt(0)
    return out[shown].reset_index(drop=True)


COST_COLUMNS = ("fit_seconds", "predict_us_per_window", "n_parameters", "model_bytes", "train_peak_rss_mb")


def cost_table(df: pd.DataFrame, models: pd.DataFrame, metric: str, error_type: str = "angle") -> pd.DataFrame:
    """Per model: what it cost (fit seconds, warm prediction microseconds per
    window, fitted parameters, bytes on disk, the train job's peak RSS) beside
    its mean iid and transfer error (metric, error_type)."""
    chosen = df[(df["metric"] == metric) & (df["error_type"] == error_type)]
    errors = chosen.pivot_table(index=_MODEL_CELL, columns="split_kind", values="error", aggfunc="mean")
    errors = errors.rename(columns={"iid": "iid_error", "transfer": "transfer_error"}).reset_index()
    cost = models[list(_MODEL_CELL) + list(COST_COLUMNS)].astype({"averaging": bool})
    return cost.merge(errors.astype({"averaging": bool}), on=_MODEL_CELL, how="left")


def pareto_front(cost: pd.Series, error: pd.Series) -> pd.Series:
    """True where no other point is both cheaper (or as cheap) and more accurate."""
    order = np.lexsort((error.to_numpy(), cost.to_numpy()))
    best, front = np.inf, np.zeros(len(cost), dtype=bool)
    for k in order:
        if error.iloc[k] < best:
            front[k], best = True, error.iloc[k]
    return pd.Series(front, index=cost.index)


def shift_growth(table: pd.DataFrame) -> pd.DataFrame:
    """Per (variant, dataset, method, p): how fast the error ratio grows with
    the measured shift over the method's (label, split) points: the least-
    squares slope of log(ratio) on MMD^2 and Spearman's rho with its p-value."""
    rows = []
    for keys, group in table.dropna(subset=["mmd2", "ratio"]).groupby(["variant", "dataset", "method", "p"]):
        finite = group[np.isfinite(group["ratio"]) & (group["ratio"] > 0)]
        if len(finite) < 3 or finite["mmd2"].nunique() < 2:
            continue
        slope = np.polyfit(finite["mmd2"], np.log(finite["ratio"]), 1)[0]
        rho = stats.spearmanr(finite["mmd2"], finite["ratio"])
        rows.append(dict(zip(["variant", "dataset", "method", "p"], keys), n_points=len(finite),
                         log_ratio_slope=float(slope), spearman_rho=float(rho.statistic),
                         spearman_p=float(rho.pvalue)))
    return pd.DataFrame(rows, columns=["variant", "dataset", "method", "p", "n_points", "log_ratio_slope",
                                       "spearman_rho", "spearman_p"])


# ---- models and their convergence ----------------------------------------------------

MODEL_COLUMNS = ("variant", "dataset", "block", "method", "label", "p", "h", "averaging", "converged", "tail_improvement",
                 "criterion", "validation_score", "fit_seconds", "predict_us_per_window", "n_parameters",
                 "model_bytes", "train_peak_rss_mb")


def _model_row(meta: dict) -> dict:
    """One errors file's model: its grid cell and how its training ended."""
    # a method without a convergence verdict: unknown, never assumed converged
    convergence = meta.get("convergence") or {}
    return dict({key: meta[key] for key in _MODEL_KEYS}, block=_block(meta),
                label=label_sets.label(meta["method"], meta["h"], meta["averaging"]),
                converged=convergence.get("converged"), tail_improvement=convergence.get("tail_improvement"),
                criterion=convergence.get("criterion"), validation_score=meta.get("validation_score"),
                fit_seconds=meta.get("fit_seconds"), predict_us_per_window=meta.get("predict_us_per_window"),
                n_parameters=meta.get("n_parameters"), model_bytes=meta.get("model_bytes"),
                train_peak_rss_mb=meta.get("train_peak_rss_mb"))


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


def result_tables(paths, more=()) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """error_table, model_table and reliability_table of the same files (and
    of `more`: (name, errors, metadata) read elsewhere, a reference's), each read once."""
    loaded = list(_loaded(paths, more))
    return _error_table(loaded), _model_table(loaded), _reliability_table(loaded)


# ---- calibration of predicted distributions ------------------------------------------

RELIABILITY_COLUMNS = ("variant", "dataset", "block", "method", "label", "p", "split_kind", "error_type", "level",
                       "observed")
#: what the calibration table puts side by side: the metrics of a distribution and the observed error
CALIBRATION_METRICS = ("nll", "coverage50", "coverage90", "sharpness", "mae")


def reliability_table(paths) -> pd.DataFrame:
    """Observed coverage of each central interval (RELIABILITY_LEVELS) per
    model, split kind (transfer: the transfer splits' mean) and error type,
    for the errors files of methods that predict a distribution."""
    return _reliability_table(_loaded(paths))


def _reliability_table(loaded) -> pd.DataFrame:
    rows = []
    for _, errors, meta in loaded:
        label = label_sets.label(meta["method"], meta["h"], meta["averaging"])
        for error_type in ERROR_TYPES:
            curves = {split: per[RELIABILITY + error_type] for split, per in errors.items()
                      if RELIABILITY + error_type in per}
            for kind in ("iid", "transfer"):
                chosen = [c for split, c in curves.items() if split_kind(split) == kind]
                if not chosen:
                    continue
                observed = np.nanmean(np.stack(chosen), axis=0)
                rows += [dict(variant=meta["variant"], dataset=meta["dataset"], block=_block(meta),
                              method=meta["method"], label=label, p=int(meta["p"]), split_kind=kind,
                              error_type=error_type, level=level, observed=float(value))
                         for level, value in zip(RELIABILITY_LEVELS, observed)]
    return pd.DataFrame(rows, columns=list(RELIABILITY_COLUMNS))


def calibration_table(df: pd.DataFrame, error_type: str = "angle") -> pd.DataFrame:
    """Per (variant, dataset, block, label, p): NLL, 50 % and 90 % coverage,
    sharpness (mean predicted std) and the observed mean absolute error, iid
    and transfer side by side ("<metric>_iid", "<metric>_transfer"), for the
    labels that predict a distribution: does the predicted uncertainty grow
    as the error grows?"""
    chosen = df[df["metric"].isin(CALIBRATION_METRICS) & (df["error_type"] == error_type)]
    keys = ["variant", "dataset", "block", "label", "p"]
    probabilistic = chosen[chosen["metric"] == "nll"][keys].drop_duplicates()
    chosen = chosen.merge(probabilistic, on=keys)
    wide = chosen.pivot_table(index=keys, columns=["metric", "split_kind"], values="error", aggfunc="mean")
    wide.columns = [f"{metric}_{kind}" for metric, kind in wide.columns]
    order = [f"{m}_{k}" for m in CALIBRATION_METRICS for k in ("iid", "transfer") if f"{m}_{k}" in wide.columns]
    return wide[order].reset_index()


def _is_known(value) -> bool:
    return value is not None and not pd.isna(value)


def is_unconverged(value) -> bool:
    """converged == False, for Python and numpy booleans; None is unknown."""
    return _is_known(value) and not bool(value)


def hyperparameters_digest(hyperparameters: dict) -> str:
    """A short fingerprint of one method's hyper-parameters (canonical JSON),
    so that a convergence check is matched to the budget it measured."""
    return hashlib.sha256(json.dumps(hyperparameters, sort_keys=True).encode()).hexdigest()[:12]


#: the columns of a convergence check (bench/bench_convergence.py --record)
CHECK_COLUMNS = ("method", "cell", "hyperparameters_digest", "data_digest", "score_1x", "score_4x", "gap", "mse_gap",
                 "fit_s_1x", "fit_s_4x", "converged_1x", "git_commit", "date")


def convergence_table(models: pd.DataFrame, check: pd.DataFrame | None = None,
                      hyperparameters: dict | None = None, data_digest: str | None = None) -> pd.DataFrame:
    """Per method: models, converged, not_converged, unknown, max_tail_improvement;
    with a convergence check (bench_convergence's record) and the run's
    {method: hyper-parameters}, also check_cells and worst_gap_4x: how many
    sample cells 4x the maximum and the patience were measured on at exactly
    these hyper-parameters and on this run's data (`data_digest`,
    fingerprint.recording_digest), and the largest relative score gap among
    them (NaN: not checked at these hyper-parameters on these data; a record
    without a data digest, or a run whose data have none, is never a match)."""
    flags = models["converged"]
    frame = models.assign(is_true=flags.map(lambda v: _is_known(v) and bool(v)), is_false=flags.map(is_unconverged),
                          tail=pd.to_numeric(models["tail_improvement"], errors="coerce"))
    out = frame.groupby("method").agg(models=("label", "size"), converged=("is_true", "sum"),
                                      not_converged=("is_false", "sum"), max_tail_improvement=("tail", "max"))
    out.insert(3, "unknown", out["models"] - out["converged"] - out["not_converged"])
    out = out.reset_index()
    if check is None or hyperparameters is None:
        return out
    rows = []
    for method, hp in hyperparameters.items():
        # an ensemble's members are nn fits: nn's check speaks for them when their hyper-parameters are nn's
        checked, hp = ("nn", {k: v for k, v in hp.items() if k != "n_members"}) if method == "nn-ensemble" \
            else (method, hp)
        same_data = check["data_digest"] == data_digest if "data_digest" in check and data_digest else False
        mine = check[(check["method"] == checked) & (check["hyperparameters_digest"] == hyperparameters_digest(hp))
                     & same_data]
        if len(mine):
            rows.append(dict(method=method, check_cells=len(mine), worst_gap_4x=float(mine["gap"].max()),
                             check_commit=mine["git_commit"].iloc[0]))
    worst = pd.DataFrame(rows, columns=["method", "check_cells", "worst_gap_4x", "check_commit"])
    return out.merge(worst, on="method", how="left").assign(
        check_cells=lambda t: t["check_cells"].fillna(0).astype(int))


def unconverged_models(models: pd.DataFrame) -> pd.DataFrame:
    """The models whose training ended unconverged (converged == False), one
    row per grid cell, the largest tail_improvement (how much the validation
    loss still fell over the last half of the budget) first."""
    keep = models[models["converged"].map(is_unconverged)]
    columns = ["variant", "dataset", "block", "method", "p", "h", "averaging", "tail_improvement", "criterion"]
    return keep.sort_values("tail_improvement", ascending=False)[columns].reset_index(drop=True)


