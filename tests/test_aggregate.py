"""Stage 7: labels, long table, summaries, ranks, Kendall tau, figures, report."""

import base64
import re

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from transdyn.reporting.figures import ZERO_GID, ZERO_NOTE, draw_figure4, figure4, figure5
from transdyn.evaluation.rankings import average_ranks, rank_correlation
from transdyn.reporting.report import EMULATOR_WARNING, write_report
from transdyn.evaluation.tables import (convergence_table, error_table, model_table, result_tables,
                                        summary_table, transfer_gap, unconverged_models)
from transdyn.core.grid import method_label
from transdyn.evaluation.label_sets import label
from transdyn.evaluation.evaluate import save_errors

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TRANSFER = ("test_transfer_1", "test_transfer_2", "test_transfer_3")

# (method, h, averaging) -> label: A = linear-his1, B = avg-nn-his10, C = sysid-ls
MODELS = {"A": ("linear", 1, False), "B": ("nn", 10, True), "C": ("sysid-ls", 1, False)}

# Mean errors of the real variant, {(label, p): {(kind, error_type): mean}}.
# C (system identification) exists at p = 1 only, like sysid at p = 1000.
REAL = {
    ("A", 1): {("iid", "angle"): 1, ("iid", "velocity"): 2, ("transfer", "angle"): 30, ("transfer", "velocity"): 30},
    ("B", 1): {("iid", "angle"): 2, ("iid", "velocity"): 1, ("transfer", "angle"): 20, ("transfer", "velocity"): 10},
    ("C", 1): {("iid", "angle"): 3, ("iid", "velocity"): 3, ("transfer", "angle"): 10, ("transfer", "velocity"): 20},
    ("A", 10): {("iid", "angle"): 5, ("iid", "velocity"): 1, ("transfer", "angle"): 50, ("transfer", "velocity"): 10},
    ("B", 10): {("iid", "angle"): 5, ("iid", "velocity"): 3, ("transfer", "angle"): 40, ("transfer", "velocity"): 20},
}
# Hand-computed average ranks (angle + velocity; torque must not count):
#   iid:      p=1 angle A1 B2 C3, velocity A2 B1 C3; p=10 angle A1.5 B1.5 (tie), velocity A1 B2
#             A = (1+2+1.5+1)/4 = 1.375, B = (2+1+1.5+2)/4 = 1.625, C = (3+3)/2 = 3
#   transfer: p=1 angle A3 B2 C1, velocity A3 B1 C2; p=10 angle A2 B1, velocity A1 B2
#             A = (3+3+2+1)/4 = 2.25,  B = (2+1+1+2)/4 = 1.5,     C = (1+2)/2 = 1.5
EXPECTED_RANKS = {"linear-his1": (1.375, 2.25), "avg-nn-his10": (1.625, 1.5), "sysid-ls": (3.0, 1.5)}


def _test_block(split: str) -> int:
    """The block of a test split for a model of block 0 (the paper's roles)."""
    return 0 if split == "test_iid" else int(split.rsplit("_", 1)[1])


def _rollouts(kind: str, mean: float) -> dict:
    """Per-split rollout errors with the given pooled mean (2 rollouts per split)."""
    if kind == "iid":
        return {"test_iid": np.array([0.5, 1.5]) * mean}
    return dict(zip(TRANSFER, (np.array([0.5, 0.5]) * mean, np.array([1.0, 1.0]) * mean,
                               np.array([1.5, 1.5]) * mean)))


PAPER_TEST_BLOCKS = {"test_iid": 0, "test_transfer_1": 1, "test_transfer_2": 2, "test_transfer_3": 3}


def _result(variant, name, p, means, special=None):
    """An evaluate_model-like result for one model; torque: A much better in
    iid, so counting torque would change the ranks."""
    method, h, avg = MODELS[name]
    errors = {split: {} for split in ("test_iid",) + TRANSFER}
    for kind in ("iid", "transfer"):
        torque = 1e-3 if (name == "A" and kind == "iid") else 100.0
        for error_type, mean in (("angle", means[(kind, "angle")]), ("velocity", means[(kind, "velocity")]),
                                 ("torque", torque)):
            for split, values in _rollouts(kind, mean).items():
                errors[split][f"mae/{error_type}"] = values
                errors[split][f"mae/baseline_{error_type}"] = np.full(2, 200.0)
    for (split, error_type), values in (special or {}).items():
        errors[split][f"mae/{error_type}"] = np.asarray(values, dtype=float)
    metadata = dict(variant=variant, dataset="Sines", block=0, method=method, p=p, h=h, averaging=avg, stride=1,
                    test_blocks=PAPER_TEST_BLOCKS)
    return dict(errors=errors, metadata=metadata)


# A p=1 transfer angle: pooled mean (10+14+16+20+30+90)/6 = 30, median (16+20)/2 = 18.
SPECIAL = {("test_transfer_1", "angle"): [10, 14], ("test_transfer_2", "angle"): [16, 20],
           ("test_transfer_3", "angle"): [30, 90]}


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    root = tmp_path_factory.mktemp("errors")
    out = []
    for (name, p), means in REAL.items():
        special = SPECIAL if (name, p) == ("A", 1) else None
        out.append(save_errors(root / f"real_{name}_p{p}.npz", _result("real", name, p, means, special)))
    # sim: B diverged on one transfer rollout (inf), so it must rank last there
    for name in ("A", "B"):
        special = {("test_transfer_2", "angle"): [1.0, np.inf]} if name == "B" else None
        out.append(save_errors(root / f"sim_{name}_p1.npz", _result("sim", name, 1, REAL[("C", 1)], special)))
    return out


@pytest.fixture(scope="module")
def table(paths):
    return error_table(paths)


# ---- labels and table ----------------------------------------------------------

@pytest.mark.parametrize("args,expected", [
    (("nn", 10, True), "avg-nn-his10"), (("nn", 1, False), "nn-his1"), (("linear", 1, False), "linear-his1"),
    (("eql", 10, True), "avg-eql-his10"), (("sysid-ls", 1, False), "sysid-ls"), (("sysid-cad", 1, False), "sysid-cad"),
])
def test_label(args, expected):
    assert label(*args) == expected


def test_method_label_single_history():
    """The suffix follows the class's support, not the name: a single-history
    method loses it, whatever it is called; grid alone spells both."""
    assert method_label("sysid-ls", 1, False) == "sysid-ls-his1"
    assert method_label("sysid-ls", 1, False, single_history=True) == "sysid-ls"
    assert method_label("foo", 1, True, single_history=True) == "avg-foo"
    assert label("not-registered", 3, False) == "not-registered-his3"


def test_error_table_long_format(table):
    assert list(table.columns) == ["variant", "dataset", "block", "method", "label", "p", "h", "averaging", "split",
                                   "split_kind", "test_block", "rollout", "metric", "error_type", "error", "baseline"]
    # block 0's models: the paper's test blocks
    assert set(table["block"]) == {0}
    assert dict(table[["split", "test_block"]].drop_duplicates().to_numpy()) == {
        "test_iid": 0, "test_transfer_1": 1, "test_transfer_2": 2, "test_transfer_3": 3}
    assert set(table["metric"]) == {"mae"}
    # 7 models x 4 splits x 2 rollouts x 3 error types
    assert len(table) == 7 * 4 * 2 * 3
    assert set(table["split_kind"]) == {"iid", "transfer"}
    assert set(table.loc[table["split"] == "test_iid", "split_kind"]) == {"iid"}
    assert set(table["label"]) == set(EXPECTED_RANKS)


def test_error_table_refuses_duplicates_and_bad_files(paths, tmp_path):
    with pytest.raises(ValueError, match="both hold"):
        error_table([paths[0], paths[0]])
    bad = _result("real", "A", 1, REAL[("A", 1)])
    del bad["metadata"]["variant"]
    with pytest.raises(KeyError, match="variant"):
        error_table([save_errors(tmp_path / "bad.npz", bad)])


# ---- summaries -------------------------------------------------------------------

def test_summary_pools_transfer_splits(table):
    summary = summary_table(table).set_index(["variant", "label", "p", "split_kind", "error_type"])
    row = summary.loc[("real", "linear-his1", 1, "transfer", "angle")]
    assert row["mean"] == pytest.approx(30.0) and row["median"] == pytest.approx(18.0)
    assert row["n_rollouts"] == 6 and row["baseline_mean"] == pytest.approx(200.0)
    row = summary.loc[("real", "avg-nn-his10", 10, "iid", "velocity")]
    assert row["mean"] == pytest.approx(3.0) and row["n_rollouts"] == 2
    assert np.isinf(summary.loc[("sim", "avg-nn-his10", 1, "transfer", "angle"), "mean"])


def test_transfer_gap(table):
    gap = transfer_gap(table).set_index(["variant", "label", "p", "error_type"])
    row = gap.loc[("real", "linear-his1", 1, "angle")]
    assert (row["iid_mean"], row["transfer_mean"]) == pytest.approx((1.0, 30.0))
    assert (row["gap"], row["ratio"]) == pytest.approx((29.0, 30.0))
    row = gap.loc[("real", "sysid-ls", 1, "velocity")]
    assert (row["gap"], row["ratio"]) == pytest.approx((17.0, 20.0 / 3.0))


# ---- ranks and Kendall tau -----------------------------------------------------------

def test_average_ranks_hand_computed(table):
    ranks = average_ranks(table)
    for label, (iid, transfer) in EXPECTED_RANKS.items():
        assert ranks.loc[label, "iid_rank"] == pytest.approx(iid)
        assert ranks.loc[label, "transfer_rank"] == pytest.approx(transfer)
    assert ranks.loc["sysid-ls", "n_groups"] == 2 and ranks.loc["linear-his1", "n_groups"] == 4
    assert list(ranks.index) == ["linear-his1", "avg-nn-his10", "sysid-ls"]   # sorted by iid rank


def test_diverged_model_ranks_last(table):
    # sim: A and B equal everywhere except B's inf transfer rollout
    ranks = average_ranks(table, variant="sim", error_types=("angle",))
    assert ranks.loc["avg-nn-his10", "transfer_rank"] == 2.0
    assert ranks.loc["linear-his1", "transfer_rank"] == 1.0
    assert ranks.loc["avg-nn-his10", "iid_rank"] == ranks.loc["linear-his1", "iid_rank"] == 1.5


def _simple_table(iid_means, transfer_means, spread=0.01, rng=None):
    """Long table of 4 labels at one p, angle only; rollouts within +-spread
    of the mean (or random around it when rng is given)."""
    rows = []
    for i, (m_iid, m_transfer) in enumerate(zip(iid_means, transfer_means)):
        for split in ("test_iid",) + TRANSFER:
            mean = m_iid if split == "test_iid" else m_transfer
            values = mean * (1 + spread * np.array([-1.0, 1.0]))
            if rng is not None:
                values = mean * rng.lognormal(sigma=spread, size=3)
            for r, value in enumerate(values):
                rows.append(dict(variant="real", dataset="Sines", block=0, method=f"m{i}", label=f"m{i}-his1", p=1, h=1,
                                 averaging=False, split=split, split_kind="iid" if split == "test_iid" else "transfer",
                                 test_block=_test_block(split), rollout=r, metric="mae", error_type="angle",
                                 error=value, baseline=10.0))
    return pd.DataFrame(rows)


@pytest.mark.parametrize("transfer,tau", [((10, 20, 30, 40), 1.0), ((40, 30, 20, 10), -1.0),
                                          ((20, 10, 30, 40), 2.0 / 3.0)])
def test_kendall_tau_hand_orderings(transfer, tau):
    # one swap of 4: 5 concordant, 1 discordant pair -> (5 - 1) / 6 = 2/3
    corr = rank_correlation(_simple_table((1, 2, 3, 4), transfer), n_bootstrap=200, error_types=("angle",))
    assert corr["tau"] == pytest.approx(tau)
    # rollouts within 1 % of well separated means: every resample keeps the order
    assert corr["low"] <= corr["tau"] <= corr["high"]
    assert corr["low"] == pytest.approx(tau) and corr["high"] == pytest.approx(tau)
    assert corr["n_labels"] == 4


def test_kendall_tau_on_hand_table(table):
    corr = rank_correlation(table, n_bootstrap=100)
    # A-B and A-C discordant, B-C tied in transfer: tau_b = -2 / sqrt(3 * 2)
    assert corr["tau"] == pytest.approx(-2 / np.sqrt(6))
    assert corr["low"] <= corr["high"]


def test_bootstrap_is_seeded():
    noisy = _simple_table((1, 1.2, 1.4, 1.6), (2, 1.5, 1.8, 1.7), spread=0.3, rng=np.random.default_rng(1))
    a = rank_correlation(noisy, n_bootstrap=300, seed=5, error_types=("angle",))
    b = rank_correlation(noisy, n_bootstrap=300, seed=5, error_types=("angle",))
    c = rank_correlation(noisy, n_bootstrap=300, seed=6, error_types=("angle",))
    assert a == b
    assert a["low"] < a["high"]          # noisy rollouts: a real interval
    # the seed drives only the bootstrap: the point estimate stays
    assert c["tau"] == a["tau"]


def test_bootstrap_seed_changes_the_interval_only():
    # 8 noisy labels: a fine grid of tau values, so the percentile interval
    # moves with the resamples (with 4 labels both seeds land on the same grid points)
    noisy = _simple_table((1, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.4), (2, 1.5, 1.8, 1.7, 2.6, 2.1, 2.3, 2.0),
                          spread=0.3, rng=np.random.default_rng(1))
    a = rank_correlation(noisy, n_bootstrap=300, seed=5, error_types=("angle",))
    c = rank_correlation(noisy, n_bootstrap=300, seed=6, error_types=("angle",))
    assert a["tau"] == c["tau"] and a["p_value"] == c["p_value"]
    assert (a["low"], a["high"]) != (c["low"], c["high"])


# ---- figures and report ----------------------------------------------------------------

@pytest.fixture(scope="module")
def figures(table, tmp_path_factory):
    root = tmp_path_factory.mktemp("figures")
    return {"Figure 4": figure4(table, root / "figure4.png", "budget smoke, data: emulator"),
            "Figure 5": figure5(average_ranks(table), root / "figure5.png", "budget smoke, data: emulator")}


def _zero_fit_table():
    """Angle errors at p = 1: sysid-cad exactly 0 on sim (its own twin), every
    other (variant, label, kind) between 1e-3 and 1e-2 rad; baseline 0.05."""
    rows = []
    for variant in ("real", "sim"):
        for i, label in enumerate(("linear-his1", "nn-his1", "sysid-cad")):
            for split in ("test_iid",) + TRANSFER:
                values = np.array([1e-3, 1e-2]) * (1 + 0.1 * i)
                if (variant, label) == ("sim", "sysid-cad"):
                    values = np.zeros(2)
                for r, value in enumerate(values):
                    rows.append(dict(variant=variant, dataset="Sines", block=0, method=label.split("-his")[0], label=label,
                                     p=1, h=1, averaging=False, split=split,
                                     split_kind="iid" if split == "test_iid" else "transfer", rollout=r,
                                     test_block=_test_block(split), metric="mae", error_type="angle", error=value,
                                     baseline=0.05))
    return pd.DataFrame(rows)


def test_figure4_marks_exact_zeros_below_a_readable_axis():
    fig = draw_figure4(_zero_fit_table(), "test")
    real, sim = fig.axes[:2]
    for ax in (real, sim):   # one range per row, from nonzero errors and baselines only
        low, high = ax.get_ylim()
        assert low == pytest.approx(1e-3 / 1.5) and high == pytest.approx(0.05 * 1.5)
        assert low > 1e-6
    zero_marks = [line for line in sim.lines if line.get_gid() == ZERO_GID]
    assert sorted(x for line in zero_marks for x in line.get_xdata()) == pytest.approx([1.8, 2.2])  # label 2
    assert [line for line in real.lines if line.get_gid() == ZERO_GID] == []
    # boxes: 3 labels x 2 kinds on real, the zero label's 2 left out on sim
    assert (len(real.patches), len(sim.patches)) == (6, 4)
    assert ZERO_NOTE in fig._suptitle.get_text()
    plt.close(fig)


def test_figure4_without_zeros_has_no_zero_note(table):
    fig = draw_figure4(table, "test")
    assert ZERO_NOTE not in fig._suptitle.get_text()
    assert not [line for ax in fig.axes for line in ax.lines if line.get_gid() == ZERO_GID]
    plt.close(fig)


def _renamed(df: pd.DataFrame, n_labels: int) -> pd.DataFrame:
    """df's rows repeated under n_labels long labels ("a-long-method-name-his<k>")."""
    first = df[df["label"] == df["label"].iloc[0]]
    return pd.concat([first.assign(label=f"a-long-method-name-his{k}") for k in range(n_labels)])


def test_figure4_has_one_readable_panel_per_horizon_and_variant(table):
    fig = draw_figure4(table, "test")
    # the table: p = 1 and 10, real and sim: four full-width panels, stacked horizon by horizon
    assert [ax.get_title(loc="left") for ax in fig.axes[:4]] == [
        "p = 1, real data", "p = 1, sim data", "p = 10, real data", "p = 10, sim data"]
    assert {ax.get_subplotspec().get_geometry()[:2] for ax in fig.axes[:4]} == {(4, 1)}
    short = fig.axes[0].get_xticklabels()
    assert [t.get_text() for t in short] == ["avg-nn-his10", "linear-his1", "sysid-ls"]
    assert all(t.get_fontsize() >= 10 for t in short)
    assert {t.get_rotation() for t in short} == {60}          # 12 characters: wider than a slot
    narrow = fig.get_size_inches()
    plt.close(fig)
    wide = draw_figure4(_renamed(table, 20), "test")
    # 20 labels: the figure widens to keep ~0.6 in per label; the labels stay rotated and large
    assert wide.get_size_inches()[0] >= 0.6 * 20 > narrow[0]
    assert all(t.get_rotation() == 60 and t.get_fontsize() >= 10 for t in wide.axes[0].get_xticklabels())
    plt.close(wide)
    few = table[table["label"] == "sysid-ls"].assign(label="ls")
    fig = draw_figure4(few, "test")
    assert {t.get_rotation() for t in fig.axes[0].get_xticklabels()} == {0}   # short labels: horizontal
    plt.close(fig)


def test_figures_are_png(figures):
    for path in figures.values():
        assert path.read_bytes().startswith(PNG_MAGIC)
        assert [p.name for p in path.parent.iterdir() if p.name.startswith(".")] == []   # no temp left


def _report(tmp_path, table, figures, source):
    corr = rank_correlation(table, n_bootstrap=50)
    context = dict(budget="smoke", data_source=source, budget_notes={"nn": "20 epochs instead of 1000"},
                   rank_correlation=corr, mlflow_links=[("real/Sines/b0/linear/p1_h1_raw", "http://mlflow.local/runs/abc")],
                   timings=pd.DataFrame({"rule": ["train_linear"], "seconds": [1.5]}))
    path = write_report(tmp_path / f"report_{source}.html", {"summary": summary_table(table)}, figures, context)
    return path.read_text(encoding="utf-8"), corr


def test_report_is_self_contained(table, figures, tmp_path):
    text, corr = _report(tmp_path, table, figures, "emulator")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert EMULATOR_WARNING in text
    assert f"{corr['tau']:.3f}" in text and "20 epochs instead of 1000" in text
    assert 'href="http://mlflow.local/runs/abc"' in text and "train_linear" in text
    images = re.findall(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(images) == 2
    assert base64.b64decode(images[0]) == figures["Figure 4"].read_bytes()


def test_report_without_emulator_has_no_warning(table, figures, tmp_path):
    text, _ = _report(tmp_path, table, figures, "edmond")
    assert EMULATOR_WARNING not in text and "edmond" in text


# ---- the model table ----------------------------------------------------------------------


def test_model_table_reads_convergence_and_tolerates_its_absence(tmp_path):
    unconverged = _result("real", "B", 1, REAL[("B", 1)])
    unconverged["metadata"].update(convergence=dict(converged=False, criterion="validation still improving",
                                                   tail_improvement=0.25), validation_score=0.5, fit_seconds=3.0)
    old = _result("real", "A", 1, REAL[("A", 1)])   # a method that gives no convergence verdict
    closed = _result("real", "C", 1, REAL[("C", 1)])
    closed["metadata"]["convergence"] = dict(converged=True, criterion="closed form", tail_improvement=None)
    paths = [save_errors(tmp_path / f"{name}.npz", result)
             for name, result in (("B", unconverged), ("A", old), ("C", closed))]
    models = model_table(paths)
    assert list(models.columns) == ["variant", "dataset", "block", "method", "label", "p", "h", "averaging", "converged",
                                    "tail_improvement", "criterion", "validation_score", "fit_seconds",
                                    "predict_us_per_window", "n_parameters", "model_bytes", "train_peak_rss_mb"]
    summary = convergence_table(models).set_index("method")
    models = models.set_index("label")
    assert models.loc["avg-nn-his10", "converged"] is False
    assert models.loc["avg-nn-his10", "tail_improvement"] == pytest.approx(0.25)
    assert models.loc["avg-nn-his10", "validation_score"] == pytest.approx(0.5)
    assert models.loc["linear-his1", "converged"] is None and models.loc["linear-his1", "criterion"] is None
    assert pd.isna(models.loc["linear-his1", "fit_seconds"])
    assert models.loc["sysid-ls", "converged"] is True
    assert summary.loc["nn"].tolist() == [1, 0, 1, 0, pytest.approx(0.25)]
    assert summary.loc["linear", ["models", "converged", "not_converged", "unknown"]].tolist() == [1, 0, 0, 1]
    assert summary.loc["sysid-ls", ["converged", "unknown"]].tolist() == [1, 0]
    # the report's one-pass loader gives the same two tables
    both = result_tables(paths)
    pd.testing.assert_frame_equal(both[0], error_table(paths))
    pd.testing.assert_frame_equal(both[1], model_table(paths))
    # only the unconverged model is listed (unknown and converged ones are not), with its cell and tail
    listed = unconverged_models(model_table(paths))
    assert listed[["method", "p", "h", "averaging"]].values.tolist() == [["nn", 1, 10, True]]
    assert listed.loc[0, "tail_improvement"] == pytest.approx(0.25)
