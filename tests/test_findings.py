"""Findings on constructed error tables whose verdicts are known by hand:
for every claim a table on which it holds, one on which it does not, one on
which it is inconclusive because a model not shown converged decides it,
and one on which the deciding interval contains the threshold.

PAPER_LIKE is built so that every claim holds (see _means): per label a quality
q on iid and on transfer times a base error that grows 10x per horizon,
multiplicative rollout noise of 2 %, transfer errors 3x the quality q_tr.
"""

import re
import zlib

import numpy as np
import pandas as pd
import pytest

from transdyn.evaluation.findings import (CLAIMS, FAILS, FINDING_COLUMNS, HOLDS, INCONCLUSIVE, UNTESTABLE,
                                          Evidence, findings, gap_table, rank_table)
from transdyn.evaluation.inference import holm, kendall_tau_b, reversal_test, scaled_mean_test, sign_flip_test

HORIZONS = (1, 10, 100, 1000)
TRANSFER = ("test_transfer_1", "test_transfer_2", "test_transfer_3")
N_ROLLOUTS = 9
BASE = {1: 1e-3, 10: 1e-2, 100: 1e-1, 1000: 1.0}
SYSID_GROWTH = {1: 1.0, 10: 3.0, 100: 10.0}          # sysid grows 1000x from p = 1 to 100, the others 100x
# label: (q_iid, q_transfer); transfer mean = 3 x q_transfer x base
QUALITY = {
    "nn-his1": (1.0, 1.2), "nn-his10": (1.1, 1.3), "avg-nn-his1": (1.2, 1.4), "avg-nn-his10": (1.3, 1.5),
    "linear-sgd-his10": (1.4, 0.7), "linear-sgd-his1": (1.5, 0.75), "avg-linear-sgd-his10": (1.6, 0.8),
    "avg-linear-sgd-his1": (1.7, 0.85), "svgp-his1": (1.8, 2.2), "eql-his1": (2.0, 0.9),
    "sysid-ls": (3.0, 3.0), "sysid-cad": (3.5, 3.5),
}
REAL_ONLY = ("eql-his1",)   # the paper ran EQL on real data only


def _setting(label: str) -> tuple[str, int, bool]:
    averaging = label.startswith("avg-")
    base = label[4:] if averaging else label
    if base.startswith("sysid-"):
        return base, 1, averaging
    method, h = base.rsplit("-his", 1)
    return method, int(h), averaging


def _means(quality=QUALITY) -> dict:
    """{(variant, label): {p: (iid mean, transfer mean)}}: PAPER_LIKE's angle errors."""
    out = {}
    for label, (q_iid, q_transfer) in quality.items():
        sysid = label.startswith("sysid-")
        horizons = (1, 10, 100) if sysid else HORIZONS
        grow = SYSID_GROWTH if sysid else {p: 1.0 for p in HORIZONS}
        out[("real", label)] = {p: (q_iid * BASE[p] * grow[p], 3 * q_transfer * BASE[p] * grow[p]) for p in horizons}
        if label in REAL_ONLY:
            continue
        # sim: the same ordering 10x lower; system identification exact up to 1e-5 of the baseline
        out[("sim", label)] = ({p: (1e-5 * 10 * BASE[p], 2e-5 * 10 * BASE[p]) for p in horizons} if sysid else
                               {p: (0.1 * a, 0.1 * b) for p, (a, b) in out[("real", label)].items()})
    return out


PAPER_LIKE = _means()


def _noise(key: str, size: int, sigma: float) -> np.ndarray:
    """Multiplicative rollout noise, the same for the same key in every test."""
    return np.exp(sigma * np.random.default_rng(zlib.crc32(key.encode())).standard_normal(size))


def table(means: dict, noise: float = 0.02, noisy=None) -> pd.DataFrame:
    """The long error table of `means` (angle; velocity 2x, the same ordering),
    9 rollouts per split, baseline 10 x base. noisy: {(variant, label): sigma}
    overrides the noise of some series."""
    rows = []
    for (variant, label), per_p in means.items():
        method, h, averaging = _setting(label)
        sigma = (noisy or {}).get((variant, label), noise)
        for p, (iid, transfer) in per_p.items():
            for split in ("test_iid",) + TRANSFER:
                kind = "iid" if split == "test_iid" else "transfer"
                for error_type, factor in (("angle", 1.0), ("velocity", 2.0)):
                    values = factor * (iid if kind == "iid" else transfer) * _noise(
                        f"{variant}/{label}/{p}/{split}/{error_type}", N_ROLLOUTS, sigma)
                    rows += [dict(variant=variant, dataset="Sines", block=0, method=method, label=label, p=p, h=h,
                                  averaging=averaging, split=split, split_kind=kind, rollout=r, metric="mae",
                                  error_type=error_type, error=v, baseline=10 * BASE[p] * factor)
                             for r, v in enumerate(values)]
    return pd.DataFrame(rows)


def models(means: dict, unconverged=()) -> pd.DataFrame:
    """A model table: every model converged except the (variant, label) pairs
    (or labels, for both variants) in `unconverged`."""
    rows = []
    for (variant, label), per_p in means.items():
        method, h, averaging = _setting(label)
        blamed = label in unconverged or (variant, label) in unconverged
        rows += [dict(variant=variant, dataset="Sines", block=0, method=method, label=label, p=p, h=h,
                      averaging=averaging, converged=not blamed) for p in per_p]
    return pd.DataFrame(rows)


def verdicts(means: dict, unconverged=(), label_set: str = "paper", **table_options) -> pd.DataFrame:
    found = findings(table(means, **table_options), models(means, unconverged), "Sines", n_bootstrap=200)
    return found[found["label_set"] == label_set].set_index("id")


def changed(means: dict = PAPER_LIKE, **entries) -> dict:
    """A copy of means with entries replaced: real__nn_his1={...} names ("real", "nn-his1")."""
    out = {key: dict(value) for key, value in means.items()}
    for name, value in entries.items():
        variant, label = name.split("__")
        out[(variant, label.replace("_", "-"))] = value
    return out


def scaled(label: str, iid: float = 1.0, transfer: float = 1.0, horizons=HORIZONS, means: dict = PAPER_LIKE) -> dict:
    """{p: (iid, transfer)} of a real label with its means multiplied at some horizons."""
    return {p: (a * iid, b * transfer) if p in horizons else (a, b) for p, (a, b) in means[("real", label)].items()}


@pytest.fixture(scope="module")
def paper() -> pd.DataFrame:
    return verdicts(PAPER_LIKE)


# ---- the table on which every claim holds ------------------------------------------------------

def test_every_claim_holds_on_the_paper_like_table(paper):
    assert list(paper.index) == list(CLAIMS)
    assert paper["verdict"].to_dict() == {key: HOLDS for key in CLAIMS}, paper[["value", "note"]].to_string()
    found = findings(table(PAPER_LIKE), models(PAPER_LIKE), "Sines", n_bootstrap=200)
    assert list(found.columns) == list(FINDING_COLUMNS)
    assert list(found["label_set"]) == ["paper"] * len(CLAIMS) + ["all"] * len(CLAIMS)


def test_the_paper_like_values_are_the_hand_computed_ones(paper):
    # a1: the sim ordering is the real one: tau 1 over the 9 labels on both variants (no sysid, no eql)
    assert paper.loc["a1", "value"] == "tau 1.000 over 9 labels" and paper.loc["a1", "low"] == 1.0
    # a2: sysid-ls (real iid rank 11 of 12) is 3.0 / 1.0 x nn-his1's error times SYSID_GROWTH (1, 3, 10):
    # geometric mean 3 x 30^(1/3) = 9.32; 1e-5 of the baseline on sim
    assert paper.loc["a2", "estimate"] == pytest.approx(3 * 30 ** (1 / 3), rel=0.02)
    assert "sysid-ls: sim 1e-05 x baseline" in paper.loc["a2", "value"]
    # b1: 12 real labels x 2 kinds, every one grows 10x per step
    assert paper.loc["b1", "value"] == "24 of 24 series grow significantly, 0 do not, 0 undecided"
    # b2: sysid grows 1000x from p = 1 to 100, the others 100x: log 10 = 2.30
    assert paper.loc["b2", "estimate"] == pytest.approx(np.log(10), abs=0.05)
    # b3: nn-his1, nn-his10, linear-sgd-his1, linear-sgd-his10 are 14-20 % better than with averaging
    assert paper.loc["b3", "value"] == "4 of 4 pairs worse with averaging at p = 1000, 0 undecided"
    # c1, c2: the best label in every resample; d3: nn-his1 vs linear-sgd-his10 reverses, among others
    assert paper.loc["c1", "estimate"] == 1.0 and paper.loc["c1", "value"].startswith("best: nn-his1 (rank 1.00")
    assert paper.loc["c2", "value"].startswith("best: linear-sgd-his10 (rank 1.00")
    # d1: 46 (label, p) cells, transfer / iid 1.35-3.7 (eql 2.7 / 2.0 the lowest)
    assert paper.loc["d1", "value"].startswith("46 of 46 cells significantly above 1.2x")
    assert "min 1.35" in paper.loc["d1", "value"]
    # d2: iid ranks nn 1-4, svgp 9; transfer nn 6-9, svgp 10: +5 x 4 and +1 -> +4.2; rigid: -4 x 4 and -5 -> -4.2
    assert paper.loc["d2", "value"].startswith("flexible +4.20 [+4.20, +4.20]; rigid -4.20 [-4.20, -4.20]")
    assert "nn-his1 < linear-sgd-his10 on iid" not in paper.loc["d3", "note"]   # nn-his1 is better on iid
    assert "linear-sgd-his10 < nn-his1 on transfer" in paper.loc["d3", "note"] or "of 66 label pairs" in \
        paper.loc["d3", "value"]


# ---- each claim: does not hold, inconclusive (not converged), inconclusive (interval) --------------

def _real(label: str, iid: float = 1.0, transfer: float = 1.0, horizons=HORIZONS) -> dict:
    """{p: (iid, transfer)} of a real PAPER_LIKE label, its means multiplied at some horizons."""
    return {p: (a * iid, b * transfer) if p in horizons else (a, b) for p, (a, b) in PAPER_LIKE[("real", label)].items()}


def _with(**entries) -> dict:
    """PAPER_LIKE with real labels replaced: nn_his1=... names ("real", "nn-his1")."""
    out = dict(PAPER_LIKE)
    out.update({("real", name.replace("_", "-")): value for name, value in entries.items()})
    return out


def _reversed_sim() -> dict:
    """PAPER_LIKE with the sim order of the learned labels reversed."""
    learned = [lab for lab in QUALITY if not lab.startswith("sysid-") and lab not in REAL_ONLY]
    out = dict(PAPER_LIKE)
    out.update({("sim", lab): PAPER_LIKE[("sim", mirror)] for lab, mirror in zip(learned, reversed(learned))})
    return out


def _averaging(factor: float) -> dict:
    """PAPER_LIKE with every avg label at p = 1000 at factor x its raw label's error."""
    return _with(**{f"avg_{raw.replace('-', '_')}": {**PAPER_LIKE[("real", f"avg-{raw}")],
                                                      1000: tuple(factor * v for v in PAPER_LIKE[("real", raw)][1000])}
                    for raw in ("nn-his1", "nn-his10", "linear-sgd-his1", "linear-sgd-his10")})


_FLAT_SYSID = {f"sysid_{m}": {p: (q * BASE[p], 3 * q * BASE[p]) for p in (1, 10, 100)}
               for m, q in (("ls", 3.0), ("cad", 3.5))}
# sysid growing 110x from p = 1 to 100 against the others' 100x: near a tie under 20 % noise
_CLOSE_SYSID = {f"sysid_{m}": {p: (q * BASE[p] * g, 3 * q * BASE[p]) for p, g in ((1, 1.0), (10, 1.1 ** 0.5), (100, 1.1))}
                for m, q in (("ls", 3.0), ("cad", 3.5))}
_SAME_ORDER = {label.replace("-", "_"): {p: (a, 3 * a) for p, (a, _) in PAPER_LIKE[("real", label)].items()}
               for label in QUALITY}

# claim: (a table where it does not hold,
#         labels whose models, not converged, decide PAPER_LIKE's verdict,
#         a table on which the deciding interval contains the threshold)
CASES = {
    "a1": (dict(means=_reversed_sim()), ("nn-his10",), dict(means=PAPER_LIKE, noisy={("sim", lab): 1.0 for lab in QUALITY})),
    "a2": (dict(means=_with(sysid_ls={p: (0.9 * BASE[p], 9 * BASE[p]) for p in (1, 10, 100)})), ("nn-his1",),
           dict(means=_with(sysid_ls={p: (2.0 * BASE[p], 9 * BASE[p]) for p in (1, 10, 100)}))),
    "b1": (dict(means=_with(**{lab.replace("-", "_"): {p: (1e-3 / p, 3e-3 / p) for p in HORIZONS}
                               for lab in ("nn-his1", "nn-his10", "avg-nn-his1")})),
           ("nn-his1", "nn-his10", "avg-nn-his1"), dict(means=PAPER_LIKE, noise=1.5)),
    "b2": (dict(means=_with(**_FLAT_SYSID, svgp_his1=_real("svgp-his1", 10.0, 10.0, (100, 1000)))),
           ("sysid-ls", "sysid-cad"), dict(means=_with(**_CLOSE_SYSID), noise=0.2)),
    "b3": (dict(means=_averaging(0.8)), ("avg-nn-his1",), dict(means=_averaging(1.0))),
    "b4": (dict(means=_with(svgp_his1=_real("svgp-his1", 0.4, horizons=(1000,)))), ("nn-his1",),
           dict(means=_with(svgp_his1=_real("svgp-his1", 1.0 / 1.8, horizons=(1000,))), noise=0.1)),
    "c1": (dict(means=_with(eql_his1=_real("eql-his1", 0.4))), ("linear-sgd-his10",),
           dict(means=_with(linear_sgd_his10=_real("linear-sgd-his10", 1.0 / 1.4)), noise=0.1)),
    "c2": (dict(means=_with(nn_his1=_real("nn-his1", transfer=0.5))), ("nn-his1",),
           dict(means=_with(linear_sgd_his1=_real("linear-sgd-his1", transfer=0.7 / 0.75)), noise=0.1)),
    "d1": (dict(means=_with(eql_his1={**PAPER_LIKE[("real", "eql-his1")], 10: (0.02, 0.01)})),
           ("nn-his1", "nn-his10", "avg-nn-his1"),
           dict(means=_with(**{lab.replace("-", "_"): {p: (a, 1.2 * a) for p, (a, _) in PAPER_LIKE[("real", lab)].items()}
                               for lab in QUALITY}))),
    "d2": (dict(means=_with(**{**_SAME_ORDER, "svgp_his1": {p: (a, 3 * 0.5 * BASE[p]) for p, (a, _) in
                                                           PAPER_LIKE[("real", "svgp-his1")].items()}})), ("svgp-his1",),
           dict(means=_with(**_SAME_ORDER), noise=0.3)),
}


@pytest.mark.parametrize("claim", sorted(CASES))
def test_a_claim_fails_on_a_converged_counterexample(claim):
    found = verdicts(**CASES[claim][0])
    assert found.loc[claim, "verdict"] == FAILS, found.loc[claim, ["value", "note"]].to_dict()


@pytest.mark.parametrize("claim", sorted(CASES))
def test_a_claim_decided_by_a_model_not_shown_converged_is_inconclusive(claim):
    found = verdicts(PAPER_LIKE, unconverged=CASES[claim][1])
    assert found.loc[claim, "verdict"] == INCONCLUSIVE, found.loc[claim, ["value", "note"]].to_dict()
    if claim not in ("b1", "b3", "d1"):   # the count claims say "undecided as not shown converged"
        assert "decided with models not shown converged" in found.loc[claim, "note"]
        assert "would be 'holds'" in found.loc[claim, "note"]


@pytest.mark.parametrize("claim", sorted(CASES))
def test_a_claim_whose_interval_contains_the_threshold_is_inconclusive(claim):
    found = verdicts(**CASES[claim][2])
    assert found.loc[claim, "verdict"] == INCONCLUSIVE, found.loc[claim, ["value", "note"]].to_dict()
    assert "not shown converged" not in found.loc[claim, "note"]
    if claim == "d1":   # the note names the cells whose tests decide it: neither side of 1.2x
        assert re.search(r"undecided, the ratio's test clearing 1.2x neither way: \S+ p\d+ \(1\.\d\dx\)",
                         found.loc[claim, "note"]), found.loc[claim, "note"]


def test_d3_fails_on_identical_orderings_and_is_inconclusive_when_only_unconverged_pairs_reverse():
    """d3 holds by a significant reversal and fails only on evidence that the
    orderings agree (tau's interval at or above 0.9)."""
    same = verdicts(_with(**_SAME_ORDER))
    assert same.loc["d3", "verdict"] == FAILS and same.loc["d3", "low"] >= 0.9
    assert same.loc["d3", "value"].startswith("0 of 66 label pairs reverse significantly")
    assert "best: nn-his1 on iid and on transfer;" in same.loc["d3", "value"]
    # only nn-his1 moves: from best on iid to worst learned on transfer
    moved = _with(**{**_SAME_ORDER, "nn_his1": {p: (a, 3 * 2.5 * BASE[p])
                                                for p, (a, _) in PAPER_LIKE[("real", "nn-his1")].items()}})
    alone = verdicts(moved)
    assert alone.loc["d3", "verdict"] == HOLDS and "nn-his1" in alone.loc["d3", "note"]
    blamed = verdicts(moved, unconverged=("nn-his1",))
    assert blamed.loc["d3", "verdict"] == INCONCLUSIVE and "nn-his1" in blamed.loc["d3", "note"]


def test_d3_without_a_reversal_is_inconclusive_unless_the_orderings_are_shown_to_agree():
    """The same true ordering under 30 % rollout noise: no pair reverses
    significantly, but tau's interval reaches below 0.9, so the absence of
    a reversal is not evidence that the orderings agree."""
    noisy = verdicts(_with(**_SAME_ORDER), noise=0.3)
    assert noisy.loc["d3", "value"].startswith("0 of 66 label pairs reverse significantly")
    assert noisy.loc["d3", "low"] < 0.9
    assert noisy.loc["d3", "verdict"] == INCONCLUSIVE
    assert "the orderings are not shown to agree" in noisy.loc["d3", "note"]
    # PAPER_LIKE: nn-his1 best on iid, linear-sgd-his10 (q 0.7) on transfer
    assert "best: nn-his1 on iid, linear-sgd-his10 on transfer (changes)" in verdicts(PAPER_LIKE).loc["d3", "value"]


def test_b2_compares_the_sysid_family_with_each_other_method_not_extremes():
    """sysid-cad grows 100x from p = 1 to 100 like the learners, sysid-ls
    10,000x, and one nn label 300x: extremes (the least-growing sysid label
    against the most-growing other label) would say "does not hold"; the
    family's mean growth, sqrt(100 x 10,000) = 1,000x, against nn's mean over
    its 4 labels, (300 x 100^3)^(1/4) = 132x, holds."""
    means = _with(sysid_cad={p: (3.5 * BASE[p], 3 * 3.5 * BASE[p]) for p in (1, 10, 100)},
                  sysid_ls={p: (3.0 * BASE[p] * g, 3 * 3.0 * BASE[p]) for p, g in ((1, 1), (10, 10), (100, 100))},
                  nn_his1=_real("nn-his1", iid=3.0, horizons=(10, 100, 1000)))
    found = verdicts(means)
    assert found.loc["b2", "verdict"] == HOLDS, found.loc["b2", ["value", "note"]].to_dict()
    assert found.loc["b2", "estimate"] == pytest.approx(np.log(1000) - np.log(300 * 100 ** 3) / 4, abs=0.03)
    assert "fastest other method nn x13" in found.loc["b2", "value"]   # 132, up to the 2 % rollout noise


def test_a_model_that_lost_while_not_converged_leaves_c1_inconclusive():
    """c1 holds on PAPER_LIKE; if the runner-up from another family is not shown
    converged, more training might have made it win."""
    found = verdicts(PAPER_LIKE, unconverged=("linear-sgd-his10",))
    assert found.loc["c1", "verdict"] == INCONCLUSIVE
    found = verdicts(PAPER_LIKE, unconverged=("nn-his10",))          # a loser of the same family decides nothing
    assert found.loc["c1", "verdict"] == HOLDS


def test_unknown_convergence_counts_as_not_shown_converged():
    m = models(PAPER_LIKE)
    m["converged"] = m["converged"].astype(object)
    m.loc[m["label"] == "nn-his1", "converged"] = None
    found = findings(table(PAPER_LIKE), m, "Sines", n_bootstrap=200).set_index(["label_set", "id"])
    assert found.loc[("paper", "c1"), "verdict"] == INCONCLUSIVE


def test_claims_are_not_testable_without_what_they_need():
    real_only = {key: value for key, value in PAPER_LIKE.items() if key[0] == "real" and not key[1].startswith("sysid")}
    found = verdicts(real_only)
    assert found.loc[["a1", "a2", "b2"], "verdict"].tolist() == [UNTESTABLE] * 3
    assert found.loc["a1", "note"] == "needs at least 3 non-sysid labels on both real and sim"


# ---- the label sets ----------------------------------------------------------------------------

def test_the_paper_label_set_decides_and_every_label_is_a_sensitivity_row():
    """The closed-form linear-his10 and an ensemble are beyond the paper: they
    move the sensitivity rows, not the paper's."""
    more = dict(PAPER_LIKE)
    more[("real", "linear-his10")] = {p: (1.45 * BASE[p], 3 * 0.6 * BASE[p]) for p in HORIZONS}   # best on transfer
    more[("real", "nn-ensemble-his10")] = {p: (0.9 * BASE[p], 3 * 1.2 * BASE[p]) for p in HORIZONS}  # best on iid
    found = findings(table(more), models(more), "Sines", n_bootstrap=200).set_index(["label_set", "id"])
    assert found.loc[("paper", "c2"), "value"].startswith("best: linear-sgd-his10")
    assert found.loc[("all", "c2"), "value"].startswith("best: linear-his10")
    assert found.loc[("all", "c2"), "verdict"] == HOLDS          # linear-his10 counts on every label
    assert found.loc[("paper", "c1"), "value"].startswith("best: nn-his1 (")
    assert found.loc[("all", "c1"), "value"].startswith("best: nn-ensemble-his10")
    assert found.loc[("all", "c1"), "verdict"] == HOLDS          # an ensemble of networks is a neural network


def test_rank_table_gives_intervals_and_the_probability_of_being_best():
    ev = Evidence.of(table(PAPER_LIKE), models(PAPER_LIKE), "Sines", n_bootstrap=200)
    ranks = rank_table(ev, "paper").set_index("label")
    assert ranks.loc["nn-his1", ["iid_rank", "iid_low", "iid_high", "p_best_iid"]].tolist() == [1.0, 1.0, 1.0, 1.0]
    assert ranks.loc["linear-sgd-his10", ["transfer_rank", "p_best_transfer"]].tolist() == [1.0, 1.0]
    assert ranks["p_best_iid"].sum() == pytest.approx(1.0)
    # sysid exists at p <= 100 only: 3 horizons x 2 error types
    assert ranks.loc["sysid-ls", "n_groups"] == 6 and ranks.loc["nn-his1", "n_groups"] == 8


def test_gap_table_corrects_across_cells():
    ev = Evidence.of(table(PAPER_LIKE), models(PAPER_LIKE), "Sines", n_bootstrap=50)
    gaps = gap_table(ev, "paper")
    assert len(gaps) == 46
    np.testing.assert_allclose(gaps["p_above_holm"], holm(gaps["p_above"]))
    assert (gaps["p_above_holm"] < 0.05).all() and (gaps["p_below_holm"] == 1.0).all()


def test_findings_are_reproducible():
    df, m = table(PAPER_LIKE, noise=0.2), models(PAPER_LIKE)
    pd.testing.assert_frame_equal(findings(df, m, "Sines", n_bootstrap=100), findings(df, m, "Sines", n_bootstrap=100))


# ---- the tests behind the verdicts ---------------------------------------------------------------

def test_holm_by_hand():
    # sorted 0.005, 0.01, 0.03, 0.04 x 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04 -> monotone 0.02, 0.03, 0.06, 0.06
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])


def test_sign_flip_is_exact_for_nine_rollouts():
    # all 9 positive: only the observed pattern and its mirror reach |mean|: 2 / 512
    assert sign_flip_test(np.ones(9)) == dict(difference=1.0, p_value=2 / 512, exact=True, n_rollouts=9)
    # one of 9 negative, |d| equal: patterns with |sum| >= 7 have at most one sign differing from
    # the observed or its mirror: 2 x (1 + 9) = 20 of 512
    assert sign_flip_test(np.array([1.0] * 8 + [-1.0]))["p_value"] == pytest.approx(20 / 512)
    assert not sign_flip_test(np.ones(20))["exact"]


def test_scaled_mean_test_compares_against_the_factor():
    rng = np.random.default_rng(0)
    iid, transfer = rng.normal(1.0, 0.05, 9), rng.normal(3.0, 0.15, 27)
    above = scaled_mean_test(iid, transfer, 1.2, 999, rng)
    assert above["ratio"] == pytest.approx(transfer.mean() / iid.mean())
    assert above["p_greater"] == pytest.approx(1 / 1000) and above["p_less"] == 1.0
    assert scaled_mean_test(iid, transfer, 5.0, 999, rng)["p_less"] == pytest.approx(1 / 1000)


def _enumerated_sign_flip(d) -> float:
    """The exact sign-flip p in exact arithmetic: the share of the 2^n
    patterns whose |sum| reaches the observed one."""
    import itertools
    from fractions import Fraction

    values = [Fraction(v) for v in d]
    observed = abs(sum(values))
    patterns = list(itertools.product((1, -1), repeat=len(values)))
    return sum(abs(sum(s * v for s, v in zip(signs, values))) >= observed for signs in patterns) / len(patterns)


SIGN_FLIP_DATA = [np.random.default_rng(0).normal(size=9), np.array([1.0] * 8 + [-1.0]), np.ones(9),
                  np.array([0.0, 0.0, 1.5, -2.0, 0.25, 3.0, -0.5]),                  # zeros and ties
                  np.random.default_rng(1).lognormal(size=12) - 1.2,                  # 2^12, the largest exact
                  np.array([2.0, -2.0, 2.0, -2.0, 1.0]), np.array([0.3, -0.1]), np.array([-0.7]),
                  # exactly 0, but not as a float sum; nearly 0: a float mean can miss the observed pattern
                  0.3 * np.array([1.0, 0.5, -1.0, -0.5]), np.array([0.1, 0.2, 0.4, -0.7])]


@pytest.mark.parametrize("d", SIGN_FLIP_DATA, ids=range(len(SIGN_FLIP_DATA)))
def test_the_exact_sign_flip_is_the_enumeration_in_exact_arithmetic(d):
    result = sign_flip_test(d)
    assert result["exact"] and result["n_rollouts"] == d.size
    assert result["p_value"] == pytest.approx(_enumerated_sign_flip(d), rel=0, abs=1e-12)


@pytest.mark.parametrize("d", [[np.inf, 1.0, 2.0], [np.inf, np.inf, 1.0, -2.0], [-np.inf] * 3 + [0.5] * 6,
                               [np.inf, -np.inf, 1.0], [np.nan, 1.0], [np.inf]])
def test_a_diverged_rollouts_sign_flip_is_the_floating_point_enumeration(d):
    """An infinite difference (a diverged rollout): the share of patterns whose
    |sum|, in floating point, reaches the observed one; none reach a NaN."""
    import itertools

    d = np.array(d)
    patterns = np.array(list(itertools.product((1.0, -1.0), repeat=d.size)))
    with np.errstate(invalid="ignore"):
        expected = np.mean(np.abs(patterns @ d) >= abs(d.sum()))
    assert sign_flip_test(d)["p_value"] == expected


def test_the_sampled_sign_flip_counts_random_patterns_by_hand():
    d = np.random.default_rng(2).normal(0.2, 1.0, 20)
    result = sign_flip_test(d, 999, np.random.default_rng(3))
    flips = np.random.default_rng(3).choice([-1.0, 1.0], size=(999, 20))   # the same draws
    reached = np.sum(np.abs((flips * d).mean(axis=1)) >= abs(d.mean()) * (1 - 1e-12))
    assert not result["exact"] and result["p_value"] == (reached + 1) / 1000


def test_kendall_tau_b_is_scipys():
    """To 1e-12 with ties and with all-ties rows (NaN in both)."""
    from scipy import stats

    rng = np.random.default_rng(1)
    a, b = rng.integers(0, 4, size=(200, 8)).astype(float), rng.normal(size=(200, 8))
    a[1], b[2] = np.round(a[1]), np.round(b[2])     # more ties
    a[3], b[5], a[7], b[7] = 1.0, 2.0, 0.0, 0.0     # all ties: tau-b is 0 / 0
    reference = np.array([stats.kendalltau(x, y).statistic for x, y in zip(a, b)])
    ours = kendall_tau_b(a, b)
    assert np.array_equal(np.isnan(ours), np.isnan(reference)) and np.isnan(ours[[3, 5, 7]]).all()
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-12)


def test_reversal_test_is_two_t_tests_by_hand():
    from scipy import stats

    rng = np.random.default_rng(3)
    iid, transfer = np.exp(0.1 * rng.normal(size=(9, 8, 3))), np.exp(0.1 * rng.normal(size=(27, 8, 3)))
    iid[:, :, 0] *= 0.9
    transfer[:, :, 0] *= 1.1
    iid[:, 7, 2] = transfer[:, 7, 2] = np.nan          # label c is absent from the last group
    pairs = {(p["first"], p["second"]): p for p in reversal_test(iid, transfer, list("abc"))}
    for second, index, groups in (("b", 1, slice(0, 8)), ("c", 2, slice(0, 7))):
        d_iid = (np.log(iid[:, groups, 0]) - np.log(iid[:, groups, index])).mean(axis=1)
        d_transfer = (np.log(transfer[:, groups, 0]) - np.log(transfer[:, groups, index])).mean(axis=1)
        less, greater = (stats.ttest_1samp(d_iid, 0, alternative=a).pvalue for a in ("less", "greater"))
        t_less, t_greater = (stats.ttest_1samp(d_transfer, 0, alternative=a).pvalue for a in ("less", "greater"))
        expected = min(1.0, 2 * min(max(less, t_greater), max(greater, t_less)))
        assert pairs[("a", second)]["p_value"] == pytest.approx(expected, rel=1e-9)
        assert pairs[("a", second)]["p_value"] < 0.01


def test_the_one_sided_t_tests_are_scipys_and_a_pair_without_spread_is_certain_or_undecided():
    """_t_one_sided: scipy's ttest_1samp per pair; where a pair has no spread
    (scipy: NaN) its sign decides (p 0 or 1), and no difference gives 0.5."""
    from scipy import stats

    from transdyn.evaluation.inference import _t_one_sided

    rng = np.random.default_rng(3)
    ratios = rng.normal(0.05, 0.2, size=(9, 4, 4))
    ratios[:, 0, 1], ratios[:, 1, 0], ratios[:, 2, 3] = 0.25, -0.25, 0.0
    less, greater = _t_one_sided(ratios)
    for i, j in ((0, 2), (3, 1), (2, 0)):
        assert less[i, j] == pytest.approx(stats.ttest_1samp(ratios[:, i, j], 0, alternative="less").pvalue, rel=1e-12)
        assert greater[i, j] == pytest.approx(stats.ttest_1samp(ratios[:, i, j], 0, alternative="greater").pvalue,
                                              rel=1e-12)
    assert (less[0, 1], greater[0, 1]) == (1.0, 0.0) and (less[1, 0], greater[1, 0]) == (0.0, 1.0)
    assert (less[2, 3], greater[2, 3]) == (0.5, 0.5)


def test_d3_keeps_its_level_and_finds_the_papers_kind_of_swap():
    """The simulation of bench/bench_orderings_test.py: under identical true
    orderings d3 never says "differ" (at most its nominal 5 %, whichever set
    is the noisier), and says "agree" only where the noise lets tau's
    interval stay above 0.9; a 20 % swap of the best label is found and never
    called an agreement."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from bench_orderings_test import SCENARIOS, rates

    found = {name: rates(40, group, shared, swap, 100) for name, group, shared, swap in SCENARIOS}
    for name, group, shared, swap in SCENARIOS:
        if swap:
            assert found[name][FAILS] <= 0.05, name
        else:
            assert found[name][HOLDS] <= 0.05, name
    assert found["identical, group 0.05"][FAILS] >= 0.9          # low noise: the agreement is shown
    assert found["identical, group 0.1"][INCONCLUSIVE] >= 0.9    # labels 2 % apart under 10 % noise: it is not
    assert found["swap 20 %, group 0.1 + shared 0.05"][HOLDS] >= 0.8


def test_report_shows_the_paper_rows_first_then_the_sensitivity_rows(tmp_path):
    from transdyn.reporting.report import write_report

    found = findings(table(PAPER_LIKE), models(PAPER_LIKE, unconverged=("nn-his1",)), "Sines", n_bootstrap=100)
    found.insert(0, "dataset", "Sines")
    context = dict(budget="smoke", data_source="emulator", findings=found, budget_notes={"nn": "20 epochs"},
                   rank_correlation=None)
    text = write_report(tmp_path / "report.html", {}, {}, context).read_text(encoding="utf-8")
    paper_at, all_at = text.index("On the paper&#x27;s methods"), text.index("Sensitivity: every label")
    assert text.index("Findings") < paper_at < all_at < text.rindex("What this budget trims")
    verdict_cells = re.findall(r"<td class='verdict (\w+)'>([^<]+)</td>", text)
    assert len(verdict_cells) == 2 * len(CLAIMS)
    assert {(css, shown) for css, shown in verdict_cells} <= {("holds", HOLDS), ("fails", FAILS),
                                                            ("inconclusive", INCONCLUSIVE),
                                                            ("untestable", UNTESTABLE)}
    # nn-his1, not shown converged, decides c1 (the winner): inconclusive, in yellow
    assert ("inconclusive", INCONCLUSIVE) in verdict_cells and ".inconclusive{background:#fff3cd" in text


def test_the_findings_command_prints_a_runs_table_as_markdown(tmp_path, capsys):
    from transdyn.cli import main

    found = findings(table(PAPER_LIKE), models(PAPER_LIKE), "Sines", n_bootstrap=50)
    found.insert(0, "dataset", "Sines")
    path = tmp_path / "findings.csv"
    found.to_csv(path, index=False)
    assert main(["findings", str(path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 + len(CLAIMS)                 # header, rule, one row per claim of the paper's set
    assert lines[2].startswith("| Sines | a1 | The methods' relative performance") and "| holds |" in lines[2]
    assert "| 1 [1, 1] | holds |" in lines[2]           # tau 1 with a degenerate interval
    assert main(["findings", str(tmp_path / "missing.csv")]) != 0


def test_a2_needs_system_identification_within_one_percent_of_the_baseline_on_sim():
    """a2's "near-perfect on sim": with every sysid label's sim error at 5 %
    of the no-change baseline (above A2_SIM_MAX = 1 %, below 10 %) the claim
    does not hold, whatever its real part says."""
    sim = {("sim", label): {p: (0.05 * 10 * BASE[p], 0.1 * 10 * BASE[p]) for p in PAPER_LIKE[("sim", label)]}
           for label in QUALITY if label.startswith("sysid-")}
    found = verdicts({**PAPER_LIKE, **sim})
    assert found.loc["a2", "verdict"] == FAILS, found.loc["a2", ["value", "note"]].to_dict()
    assert re.search(r"sim 0\.0[45]\d* x baseline", found.loc["a2", "value"]), found.loc["a2", "value"]


def test_a2_s_worse_half_is_strictly_above_the_middle_rank():
    """11 labels: the middle rank is 6, and a2's "rank in the worse half"
    means above it. System identification's best label at exactly rank 6 at
    every p (with sim and ratio parts holding) leaves the claim open."""
    quality = {label: q for label, q in QUALITY.items() if label != "avg-linear-sgd-his1"}
    quality["nn-his1"] = (0.5, 1.2)   # the best learned label: sysid's real error is 2.9 x its
    means = _means(quality)
    # between the 5th (1.4) and 6th (1.5) of the other ten labels' iid errors at every p
    means[("real", "sysid-ls")] = {p: (1.45 * BASE[p], 3 * 1.45 * BASE[p]) for p in (1, 10, 100)}
    found = verdicts(means, noise=0.005)
    value = found.loc["a2", "value"]
    assert "sysid-ls" in value and "rank 6.00 [6.00, 6.00] of 11 (worse half: > 6)" in value, value
    assert found.loc["a2", "verdict"] == INCONCLUSIVE, found.loc["a2", ["value", "note"]].to_dict()
