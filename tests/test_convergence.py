"""Convergence as a measured property: the plateau rule (methods/plateau.py) and what learners report."""

import numpy as np
import pytest

from transdyn.methods import Method
from transdyn.methods.linear import LinearRidge, LinearSGD
from transdyn.methods.plateau import TAIL_TOLERANCE, Plateau
from transdyn.data.windows import Windows, compute_standardization


def _run(plateau: Plateau, losses) -> list:
    steps = []
    for loss in losses:
        steps.append(plateau.observe(loss))
        if steps[-1].stop:
            break
    return steps


def test_plateau_cuts_then_stops_hand_computed():
    # patience 2, two cuts of 0.5: improvements need > 10 % (min_delta 0.1)
    rule = Plateau(patience=2, max_checks=100, lr_factor=0.5, lr_cuts=2, min_delta=0.1)
    losses = [10.0, 8.0, 7.5, 7.4, 6.0, 5.9, 5.8, 5.7, 5.6, 5.5, 5.4]
    steps = _run(rule, losses)
    # 10 best; 8 (-20 %) improves; 7.5 (-6 %) and 7.4 stale -> cut 1 after check 3;
    # 6.0 (-25 % of best 7.4) improves; 5.9, 5.8 stale -> cut 2 after check 6;
    # 5.7, 5.6 stale at the last lr -> stop after check 8
    assert [s.lr_cut for s in steps] == [False, False, False, True, False, False, True, False, False]
    assert rule.cut_at == [3, 6] and len(steps) == 9 and steps[-1].stop
    assert rule.stopped_early and rule.lr_scale == 0.25
    # every new minimum is a snapshot, however small its margin
    assert [s.is_best for s in steps] == [True] * 9
    assert rule.best == 5.6
    out = rule.convergence()
    assert out["converged"] is True and out["checks"] == 9 and out["lr_cuts"] == 2
    assert out["final_lr_scale"] == 0.25 and "early stopping" in out["criterion"]
    # tail over the last 2 checks: best before them 5.8 -> (5.8 - 5.6) / 5.6
    assert out["tail_improvement"] == pytest.approx(0.2 / 5.6)


def test_a_slow_steady_decline_adds_up_to_an_improvement():
    # -0.6 % per check never beats the best by 1 %, but beats the last counted improvement every 2nd check
    rule = Plateau(patience=2, max_checks=9, lr_cuts=0, min_delta=0.01)
    steps = _run(rule, [1.0 * 0.994 ** k for k in range(9)])
    assert not rule.stopped_early and len(steps) == 9 and rule.stale == 0 and rule.anchor == 0.994 ** 8


def test_budget_exhausted_converged_only_on_a_flat_tail():
    still = Plateau(patience=3, max_checks=6, lr_cuts=0, min_delta=0.0)
    _run(still, [6.0, 5.0, 4.0, 3.0, 2.0, 1.0])
    out = still.convergence()
    # best before the last 3 checks: 4.0 -> (4 - 1) / 1 = 300 %
    assert out["converged"] is False and out["tail_improvement"] == pytest.approx(3.0)
    assert "budget exhausted" in out["criterion"]
    flat = Plateau(patience=2, max_checks=5, lr_cuts=0, min_delta=0.0)
    _run(flat, [3.0, 1.0, 0.999, 0.998, 0.997])
    out = flat.convergence()
    # (0.999 - 0.997) / 0.997 = 0.2 % <= 1 %
    assert out["tail_improvement"] == pytest.approx(0.002 / 0.997)
    assert out["converged"] is True and TAIL_TOLERANCE == 0.01 and not flat.stopped_early


def test_short_curves_are_unknown_and_bad_settings_refused():
    rule = Plateau(patience=3, max_checks=2)
    _run(rule, [1.0, 0.5])
    assert rule.convergence()["converged"] is None
    nan = Plateau(patience=1, max_checks=3, lr_cuts=0)
    steps = _run(nan, [np.nan, np.nan, np.nan])
    # a NaN is never an improvement: patience 1 stops at once, but there is no finite loss to judge
    assert steps[-1].stop and not any(s.is_best for s in steps)
    assert nan.convergence()["converged"] is False and "diverged" in nan.convergence()["criterion"]
    for bad in (dict(patience=0), dict(lr_factor=1.0), dict(lr_cuts=-1), dict(min_delta=1.0), dict(max_checks=0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Plateau(**dict(dict(patience=2, max_checks=5), **bad))


def test_learners_report_and_persist_convergence(small_splits, tmp_path):
    obs, act = small_splits["real"]["training"]
    train = Windows(obs, act, 10, 1, False)
    val = Windows(*small_splits["real"]["validation"], 10, 1, False)
    stats = compute_standardization(train)
    closed = LinearRidge().fit(train, val, stats)
    assert closed.convergence_ == dict(converged=True, criterion="closed form", tail_improvement=None)
    # 4 short epochs from zero weights: the loss is still falling fast, the cap ends it
    sgd = LinearSGD(lr=1e-2, max_epochs=4, max_batches_per_epoch=5, patience=2).fit(train, val, stats)
    losses = [e["val_loss"] for e in sgd.training_log_]
    assert len(losses) == 4 and losses[-1] < losses[0]
    assert sgd.convergence_["tail_improvement"] == pytest.approx((min(losses[:2]) - min(losses)) / min(losses))
    assert sgd.convergence_["converged"] is False
    # the kept weights are the best check's: the validation loss of the saved model is the curve's minimum
    rows = np.arange(val.n)
    assert sgd._validation_loss(sgd._validation_set(val, rows[:20000]), sgd.weights_) == pytest.approx(
        min(losses), rel=1e-9) or val.n > 20000
    sgd.save(tmp_path / "m")
    assert Method.load(tmp_path / "m").convergence_ == sgd.convergence_
    # long enough to plateau: early stopping ends it and it counts as converged
    done = LinearSGD(lr=1e-2, max_epochs=400, max_batches_per_epoch=5, patience=3, lr_cuts=1,
                     min_delta=0.01).fit(train, val, stats)
    assert done.convergence_["converged"] is True and done.convergence_["checks"] < 400
    assert done.convergence_["lr_cuts"] == 1
    assert [e["learning_rate"] for e in done.training_log_][-1] == pytest.approx(1e-2 * 0.3)


def _models(rows):
    import pandas as pd

    from transdyn.evaluation.tables import MODEL_COLUMNS

    return pd.DataFrame([dict(dict.fromkeys(MODEL_COLUMNS), **r) for r in rows], columns=list(MODEL_COLUMNS))


def test_convergence_table_joins_the_check_measured_at_the_run_hyperparameters_and_data():
    import pandas as pd

    from transdyn.evaluation.tables import convergence_table, hyperparameters_digest

    models = _models([dict(method="nn", label="nn-his1", converged=True, tail_improvement=0.001),
                      dict(method="nn", label="nn-his10", converged=False, tail_improvement=0.2),
                      dict(method="nn-ensemble", label="nn-ensemble-his10", converged=True),
                      dict(method="svgp", label="svgp-his1", converged=None),
                      dict(method="eql", label="eql-his1", converged=True),
                      dict(method="linear", label="linear-his1", converged=True)])
    nn_hp, svgp_hp, eql_hp = dict(max_epochs=10, patience=3), dict(n_steps=100, patience=2), dict(lr=0.01)
    data = "a1b2c3d4e5f6"
    check = pd.DataFrame([
        dict(method="nn", cell="p1_h1_raw", hyperparameters_digest=hyperparameters_digest(nn_hp), data_digest=data,
             gap=0.02, git_commit="abc"),
        dict(method="nn", cell="p10_h10_raw", hyperparameters_digest=hyperparameters_digest(nn_hp),
             data_digest=data, gap=0.04, git_commit="abc"),
        # measured at other hyper-parameters: not this run's check
        dict(method="nn", cell="p100_h1_avg", hyperparameters_digest="000000000000", data_digest=data, gap=0.5,
             git_commit="old"),
        dict(method="svgp", cell="p1_h1_raw", hyperparameters_digest="111111111111", data_digest=data, gap=0.3,
             git_commit="old"),
        # at the run's hyper-parameters, but on other data (an older emulator): not checked, never a pass
        dict(method="eql", cell="p100_h1_avg", hyperparameters_digest=hyperparameters_digest(eql_hp),
             data_digest="ffffffffffff", gap=0.01, git_commit="old")])
    hyperparameters = {"nn": nn_hp, "nn-ensemble": dict(nn_hp, n_members=5), "svgp": svgp_hp, "eql": eql_hp,
                       "linear": {}}
    table = convergence_table(models, check, hyperparameters, data).set_index("method")
    assert table.loc["nn", ["models", "converged", "not_converged", "unknown"]].tolist() == [2, 1, 1, 0]
    assert table.loc["nn", "check_cells"] == 2 and table.loc["nn", "worst_gap_4x"] == 0.04
    # the ensemble's members are nn fits at nn's settings: nn's check speaks for them
    assert table.loc["nn-ensemble", "check_cells"] == 2 and table.loc["nn-ensemble", "worst_gap_4x"] == 0.04
    assert table.loc["svgp", "check_cells"] == 0 and np.isnan(table.loc["svgp", "worst_gap_4x"])
    assert table.loc["svgp", "unknown"] == 1
    assert table.loc["eql", "check_cells"] == 0 and np.isnan(table.loc["eql", "worst_gap_4x"])
    # a run without a data digest (the real release), or a record without one, matches nothing
    for digest, record in ((None, check), (data, check.drop(columns="data_digest"))):
        assert convergence_table(models, record, hyperparameters, digest)["check_cells"].sum() == 0


def test_the_recording_digest_changes_with_the_emulator_config_and_is_none_off_the_emulator():
    import copy

    from transdyn.core.config import load_config
    from transdyn.data.fingerprint import recording_digest

    config = load_config()
    digest = recording_digest(config)
    assert len(digest) == 12 and digest == recording_digest(copy.deepcopy(config))
    other = copy.deepcopy(config)
    other["emulator"]["effects"]["command_latency"]["ticks"] = 0.25
    assert recording_digest(other) != digest
    unrelated = copy.deepcopy(config)
    unrelated["training"]["seed"] = 1          # not what the data depend on
    assert recording_digest(unrelated) == digest
    real = copy.deepcopy(config)
    real["data"]["source"] = "edmond"
    assert recording_digest(real) is None


def test_the_report_opens_with_a_preview_line_when_a_learner_did_not_converge():
    from transdyn.reporting.report import preview_note

    done = _models([dict(method="nn", label="nn-his1", converged=True), dict(method="linear", label="l", converged=True)])
    assert preview_note(done) is None
    some = _models([dict(method="nn", label="a", converged=True), dict(method="nn", label="b", converged=False),
                    dict(method="svgp", label="c", converged=False), dict(method="linear", label="l", converged=True),
                    # capped before it had enough checks to judge: unknown, not shown converged
                    dict(method="svgp", label="d", converged=None)])
    note = preview_note(some)
    assert note.startswith("Preview: 3 of 5 models are not shown converged (nn 1 of 2, svgp 2 of 2)")
    assert "preview" in note.split(";")[1]


def test_weight_average_is_the_warmed_up_moving_average_hand_computed():
    import torch

    from transdyn.methods._torch import WeightAverage

    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(0.0)
    average = WeightAverage(net, 0.9)
    expected = 0.0
    for t, value in enumerate([1.0, 2.0, 3.0, 4.0], start=1):
        with torch.no_grad():
            net.weight.fill_(value)
        average.update()
        decay = min(0.9, (1 + t) / (10 + t))      # 2/11, 3/12, 4/13, 5/14
        expected = decay * expected + (1 - decay) * value
    assert float(average.average.weight) == pytest.approx(expected, rel=1e-6)
    assert float(net.weight) == 4.0               # the trained net is untouched
    assert WeightAverage(net, None).average is net
    with pytest.raises(ValueError, match="weight_average"):
        WeightAverage(net, 1.0)


def test_nn_trains_until_its_plateau_and_keeps_the_best_averaged_weights(small_splits):
    from transdyn.methods._torch import validation_mse
    from transdyn.methods.nn import NeuralNetwork

    train = Windows(*small_splits["real"]["training"], 10, 1, False)
    val = Windows(*small_splits["real"]["validation"], 10, 1, False)
    stats = compute_standardization(train)
    model = NeuralNetwork(grid=dict(lr=[1e-2], l2=[0.0], layers=[1], units=[16]), batch_size=64, max_epochs=500,
                          max_batches_per_epoch=5, patience=3, lr_cuts=1, min_delta=0.01, weight_average=0.9,
                          device="cpu", cache_mb=64).fit(train, val, stats)
    out, log = model.convergence_, model.training_log_
    assert out["converged"] is True and "early stopping" in out["criterion"] and out["checks"] < 500
    assert out["lr_cuts"] == 1 and len(log) == out["checks"]
    assert sorted({round(e["learning_rate"], 12) for e in log}) == [0.003, 0.01]
    # the saved net is the best check's averaged weights: its validation MSE is the curve's minimum
    rows = np.arange(val.n)
    from transdyn.methods._torch import BatchSource

    kept = validation_mse(model.net_, BatchSource(val, stats, model.device_), rows, stats, model.device_)
    assert kept == pytest.approx(min(e["val_loss"] for e in log), rel=1e-5)


def test_device_selection_on_a_machine_without_a_gpu():
    import torch

    from transdyn.methods._torch import resolve_device
    from transdyn.methods.svgp import tf_device

    assert tf_device("auto", []) == "/CPU:0" and tf_device("cpu", ["gpu0"]) == "/CPU:0"
    assert tf_device("auto", ["gpu0"]) == "/GPU:0" and tf_device("cuda", ["gpu0"]) == "/GPU:0"
    with pytest.raises(ValueError, match="TensorFlow sees no GPU"):
        tf_device("cuda", [])
    with pytest.raises(ValueError, match="device must be one of"):
        tf_device("gpu", [])
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ValueError, match="cuda"):
            resolve_device("cuda")


def test_the_docs_show_the_convergence_record_as_recorded():
    """docs/convergence.md's table of 4x checks is bench_convergence --show of the committed record, not a copy by hand."""
    import sys
    from pathlib import Path

    import pandas as pd

    repo = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(repo / "bench"))
    from bench_convergence import RECORD, record_markdown

    text = (repo / "docs" / "convergence.md").read_text()
    begin, end = "<!-- bench_convergence --show: begin -->\n", "\n<!-- bench_convergence --show: end -->"
    shown = text[text.index(begin) + len(begin):text.index(end)]
    assert shown == record_markdown(pd.read_csv(repo / RECORD))
