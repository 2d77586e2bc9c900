"""Findings: the paper's statements (a)-(e), each tested on this run's errors
and given a verdict (holds, does not hold, not converged at this budget, not
testable)."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd

from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.evaluation.rankings import average_ranks
from transdyn.evaluation.tables import is_unconverged, select, summary_table


def _unconverged(models, pairs) -> dict[str, str]:
    """{label: "k of n models"} for the (variant, label) pairs with
    unconverged models (converged == False); models None: none known."""
    if models is None or models.empty:
        return {}
    wanted = set(pairs)
    keep = [(v, lab) in wanted for v, lab in zip(models["variant"], models["label"])]
    out = {}
    for label, group in models[keep].groupby("label"):
        n_false = int(group["converged"].map(is_unconverged).sum())
        if n_false:
            out[label] = f"{n_false} of {len(group)} models"
    return out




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
TAU_ONE = 1.0 - 1e-9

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


def _best(ranks: pd.DataFrame, rank_column: str) -> tuple[str, list[str]]:
    """The best label by rank_column (ties: the other rank, then the name)
    and every label tied with it on rank_column."""
    other = "transfer_rank" if rank_column == "iid_rank" else "iid_rank"
    ordered = ranks.assign(name=ranks.index).sort_values([rank_column, other, "name"])
    tied = list(ordered.index[ordered[rank_column] == ordered[rank_column].iloc[0]])
    return ordered.index[0], tied


def _ranking_finding(key, ranks, models, rank_column, family) -> dict:
    """(c) and (d): is the best label by rank_column on real in `family`?"""
    if ranks is None or not family:
        return _finding(key, "", UNTESTABLE, "needs real data and a label of the named family")
    best, tied = _best(ranks, rank_column)
    holds = best in family
    blamed = {} if holds else _unconverged(models, [("real", lab) for lab in family])
    value = f"best: {best} (rank {ranks.loc[best, rank_column]:.2f} of {len(ranks)} labels)"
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
    holds = fraction >= TRANSFER_MIN_FRACTION and corr["high"] < TAU_ONE
    offenders = sorted({lab for (lab, _), ok in zip(wide.index, above) if not ok})
    blamed = {} if holds else _unconverged(models, [("real", lab) for lab in offenders])
    if corr["high"] >= TAU_ONE or not set(offenders) <= set(blamed):
        blamed = {}   # orderings that agree, or a converged counterexample: refuted, not untrained
    value = (f"{fraction:.3f} of {len(wide)} cells; tau {corr['tau']:.3f} "
             f"[{corr['low']:.3f}, {corr['high']:.3f}]")
    notes = [f"transfer <= iid: {', '.join(offenders[:6])}" if offenders else "", _blame_note(blamed)]
    return _finding("e", value, _verdict(holds, blamed), "; ".join(n for n in notes if n))


def _real_ranks(df: pd.DataFrame) -> pd.DataFrame | None:
    """Figure 5's average ranks on real data (df: one metric), None where there is none."""
    if not (df["variant"] == "real").any():
        return None
    return average_ranks(df, variant="real", error_types=("angle", "velocity"), metric=None)


def findings(df: pd.DataFrame, models: pd.DataFrame | None, corr: dict | None, dataset=None,
             metric=DEFAULT_METRIC) -> pd.DataFrame:
    """The paper's statements (a)-(e) tested on this run's errors of one
    dataset: columns FINDING_COLUMNS, verdict one of HOLDS, FAILS,
    UNCONVERGED, UNTESTABLE. models: model_table() (None: convergence
    unknown); corr: rank_correlation() of the same dataset and metric, or
    None; metric: the errors the statements are judged on (default eq. (2))."""
    df = select(df, dataset=dataset, metric=metric)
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

