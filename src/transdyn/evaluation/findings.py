"""Findings: every claim of the paper's Section V.C tested on this run's
errors, each with its statistic, a threshold fixed in advance, this run's
value, an interval where one exists, and a verdict that can come out either
way: holds, does not hold, inconclusive, or not testable.

The paper's label set decides (label_sets.PAPER_METHODS); each claim is
computed once more on every label ("all": the closed-form linear model, the
ensemble, user-added methods) as a sensitivity row. docs/protocol.md,
"Findings", defines each statistic.

Inconclusive means one of two things, and the note says which: the interval
of the deciding statistic contains its threshold, or the comparison that
decides the row involves a model whose training did not converge, on either
side (a claim that holds because an unconverged model lost is not shown to
hold). A converged counterexample is "does not hold".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from transdyn.core.grid import VARIANTS
from transdyn.evaluation import inference
from transdyn.evaluation.inference import ALPHA
from transdyn.evaluation.label_sets import LABEL_SETS, LINEAR_HIS10, NN_METHODS, family, in_label_set, is_sysid
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.evaluation.rankings import average_rank_matrix, kind_matrix, resampled_columns
from transdyn.evaluation.tables import is_unconverged, select

# Each threshold is read off the claim's wording and fixed before any result
# was looked at; none is tuned to make a result agree with the paper.

#: a1 "similar relative performance": Kendall tau of the real and sim orderings at least 0.5
A1_TAU_MIN = 0.5
#: a2 "near-perfect on sim": mean iid angle error under 1 % of the no-change baseline's
A2_SIM_MAX = 0.01
#: a2 "poor on real": at least twice the best learned model's error (geometric mean over p)
A2_REAL_FACTOR = 2.0
#: b1, b3: a trend, not a law: one series or pair in ten may break it
TREND_MIN_FRACTION = 0.9
#: c1, c2, b4 "best": the named family is best in at least 95 % of the bootstrap resamples
BEST_MIN_PROBABILITY = 0.95
#: d1 "substantially higher": transfer error at least 1.2 x iid, in at least 90 % of the cells
D1_MIN_RATIO = 1.2
D1_MIN_FRACTION = 0.9
#: d3 "does not hold" needs evidence that the orderings agree: Figure 5's tau between
#: the iid and transfer orderings at least 0.9 (at most 5 % of the label pairs
#: discordant) by its interval's lower end
D3_TAU_AGREE = 0.9
#: sign-flip and permutation samples of the per-cell tests (Holm needs small p-values)
N_PERMUTATIONS = 9999

HOLDS, FAILS, INCONCLUSIVE, UNTESTABLE = "holds", "does not hold", "inconclusive", "not testable"
VERDICTS = (HOLDS, FAILS, INCONCLUSIVE, UNTESTABLE)
FINDING_COLUMNS = ("id", "label_set", "claim", "statistic", "threshold", "estimate", "low", "high", "value", "verdict",
                   "note")
RANKED_TYPES = ("angle", "velocity")

#: id -> (the paper's claim, the statistic, the threshold)
CLAIMS = {
    "a1": ("The methods' relative performance is similar on sim and real, except system identification",
           "Kendall tau between the real and sim average-rank orderings (iid and transfer groups) of the "
           "labels on both variants, system identification left out; 95 % bootstrap interval",
           f"holds: interval above {A1_TAU_MIN:g}; does not hold: below"),
    "a2": ("System identification is near-perfect on sim and poor on real",
           "for the sysid label with the best real iid rank: sim mean iid angle error / the baseline's "
           "(mean over p); its real average iid rank; its real iid angle error / the best learned "
           "label's at each p (geometric mean); 95 % bootstrap intervals",
           f"holds: sim < {A2_SIM_MAX:g}, rank in the worse half, ratio > {A2_REAL_FACTOR:g}; "
           "does not hold: any of them on the wrong side"),
    "b1": ("The mean and the spread of the errors grow with the horizon p",
           "per (label, split kind) series on real: every step to the next p raises the mean angle error "
           "(paired sign-flip test at 0.05, every step) and the spread (std over rollouts) at the largest "
           "p exceeds the smallest p's (95 % paired bootstrap interval)",
           f"holds: >= {TREND_MIN_FRACTION:g} of the series grow significantly; does not hold: "
           f"fewer even counting the undecided ones"),
    "b2": ("System identification degrades the most with p",
           "log growth of the real mean iid angle error from the smallest to the largest p sysid has, "
           "averaged over a method's labels (every sysid method together): system identification's minus "
           "the fastest-growing other method's; 95 % bootstrap interval",
           "holds: interval above 0; does not hold: below 0"),
    "b3": ("At the largest p, averaging the actions degrades accuracy against the full action input",
           "per (method, history) with both inputs at the largest p: avg minus raw real mean iid angle error, "
           "exact sign-flip test over the iid rollouts, Holm across pairs",
           f"holds: >= {TREND_MIN_FRACTION:g} of the pairs significantly worse with averaging; does not "
           "hold: fewer even counting the undecided ones"),
    "b4": ("At the largest p the methods taking the high-dimensional input (nn, linear) are best",
           "probability over bootstrap resamples that the best real iid label at the largest p (mean rank "
           "of angle and velocity) is an nn or linear label without averaging",
           f"holds: >= {BEST_MIN_PROBABILITY:g}; does not hold: <= {1 - BEST_MIN_PROBABILITY:.2g}"),
    "c1": ("Neural networks are clearly best on iid data",
           "probability over bootstrap resamples that the label with the best real average iid rank "
           "(Figure 5) is a neural network",
           f"holds: >= {BEST_MIN_PROBABILITY:g}; does not hold: <= {1 - BEST_MIN_PROBABILITY:.2g}"),
    "c2": ("The best on transfer data is a different method, linear-his10",
           "probability over bootstrap resamples that the label with the best real average transfer rank is "
           "the paper's linear-his10 (trained by SGD: linear-sgd-his10; all labels: or the closed form)",
           f"holds: >= {BEST_MIN_PROBABILITY:g}; does not hold: <= {1 - BEST_MIN_PROBABILITY:.2g}"),
    "d1": ("Transfer error is substantially higher than iid error for every method",
           f"per (label, p) on real: transfer / iid mean angle error against {D1_MIN_RATIO:g} and against 1, "
           "permutation tests of whole rollouts, Holm across cells",
           f"holds: >= {D1_MIN_FRACTION:g} of the cells significantly above {D1_MIN_RATIO:g} and none "
           f"significantly below 1; does not hold: a converged cell below 1, or too few cells can reach "
           f"{D1_MIN_RATIO:g}"),
    "d2": ("Flexible methods (NN, GP) rank better on iid than on transfer, linear and EQL the converse",
           "mean rank change (transfer minus iid average rank) of the flexible labels and of the rigid ones; "
           "95 % bootstrap intervals (per label in the note)",
           "holds: flexible interval above 0 and rigid below 0; does not hold: either on the wrong side"),
    "d3": ("The iid and transfer orderings differ significantly",
           "label pairs ordered one way on iid and the other on transfer: per pair and set a one-sided t-test "
           "of the per-rollout mean log error ratio, both sets significant in opposite directions "
           "(intersection-union), Holm across pairs; Figure 5's tau with its bootstrap interval beside it",
           f"holds: at least one reversal at Holm-adjusted p < {ALPHA:g}; does not hold: none, and tau's "
           f"interval at or above {D3_TAU_AGREE:g} (the orderings agree)"),
}


# ---- the evidence: per-rollout errors, resampled once -------------------------------------------

@dataclass
class _Sample:
    """One (variant, split kind): errors and baselines per cell (label, p,
    error_type) and test rollout, and the bootstrap's column draws (each
    split's rollouts with replacement, the same draw for every cell)."""
    cells: pd.MultiIndex
    errors: np.ndarray
    baseline: np.ndarray
    columns: np.ndarray

    def rows(self, labels=None, error_types=None, p=None) -> np.ndarray:
        keep = np.ones(len(self.cells), dtype=bool)
        if labels is not None:
            keep &= self.cells.get_level_values("label").isin(list(labels))
        if error_types is not None:
            keep &= self.cells.get_level_values("error_type").isin(list(error_types))
        if p is not None:
            keep &= self.cells.get_level_values("p") == int(p)
        return np.flatnonzero(keep)

    def means(self, rows, values=None) -> np.ndarray:
        """(n_rows, 1 + B): the point mean over rollouts, then each resample's."""
        values = self.errors if values is None else values
        part = values[rows]
        return np.concatenate([part.mean(axis=1, keepdims=True), part[:, self.columns].mean(axis=2)], axis=1)

    def value(self, label: str, p: int, error_type: str = "angle", values=None) -> np.ndarray:
        """(1 + B,) means of one cell."""
        return self.means(self.rows([label], [error_type], p), values)[0]


def _sample(df: pd.DataFrame, kind: str, n_bootstrap: int, rng) -> _Sample:
    cells, errors, blocks = kind_matrix(df, kind)
    _, baseline, _ = kind_matrix(df, kind, "baseline")
    return _Sample(cells, errors, baseline, resampled_columns(blocks, n_bootstrap, rng))


class Evidence:
    """One dataset's errors (one metric, direct models) and the model table,
    with the resampling every claim shares (seeded)."""

    def __init__(self, df: pd.DataFrame, models: pd.DataFrame | None, n_bootstrap: int = 1000, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.df, self.models, self.n_bootstrap, self.seed = df, models, int(n_bootstrap), int(seed)
        self.methods = dict(zip(df["label"], df["method"]))
        self.samples = {(variant, kind): _sample(part, kind, n_bootstrap, rng)
                        for (variant, kind), part in df.groupby(["variant", "split_kind"], sort=True)}
        self._ranks = {}   # several claims and the ranks table rank the same labels

    @classmethod
    def of(cls, df: pd.DataFrame, models, dataset=None, metric=DEFAULT_METRIC, n_bootstrap: int = 1000,
           seed: int = 0) -> "Evidence":
        """The evidence of one dataset and metric of the long error and model tables."""
        if models is not None and dataset is not None:
            models = models[models["dataset"] == dataset]
        return cls(select(df, dataset=dataset, metric=metric), models, n_bootstrap, seed)

    def sample(self, variant: str, kind: str) -> _Sample | None:
        return self.samples.get((variant, kind))

    def labels(self, label_set: str, variant: str = "real") -> list[str]:
        present = self.df.loc[self.df["variant"] == variant, "label"].unique()
        return sorted(lab for lab in present if in_label_set(self.methods[lab], label_set))

    def unconverged(self, labels, variants=("real",)) -> list[str]:
        """The labels (of those given) with a model not shown converged:
        converged False, or unknown (e.g. a capped svgp with too few checks).
        No model table at all: convergence is not judged."""
        if self.models is None or self.models.empty:
            return []
        part = self.models[self.models["variant"].isin(variants) & self.models["label"].isin(list(labels))]
        shown = part["converged"].map(lambda value: not is_unconverged(value) and not pd.isna(value))
        return sorted(set(part.loc[~shown.astype(bool), "label"]))

    def ranks(self, labels, kinds=("iid",), variant="real", error_types=RANKED_TYPES) -> pd.DataFrame | None:
        """Average ranks (Figure 5's) of the labels over the (kind, p, error
        type) groups: (n_labels, 1 + B), the point ranks then each resample's
        (computed once per argument set; do not modify the frame)."""
        key = (tuple(sorted(labels)), tuple(kinds), variant, tuple(error_types))
        if key not in self._ranks:
            self._ranks[key] = self._average_ranks(labels, kinds, variant, error_types)
        return self._ranks[key]

    def _average_ranks(self, labels, kinds, variant, error_types) -> pd.DataFrame | None:
        parts = []
        for kind in kinds:
            sample = self.sample(variant, kind)
            if sample is None:
                return None
            rows = sample.rows(labels, error_types)
            cells = sample.cells[rows]
            parts.append((cells.get_level_values("label"),
                          [f"{kind}/{p}/{t}" for p, t in zip(cells.get_level_values("p"),
                                                              cells.get_level_values("error_type"))],
                          sample.means(rows)))
        if not parts or not len(parts[0][0]):
            return None
        labels_ = np.concatenate([np.asarray(p[0]) for p in parts])
        groups = np.concatenate([np.asarray(p[1]) for p in parts])
        return average_rank_matrix(labels_, groups, np.concatenate([p[2] for p in parts]))


# ---- verdicts ---------------------------------------------------------------------------------

def _by_interval(low: float, high: float, threshold: float, holds_above: bool = True) -> str:
    """HOLDS when the interval lies on the claim's side of the threshold,
    FAILS on the other side, INCONCLUSIVE when it contains the threshold."""
    if not (np.isfinite(low) and np.isfinite(high)):
        return INCONCLUSIVE
    if low > threshold:
        return HOLDS if holds_above else FAILS
    if high < threshold:
        return FAILS if holds_above else HOLDS
    return INCONCLUSIVE


def all_of(*verdicts: str) -> str:
    """A conjunction: fails if any part fails, holds if every part holds."""
    if FAILS in verdicts:
        return FAILS
    return HOLDS if all(v == HOLDS for v in verdicts) else INCONCLUSIVE


def _by_probability(probability: float) -> str:
    if probability >= BEST_MIN_PROBABILITY:
        return HOLDS
    return FAILS if probability <= 1 - BEST_MIN_PROBABILITY else INCONCLUSIVE


def _by_fraction(support: int, undecided: int, n: int, min_fraction: float) -> str:
    """Cells that support the claim significantly, cells undecided (interval
    or p-value short of a decision, or an unconverged model), n in all."""
    if support >= min_fraction * n:
        return HOLDS
    return FAILS if support + undecided < min_fraction * n else INCONCLUSIVE


def _interval_note(verdict: str, low: float, high: float, threshold: float) -> str:
    if verdict == INCONCLUSIVE and np.isfinite(low) and np.isfinite(high) and low <= threshold <= high:
        return f"the interval [{low:.3g}, {high:.3g}] contains {threshold:g}"
    return ""


@dataclass
class Row:
    """One claim's outcome: value (the numbers in words), verdict, the
    deciding statistic's estimate and 95 % interval (NaN where none), note."""
    value: str
    verdict: str
    low: float = np.nan
    high: float = np.nan
    note: str = ""
    estimate: float = np.nan


def _names(labels, limit: int = 6) -> str:
    """"a, b, c" or "a, ..., f and 4 more": notes stay one readable line."""
    labels = sorted(labels)
    more = f" and {len(labels) - limit} more" if len(labels) > limit else ""
    return ", ".join(labels[:limit]) + more


def _guarded(row: Row, ev: Evidence, deciding, variants=("real",)) -> Row:
    """A holds / does-not-hold verdict whose deciding comparison involves an
    unconverged model becomes inconclusive, naming the models."""
    blamed = ev.unconverged(deciding, variants)
    if row.verdict in (HOLDS, FAILS) and blamed:
        note = f"would be '{row.verdict}', but decided with models not shown converged: {_names(blamed)}"
        row.note = "; ".join(n for n in (note, row.note) if n)
        row.verdict = INCONCLUSIVE
    return row


def _untestable(why: str) -> Row:
    return Row("", UNTESTABLE, note=why)


def _percentiles(draws: np.ndarray) -> tuple[float, float]:
    # By hand: the draws share Evidence's split-by-split column draws (resampled_columns), and
    # non-finite ones are left out; scipy.stats.bootstrap resamples anew and keeps them.
    finite = draws[np.isfinite(draws)]
    return tuple(np.percentile(finite, [2.5, 97.5])) if finite.size else (np.nan, np.nan)


# ---- a: sim and real ---------------------------------------------------------------------------

def claim_a1(ev: Evidence, label_set: str) -> Row:
    both = sorted(set(ev.labels(label_set, "real")) & set(ev.labels(label_set, "sim")))
    labels = [lab for lab in both if not is_sysid(ev.methods[lab])]
    kinds = ("iid", "transfer")
    real, sim = ev.ranks(labels, kinds, "real"), ev.ranks(labels, kinds, "sim")
    if len(labels) < 3 or real is None or sim is None:
        return _untestable("needs at least 3 non-sysid labels on both real and sim")
    taus = inference.kendall_tau_b(real.to_numpy().T, sim.loc[real.index].to_numpy().T)
    low, high = _percentiles(taus[1:])
    verdict = _by_interval(low, high, A1_TAU_MIN)
    row = Row(f"tau {taus[0]:.3f} over {len(labels)} labels", verdict, low, high,
              _interval_note(verdict, low, high, A1_TAU_MIN), taus[0])
    return _guarded(row, ev, labels, VARIANTS)


def _best_learned(sample: _Sample, labels, p: int) -> tuple[str, np.ndarray]:
    """The non-sysid label with the lowest mean angle error at p, and (1 + B,)
    the lowest mean of each resample."""
    rows = sample.rows(labels, ["angle"], p)
    means = sample.means(rows)
    return sample.cells[rows[np.argmin(means[:, 0])]][0], means.min(axis=0)


def claim_a2(ev: Evidence, label_set: str) -> Row:
    sysid = sorted(lab for lab in set(ev.labels(label_set, "real")) & set(ev.labels(label_set, "sim"))
                   if is_sysid(ev.methods[lab]))
    learned = [lab for lab in ev.labels(label_set) if not is_sysid(ev.methods[lab])]
    ranks, sim = ev.ranks(ev.labels(label_set)), ev.sample("sim", "iid")
    if not sysid or not learned or ranks is None or sim is None:
        return _untestable("needs a sysid label on real and sim and a learned label on real")
    best = min(sysid, key=lambda lab: (ranks.loc[lab, 0], lab))
    real = ev.sample("real", "iid")
    horizons = sorted(set(real.cells[real.rows([best], ["angle"])].get_level_values("p")))
    normalized = np.mean([sim.value(best, p) / sim.value(best, p, values=sim.baseline) for p in horizons], axis=0)
    winners, ratios = [], []
    for p in horizons:
        winner, lowest = _best_learned(real, learned, p)
        winners.append(winner)
        ratios.append(np.log(real.value(best, p) / lowest))
    ratio = np.exp(np.mean(ratios, axis=0))
    half = (len(ranks) + 1) / 2
    parts = {"sim": (_percentiles(normalized[1:]), A2_SIM_MAX, False),
             "rank": (_percentiles(ranks.loc[best].to_numpy()[1:]), half, True),
             "ratio": (_percentiles(ratio[1:]), A2_REAL_FACTOR, True)}
    verdicts = {name: _by_interval(lo, hi, thr, above) for name, ((lo, hi), thr, above) in parts.items()}
    (rlo, rhi) = parts["ratio"][0]
    value = (f"{best}: sim {normalized[0]:.3g} x baseline [{parts['sim'][0][0]:.3g}, {parts['sim'][0][1]:.3g}]; "
             f"real iid rank {ranks.loc[best, 0]:.2f} [{parts['rank'][0][0]:.2f}, {parts['rank'][0][1]:.2f}] "
             f"of {len(ranks)} (worse half: > {half:g}); real error {ratio[0]:.3g} x the best learned label's")
    undecided = [name for name, v in verdicts.items() if v == INCONCLUSIVE]
    note = f"undecided: {', '.join(undecided)}" if undecided and FAILS not in verdicts.values() else ""
    row = Row(value, all_of(*verdicts.values()), rlo, rhi, note, ratio[0])
    return _guarded(row, ev, [best, *sorted(set(winners))], VARIANTS)


# ---- b: the horizon ------------------------------------------------------------------------------

def _series_steps(ev: Evidence, labels) -> list[dict]:
    """Per real (label, kind) series of mean angle errors over p: the
    sign-flip p-value of each step to the next p and the spread's interval."""
    rng = np.random.default_rng(ev.seed)
    out = []
    for kind in ("iid", "transfer"):
        sample = ev.sample("real", kind)
        if sample is None:
            continue
        for label in labels:
            rows = sample.rows([label], ["angle"])
            if len(rows) < 2:
                continue
            rows = rows[np.argsort(sample.cells[rows].get_level_values("p"))]
            errors = sample.errors[rows]
            steps = [inference.sign_flip_test(errors[k + 1] - errors[k], N_PERMUTATIONS, rng)
                     for k in range(len(rows) - 1)]
            spread = errors[:, sample.columns].std(axis=2, ddof=1)          # (n_p, B)
            with np.errstate(divide="ignore", invalid="ignore"):
                low, high = _percentiles(spread[-1] / spread[0])
            out.append(dict(label=label, kind=kind, steps=steps, spread_low=low, spread_high=high))
    return out


def claim_b1(ev: Evidence, label_set: str) -> Row:
    labels = ev.labels(label_set)
    series = _series_steps(ev, labels)
    if not series:
        return _untestable("needs real errors at two or more horizons")
    # A series grows when every one of its steps does (an intersection-union
    # test, no correction needed); the count over series is the statistic.
    unconverged = set(ev.unconverged(labels))
    support = undecided = 0
    against = []
    for row in series:
        steps = [(s["difference"], s["p_value"]) for s in row["steps"]]
        up = all(d > 0 and p < ALPHA for d, p in steps) and row["spread_low"] > 1
        down = any(d < 0 and p < ALPHA for d, p in steps) or row["spread_high"] < 1
        if row["label"] in unconverged:
            undecided += 1
        elif up:
            support += 1
        elif down:
            against.append(f"{row['label']} ({row['kind']})")
        else:
            undecided += 1
    n = len(series)
    verdict = _by_fraction(support, undecided, n, TREND_MIN_FRACTION)
    value = f"{support} of {n} series grow significantly, {len(against)} do not, {undecided} undecided"
    note = f"not growing: {', '.join(against[:6])}" if against else ""
    if unconverged & {row["label"] for row in series}:
        note = "; ".join(n_ for n_ in (note, f"undecided as not shown converged: {_names(unconverged)}") if n_)
    return Row(value, verdict, support / n, (support + undecided) / n, note, support / n)


def _method_growth(sample: _Sample, ev: Evidence, labels, lo_p: int, hi_p: int) -> dict[str, np.ndarray]:
    """Per method (every sysid method together as "system identification"):
    the mean over its labels of the log growth of the mean angle error from
    lo_p to hi_p, (1 + B,) point then resamples; labels without both p are left out."""
    groups: dict[str, list] = {}
    for label in labels:
        if len(sample.rows([label], ["angle"], lo_p)) and len(sample.rows([label], ["angle"], hi_p)):
            method = ev.methods[label]
            groups.setdefault(SYSID if is_sysid(method) else method, []).append(
                np.log(sample.value(label, hi_p) / sample.value(label, lo_p)))
    return {name: np.mean(values, axis=0) for name, values in groups.items()}


SYSID = "system identification"


def claim_b2(ev: Evidence, label_set: str) -> Row:
    sample, labels = ev.sample("real", "iid"), ev.labels(label_set)
    sysid = [lab for lab in labels if is_sysid(ev.methods[lab])]
    if sample is None or not sysid or len(sysid) == len(labels):
        return _untestable("needs a sysid label and another label on real")
    horizons = sorted(set(sample.cells[sample.rows(sysid, ["angle"])].get_level_values("p")))
    if len(horizons) < 2:
        return _untestable("needs sysid errors at two or more horizons")
    lo_p, hi_p = horizons[0], horizons[-1]
    growth = _method_growth(sample, ev, labels, lo_p, hi_p)
    others = [name for name in growth if name != SYSID]
    if not others:
        return _untestable(f"needs another method at p = {lo_p} and {hi_p}")
    # the claim is about the family: its mean growth against every other method's
    fastest = max(others, key=lambda name: growth[name][0])
    stat = growth[SYSID] - np.max([growth[name] for name in others], axis=0)
    low, high = _percentiles(stat[1:])
    verdict = _by_interval(low, high, 0.0)
    value = (f"p {lo_p} -> {hi_p} (mean over a method's labels): system identification "
             f"x{np.exp(growth[SYSID][0]):.3g}, fastest other method {fastest} x{np.exp(growth[fastest][0]):.3g}; "
             f"log difference {stat[0]:.3g}")
    per_method = ", ".join(f"{name} x{np.exp(growth[name][0]):.3g}" for name in sorted(growth))
    note = "; ".join(n for n in (_interval_note(verdict, low, high, 0.0), f"per method: {per_method}") if n)
    deciding = sysid + [lab for lab in labels if ev.methods[lab] == fastest]
    return _guarded(Row(value, verdict, low, high, note, stat[0]), ev, deciding)


def _input_pairs(ev: Evidence, labels, p: int) -> list[tuple[str, str]]:
    """(avg label, raw label) pairs of one method and history, both at p on real iid."""
    sample = ev.sample("real", "iid")
    present = set(sample.cells[sample.rows(labels, ["angle"], p)].get_level_values("label"))
    return [(lab, lab[len("avg-"):]) for lab in sorted(present) if lab.startswith("avg-") and lab[4:] in present]


def claim_b3(ev: Evidence, label_set: str) -> Row:
    sample = ev.sample("real", "iid")
    if sample is None:
        return _untestable("needs real iid errors")
    p = int(max(sample.cells.get_level_values("p")))
    pairs = _input_pairs(ev, ev.labels(label_set), p)
    if not pairs:
        return _untestable(f"needs a method with and without averaging at p = {p}")
    rng = np.random.default_rng(ev.seed)
    tests = [inference.sign_flip_test(sample.errors[sample.rows([avg], ["angle"], p)[0]]
                                      - sample.errors[sample.rows([raw], ["angle"], p)[0]], N_PERMUTATIONS, rng)
             for avg, raw in pairs]
    adjusted = inference.holm([t["p_value"] for t in tests])
    unconverged = set(ev.unconverged([lab for pair in pairs for lab in pair]))
    support = undecided = 0
    parts = []
    for (avg, raw), test, p_adj in zip(pairs, tests, adjusted):
        if unconverged & {avg, raw}:
            undecided += 1
        elif test["difference"] > 0 and p_adj < ALPHA:
            support += 1
        elif not p_adj < ALPHA:
            undecided += 1
        parts.append(f"{raw} {test['difference']:+.3g} (p {p_adj:.2g})")
    verdict = _by_fraction(support, undecided, len(pairs), TREND_MIN_FRACTION)
    note = "avg minus raw, Holm-adjusted p: " + "; ".join(parts)
    if unconverged:
        note += f"; undecided as not shown converged: {_names(unconverged)}"
    return Row(f"{support} of {len(pairs)} pairs worse with averaging at p = {p}, {undecided} undecided",
               verdict, support / len(pairs), (support + undecided) / len(pairs), note, support / len(pairs))


def _best_probability(ranks: pd.DataFrame, family_labels) -> tuple[str, float]:
    """The point best label, and the share of resamples whose best label is
    in family_labels (a tie for the best splits the resample's credit)."""
    values = ranks.to_numpy()
    best = values[:, 1:] == values[:, 1:].min(axis=0)
    in_family = ranks.index.isin(list(family_labels))
    share = (best & in_family[:, None]).sum(axis=0) / best.sum(axis=0)
    point = ranks.index[np.argmin(values[:, 0])]
    return point, float(share.mean())


def _best_row(ev: Evidence, ranks, family_labels, what: str) -> Row:
    """c1, c2, b4: is the best label in the family? Deciding models: the winner
    and every label that could have taken its place (the other side)."""
    best, probability = _best_probability(ranks, family_labels)
    low, high = _percentiles(ranks.loc[best].to_numpy()[1:])
    verdict = _by_probability(probability)
    value = (f"best: {best} (rank {ranks.loc[best, 0]:.2f} [{low:.2f}, {high:.2f}] of {len(ranks)}); "
             f"P({what} best) = {probability:.3f}")
    other_side = [lab for lab in ranks.index if (lab in family_labels) != (verdict == HOLDS)]
    note = (f"P between {1 - BEST_MIN_PROBABILITY:.2g} and {BEST_MIN_PROBABILITY:g}"
            if verdict == INCONCLUSIVE else "")
    row = Row(value, verdict, note=note, estimate=probability)
    return _guarded(row, ev, [best, *other_side])


def claim_b4(ev: Evidence, label_set: str) -> Row:
    sample = ev.sample("real", "iid")
    if sample is None:
        return _untestable("needs real iid errors")
    p = int(max(sample.cells.get_level_values("p")))
    labels = sorted(set(sample.cells[sample.rows(ev.labels(label_set), ["angle"], p)].get_level_values("label")))
    # labels are of the label set already: the closed-form linear only in "all"
    wide = [lab for lab in labels if not lab.startswith("avg-")
            and ev.methods[lab] in (*NN_METHODS[label_set], "linear", "linear-sgd")]
    if not wide or len(wide) == len(labels):
        return _untestable(f"needs nn or linear labels without averaging and others at p = {p}")
    rows = sample.rows(labels, RANKED_TYPES, p)
    cells = sample.cells[rows]
    ranks = average_rank_matrix(np.asarray(cells.get_level_values("label")),
                                np.asarray(cells.get_level_values("error_type")), sample.means(rows))
    return _best_row(ev, ranks, wide, f"raw nn/linear at p = {p}")


def claim_c1(ev: Evidence, label_set: str) -> Row:
    labels = ev.labels(label_set)
    nn = [lab for lab in labels if ev.methods[lab] in NN_METHODS[label_set]]
    ranks = ev.ranks(labels, ("iid",))
    if ranks is None or not nn or len(nn) == len(labels):
        return _untestable("needs neural-network labels and others on real")
    return _best_row(ev, ranks, nn, "a neural network")


def claim_c2(ev: Evidence, label_set: str) -> Row:
    labels = ev.labels(label_set)
    named = [lab for lab in labels if lab in LINEAR_HIS10[label_set]]
    ranks = ev.ranks(labels, ("transfer",))
    if ranks is None or not named or len(named) == len(labels):
        return _untestable(f"needs {' or '.join(LINEAR_HIS10[label_set])} and other labels on real")
    return _best_row(ev, ranks, named, "linear-his10")


# ---- d: transfer ---------------------------------------------------------------------------------

def _gap_tests(ev: Evidence, labels) -> list[dict]:
    """Per real (label, p): transfer / iid mean angle error and the
    permutation tests against D1_MIN_RATIO and 1."""
    iid, transfer = ev.sample("real", "iid"), ev.sample("real", "transfer")
    n_iid, n_transfer = iid.errors.shape[1], transfer.errors.shape[1]
    drawn = inference.assignments(n_transfer, n_iid + n_transfer, N_PERMUTATIONS, np.random.default_rng(ev.seed))
    out = []
    for row in iid.rows(labels, ["angle"]):
        label, p, _ = iid.cells[row]
        other = transfer.rows([label], ["angle"], p)
        if not len(other):
            continue
        first, second = iid.errors[row], transfer.errors[other[0]]
        substantial = inference.scaled_mean_test(first, second, D1_MIN_RATIO, drawn=drawn)
        higher = inference.scaled_mean_test(first, second, 1.0, drawn=drawn)
        out.append(dict(label=label, p=int(p), ratio=substantial["ratio"], p_above=substantial["p_greater"],
                        p_short=substantial["p_less"], p_below=higher["p_less"]))
    return out


def gap_table(ev: Evidence, label_set: str = "all") -> pd.DataFrame:
    """d1's per-cell tests as a table (label, p, ratio, p_above: transfer
    above D1_MIN_RATIO x iid, p_short: below it, p_below: below 1 x, and
    their Holm-adjusted *_holm), for the report's gap table."""
    columns = ["label", "p", "ratio", "p_above", "p_short", "p_below"]
    if ev.sample("real", "iid") is None or ev.sample("real", "transfer") is None:
        return pd.DataFrame(columns=[c for c in columns if c != "ratio"] + [f"{c}_holm" for c in columns[3:]])
    table = pd.DataFrame(_gap_tests(ev, ev.labels(label_set)), columns=columns).drop(columns="ratio")
    for column in ("p_above", "p_short", "p_below"):
        table[f"{column}_holm"] = inference.holm(table[column]) if len(table) else []
    return table


def claim_d1(ev: Evidence, label_set: str) -> Row:
    if ev.sample("real", "iid") is None or ev.sample("real", "transfer") is None:
        return _untestable("needs real iid and transfer errors")
    labels = ev.labels(label_set)
    cells = _gap_tests(ev, labels)
    if not cells:
        return _untestable("needs real (label, p) cells with both iid and transfer errors")
    above, short, below = (inference.holm([c[k] for c in cells]) for k in ("p_above", "p_short", "p_below"))
    unconverged = set(ev.unconverged(labels))
    support = undecided = 0
    lower, not_substantial, unclear = [], [], []
    for cell, pa, ps, pb in zip(cells, above, short, below):
        name = f"{cell['label']} p{cell['p']} ({cell['ratio']:.2f}x)"
        if cell["label"] in unconverged:
            undecided += 1
        elif pb < ALPHA:
            lower.append(name)
        elif pa < ALPHA:
            support += 1
        elif ps < ALPHA:
            not_substantial.append(name)
        else:
            undecided += 1
            unclear.append(name)
    n = len(cells)
    verdict = FAILS if lower else _by_fraction(support, undecided, n, D1_MIN_FRACTION)
    ratios = np.array([c["ratio"] for c in cells])
    value = (f"{support} of {n} cells significantly above {D1_MIN_RATIO:g}x, {len(not_substantial)} below it, "
             f"{len(lower)} below 1x, {undecided} undecided; ratio median {np.median(ratios):.2f}, "
             f"min {ratios.min():.2f}")
    notes = [f"transfer below iid: {', '.join(lower[:6])}" if lower else "",
             f"not substantially higher: {', '.join(not_substantial[:6])}" if not_substantial else "",
             # the cells whose tests clear neither side of the threshold decide an inconclusive verdict
             f"undecided, the ratio's test clearing {D1_MIN_RATIO:g}x neither way: {', '.join(unclear[:6])}"
             + (f" and {len(unclear) - 6} more" if len(unclear) > 6 else "") if unclear else "",
             f"undecided as not shown converged: {_names(unconverged)}" if unconverged else ""]
    return Row(value, verdict, support / n, (support + undecided) / n, "; ".join(n_ for n_ in notes if n_),
               support / n)


def claim_d2(ev: Evidence, label_set: str) -> Row:
    labels = ev.labels(label_set)
    iid, transfer = ev.ranks(labels, ("iid",)), ev.ranks(labels, ("transfer",))
    if iid is None or transfer is None:
        return _untestable("needs real iid and transfer errors")
    change = transfer.loc[iid.index] - iid
    families = {name: [lab for lab in iid.index if family(ev.methods[lab]) == name] for name in ("flexible", "rigid")}
    if not all(families.values()):
        return _untestable("needs flexible (nn, svgp) and rigid (linear, eql) labels on real")
    stats = {name: change.loc[members].to_numpy().mean(axis=0) for name, members in families.items()}
    bounds = {name: _percentiles(values[1:]) for name, values in stats.items()}
    verdict = all_of(_by_interval(*bounds["flexible"], 0.0), _by_interval(*bounds["rigid"], 0.0, holds_above=False))
    value = "; ".join(f"{name} {stats[name][0]:+.2f} [{bounds[name][0]:+.2f}, {bounds[name][1]:+.2f}]"
                      for name in families)
    per_label = ", ".join(f"{lab} {change.loc[lab, 0]:+.1f} [{lo:+.1f}, {hi:+.1f}]"
                          for lab in sorted(change.index) for lo, hi in [_percentiles(change.loc[lab].to_numpy()[1:])])
    row = Row(value, verdict, bounds["flexible"][0], bounds["flexible"][1], f"per label: {per_label}",
              stats["flexible"][0])
    return _guarded(row, ev, [lab for members in families.values() for lab in members])


def _rollout_cube(sample: _Sample, labels) -> np.ndarray:
    """(n_rollouts, n_groups, n_labels) errors of the ranked types, NaN where absent."""
    rows = sample.rows(labels, RANKED_TYPES)
    cells = sample.cells[rows]
    groups = pd.MultiIndex.from_arrays([cells.get_level_values("p"), cells.get_level_values("error_type")])
    group_ids, label_ids = groups.unique(), sorted(labels)
    cube = np.full((sample.errors.shape[1], len(group_ids), len(label_ids)), np.nan)
    for row, group, label in zip(rows, groups, cells.get_level_values("label")):
        cube[:, group_ids.get_loc(group), label_ids.index(label)] = sample.errors[row]
    return cube


def d3_verdict(n_reversed: int, tau_low: float) -> str:
    """d3 decided on evidence both ways: "differ" by a significant reversal,
    "agree" by tau's interval at or above D3_TAU_AGREE, else inconclusive."""
    if n_reversed:
        return HOLDS
    return FAILS if np.isfinite(tau_low) and tau_low >= D3_TAU_AGREE else INCONCLUSIVE


def _best_labels(iid_ranks: pd.DataFrame, transfer_ranks: pd.DataFrame) -> str:
    """"best: a on iid and on transfer" or "best: a on iid, b on transfer" (point ranks)."""
    iid_best = min(iid_ranks.index, key=lambda lab: (iid_ranks.loc[lab, 0], lab))
    transfer_best = min(transfer_ranks.index, key=lambda lab: (transfer_ranks.loc[lab, 0], lab))
    if iid_best == transfer_best:
        return f"best: {iid_best} on iid and on transfer"
    return f"best: {iid_best} on iid, {transfer_best} on transfer (changes)"


def claim_d3(ev: Evidence, label_set: str) -> Row:
    labels = ev.labels(label_set)
    iid, transfer = ev.sample("real", "iid"), ev.sample("real", "transfer")
    if iid is None or transfer is None or len(labels) < 2:
        return _untestable("needs at least 2 labels with real iid and transfer errors")
    pairs = inference.reversal_test(_rollout_cube(iid, labels), _rollout_cube(transfer, labels), sorted(labels))
    adjusted = inference.holm([pair["p_value"] for pair in pairs])
    reversed_ = [(pair, p) for pair, p in zip(pairs, adjusted) if p < ALPHA]
    iid_ranks, transfer_ranks = ev.ranks(labels, ("iid",)), ev.ranks(labels, ("transfer",))
    taus = inference.kendall_tau_b(iid_ranks.to_numpy().T, transfer_ranks.loc[iid_ranks.index].to_numpy().T)
    low, high = _percentiles(taus[1:])
    # One reversal of two converged models is enough; reversals that all
    # involve an unconverged model leave the claim open (by _guarded).
    converged = [(pair, p) for pair, p in reversed_
                 if not ev.unconverged([pair["first"], pair["second"]])]
    verdict = d3_verdict(len(reversed_), low)
    smallest = float(min(adjusted)) if len(adjusted) else np.nan
    value = (f"{len(reversed_)} of {len(pairs)} label pairs reverse significantly (Holm; smallest adjusted p "
             f"{smallest:.2g}); {_best_labels(iid_ranks, transfer_ranks)}; Figure 5 tau {taus[0]:.3f} "
             f"[{low:.3f}, {high:.3f}]")
    shown = sorted(converged or reversed_, key=lambda item: item[1])[:6]
    note = "; ".join(f"{_better(pair, 'iid')} on iid, {_better(pair, 'transfer')} on transfer (p {p:.2g})"
                     for pair, p in shown)
    if verdict == INCONCLUSIVE:
        note = (f"no significant reversal, and tau's interval [{low:.3g}, {high:.3g}] reaches below "
                f"{D3_TAU_AGREE:g}: the orderings are not shown to agree")
    deciding = [] if converged else {lab for pair, _ in reversed_ for lab in (pair["first"], pair["second"])}
    deciding = deciding if reversed_ else labels
    return _guarded(Row(value, verdict, low, high, note, taus[0]), ev, sorted(deciding))


def _better(pair: dict, kind: str) -> str:
    """"a < b": the better label of a pair on one set (a negative log ratio: first is better)."""
    first_better = pair[f"{kind}_log_ratio"] < 0
    return f"{pair['first']} < {pair['second']}" if first_better else f"{pair['second']} < {pair['first']}"


RANK_COLUMNS = ("label_set", "label", "method", "iid_rank", "iid_low", "iid_high", "p_best_iid", "transfer_rank",
                "transfer_low", "transfer_high", "p_best_transfer", "n_groups")


def rank_table(ev: Evidence, label_set: str) -> pd.DataFrame:
    """Figure 5's average ranks of a label set on real, each with its 95 %
    bootstrap interval and the share of resamples in which it is best."""
    labels = ev.labels(label_set)
    out = pd.DataFrame({"label": labels, "method": [ev.methods[lab] for lab in labels]}, index=labels)
    for kind in ("iid", "transfer"):
        ranks = ev.ranks(labels, (kind,))
        if ranks is None:
            return pd.DataFrame(columns=list(RANK_COLUMNS))
        draws = ranks.to_numpy()[:, 1:]
        best = draws == draws.min(axis=0)
        out[f"{kind}_rank"] = ranks[0]
        out[f"{kind}_low"], out[f"{kind}_high"] = np.percentile(draws, [2.5, 97.5], axis=1)
        out[f"p_best_{kind}"] = (best / best.sum(axis=0)).mean(axis=1)
    sample = ev.sample("real", "iid")
    cells = sample.cells[sample.rows(labels, RANKED_TYPES)]
    out["n_groups"] = pd.Series(cells.get_level_values("label")).value_counts()
    out["label_set"] = label_set
    return out.sort_values(["iid_rank", "transfer_rank", "label"])[list(RANK_COLUMNS)].reset_index(drop=True)


CLAIM_TESTS = {"a1": claim_a1, "a2": claim_a2, "b1": claim_b1, "b2": claim_b2, "b3": claim_b3, "b4": claim_b4,
               "c1": claim_c1, "c2": claim_c2, "d1": claim_d1, "d2": claim_d2, "d3": claim_d3}


def findings(df: pd.DataFrame, models: pd.DataFrame | None, dataset=None, metric=DEFAULT_METRIC,
             n_bootstrap: int = 1000, seed: int = 0) -> pd.DataFrame:
    """Every claim of CLAIMS tested on one dataset's errors (df: the long
    error table; models: model_table(), None where convergence is unknown),
    first on the paper's label set, then on all labels (the sensitivity
    rows). Columns FINDING_COLUMNS; verdict one of VERDICTS. Seeded: the
    same tables give the same rows."""
    return judge(Evidence.of(df, models, dataset, metric, n_bootstrap, seed))


def judge(ev: Evidence) -> pd.DataFrame:
    """findings() of an Evidence built once (the report's ranks and gap tables share it)."""
    rows = []
    for label_set in LABEL_SETS:
        for key, test in CLAIM_TESTS.items():
            row = test(ev, label_set)
            rows.append(dict(zip(FINDING_COLUMNS, (key, label_set, *CLAIMS[key], row.estimate, row.low, row.high,
                                                   row.value, row.verdict, row.note))))
    return pd.DataFrame(rows, columns=list(FINDING_COLUMNS))


def markdown(found: pd.DataFrame, label_set: str = "paper") -> str:
    """A findings table (findings() or tables/findings.csv) of one label set
    as Markdown: dataset, id, claim, estimate [interval], verdict, value, note."""
    if label_set not in LABEL_SETS:
        raise ValueError(f"label set {label_set!r}: expected one of {', '.join(LABEL_SETS)}")
    rows = found[found["label_set"] == label_set].fillna({"value": "", "note": ""})
    lines = ["| dataset | id | claim | estimate [95 % interval] | verdict | value | note |",
             "|---|---|---|---|---|---|---|"]
    for row in rows.itertuples():
        interval = f" [{row.low:.3g}, {row.high:.3g}]" if np.isfinite(row.low) and np.isfinite(row.high) else ""
        estimate = f"{row.estimate:.3g}{interval}" if np.isfinite(row.estimate) else ""
        cells = [getattr(row, "dataset", ""), row.id, row.claim, estimate, row.verdict, row.value, row.note]
        lines.append("| " + " | ".join(str(c).replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)
