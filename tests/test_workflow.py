"""The Snakemake workflow for real: lint, dry runs, config validation, and
the smoke config's data stages end to end (in a temporary directory)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from smoke_run import SMOKE, snakemake  # tests/ is on pytest's sys.path
from transdyn.reporting import outputs as declared
from test_registry import _expected_model_count

from transdyn.core.config import load_config
from transdyn.data.recordings import load_recording, observations_actions
from transdyn.data.splits import SPLITS
from transdyn.data.windows import Standardization
from transdyn.reporting import outputs

pytestmark = pytest.mark.workflow


def test_lint_is_clean():
    proc = snakemake("--lint", check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_dry_run_lists_every_data_stage(tmp_path):
    out = snakemake("-n", "--directory", str(tmp_path)).stdout
    for rule in ("acquire", "twin", "split", "normalize", "data_figures"):
        assert f"rule {rule}:" in out, rule
    # 2 datasets recorded, their twins, 4 split jobs, 2 normalization jobs (Sines real/sim)
    counts = dict(re.findall(r"^(\w+)\s+(\d+)$", out, flags=re.M))
    assert counts["acquire"] == "2" and counts["twin"] == "2" and counts["split"] == "4"
    assert counts["normalize"] == "2" and counts["data_figures"] == "1"


@pytest.mark.parametrize(
    "overlay,message",
    [
        ({"emulatr": {"seed": 1}}, "'emulatr' was unexpected"),
        ({"data": {"source": "ftp"}}, "'ftp' is not one of ['emulator', 'edmond', 'local']"),
        ({"layout": {"n_test": 0}}, "0 is less than the minimum of 1"),
        ({"benchmark": {"horizons": [1, 7]}}, "7 is not one of [1, 10, 100, 1000]"),
        # a method asked for a setting it does not support
        ({"methods": {"sysid-ls": {"histories": [1, 10]}}}, "methods.sysid-ls.histories"),
        ({"methods": {"eql": {"averaging": [False]}}}, "methods.eql.averaging"),
        ({"methods": {"no-such-method": {"variants": ["real"], "hyperparameters": {}}}}, "no-such-method"),
    ],
)
def test_bad_config_is_refused_before_any_job(tmp_path, overlay, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(overlay))
    # a real run (not -n): refused at start, so no job ran and no output exists
    proc = snakemake("-j1", "--configfile", str(bad), "--directory", str(tmp_path), check=False)
    assert proc.returncode != 0
    assert message in proc.stdout + proc.stderr
    assert not (tmp_path / "results").exists() and "Building DAG" not in proc.stdout + proc.stderr


# smoke_data: the whole smoke DAG, once per session (conftest.py)


def test_smoke_data_stages_write_release_format(smoke_data):
    layout = yaml.safe_load(SMOKE.read_text())["layout"]
    n_rollouts = 4 * (layout["n_test"] + layout["n_validation"] + layout["n_training"])
    for variant in ("real", "sim"):
        for dataset in ("Sines", "GPs"):
            arrays = load_recording(smoke_data / f"results/emulator/data/{variant}/{dataset}_full.npz")
            assert arrays["measured_angles"].shape == (n_rollouts, layout["n_steps_recorded"], 3)
            for split in SPLITS:
                part = load_recording(smoke_data / f"results/emulator/data/{variant}/splits/{dataset}_{split}.npz")
                steps = layout["n_steps_recorded"] - layout["n_prefix"]
                expected = layout["n_training"] if split == "training" else (
                    layout["n_validation"] if split == "validation" else layout["n_test"])
                assert part["measured_angles"].shape == (expected, steps, 3)


def test_smoke_normalization_and_figures(smoke_data):
    data = smoke_data / "results/emulator/data/real"
    stats = Standardization.load(data / "normalization/Sines_b0_p10_h1_raw.npz")
    assert stats.input_mean.shape == (1 * 12 + 9 * 3,)
    # inputs at (p, h) = (10, 1): [u_t (3), y_t (9), u_{t+1} .. u_{t+9} (27)], so each block's
    # statistics are the training split's channel statistics, up to the windows' edges
    observations, actions = observations_actions(load_recording(data / "splits/Sines_training.npz"))
    expected_mean = np.concatenate([actions.mean((0, 1)), observations.mean((0, 1)), np.tile(actions.mean((0, 1)), 9)])
    expected_std = np.concatenate([actions.std((0, 1)), observations.std((0, 1)), np.tile(actions.std((0, 1)), 9)])
    np.testing.assert_allclose(stats.input_mean, expected_mean, atol=0.02 * expected_std.max())
    np.testing.assert_allclose(stats.input_std, expected_std, rtol=0.05)
    for name in ("figure2_Sines.png", "twin_overlay_Sines.png"):
        png = smoke_data / "results/emulator/figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    for rule in ("acquire", "twin", "split", "normalize", "data_figures"):
        assert any((smoke_data / "results/emulator/logs" / rule).iterdir()), rule
        assert any((smoke_data / "results/emulator/benchmarks" / rule).iterdir()), rule


#: error-level lines of TensorFlow's C++ and absl logs (glog "E1223 ..." / "E0000 ...", "... E external/...")
TF_ERROR_LINE = re.compile(r"^E\d{4} |^\S+ \S+: E |failed call to cuInit")


def test_a_clean_smoke_run_logs_no_line_at_error_level(smoke_data):
    """Neither the terminal (every job's stderr) nor a job log of the smoke
    run holds an error-level line: TensorFlow's CUDA probing on a machine
    without a GPU is silenced (svgp.import_tensorflow)."""
    from smoke_run import SNAKEMAKE_LOG

    terminal = (smoke_data / SNAKEMAKE_LOG).read_text(encoding="utf-8")
    assert "steps (100%) done" in terminal
    assert [line for line in terminal.splitlines() if TF_ERROR_LINE.search(line)] == []
    logs = sorted((smoke_data / "results/emulator/logs").rglob("*.log"))
    assert any("train_svgp" in str(path) for path in logs)
    assert [f"{path.name}: {line}" for path in logs for line in path.read_text(encoding="utf-8").splitlines()
            if " ERROR " in line or " CRITICAL " in line or TF_ERROR_LINE.search(line)] == []


def _expected_models() -> list[str]:
    """Model keys the smoke config must produce, from the library's own grid."""
    from transdyn.core.config import load_config
    from transdyn.plan import model_keys

    return sorted(key.path for key in model_keys(load_config(SMOKE)))


def _expected_errors() -> list[str]:
    """Keys of every errors file (and MLflow run): the models' and the
    recursive rollouts' of every one-step model."""
    from transdyn.plan import recursive_keys

    return sorted(_expected_models() + [key.path for key, _ in recursive_keys(load_config(SMOKE))])


def _method(key: str) -> str:
    """The method of a key {variant}/{dataset}/b{block}/{method}/{cell}."""
    return key.split("/")[3]


def _model_runs(workdir: Path) -> dict:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{workdir}/results/mlflow/mlflow.db")
    experiment = client.get_experiment_by_name("transdyn-emulator-Sines")
    runs = client.search_runs([experiment.experiment_id], max_results=5000)
    return runs, client


def test_smoke_every_model_evaluated_and_reported(smoke_data):
    expected = _expected_models()
    # counted from the smoke config's grid, each method's config entry and support (not a number that
    # breaks on any config edit): 4 cells x 2 variants x 4 learners, 2 eql, 3 sysid x 2 x 2 today
    assert len(expected) == _expected_model_count(load_config(SMOKE))
    for key in expected:
        assert (smoke_data / "results/emulator/models" / key / "method.json").exists(), key
        assert (smoke_data / "results/emulator/errors" / f"{key}.npz").exists(), key
    # every declared output of the aggregate and data_figures rules, figures as PNGs, tables with rows
    for rule in ("aggregate", "data_figures"):
        for output in outputs.of_rule(rule):
            key = output.key
            for path in map(Path, output.file_list(smoke_data / "results/emulator", ["Sines"])):
                if path.suffix == ".png":
                    assert path.read_bytes()[:4] == b"\x89PNG", key
                elif path.suffix == ".csv" and key != "diverged":   # smoke: no rollout diverges
                    assert len(path.read_text().splitlines()) > 1, key
                else:
                    assert path.stat().st_size > 0, key
    html = (smoke_data / "results/emulator/report.html").read_text()
    assert "lab emulator" in html and "data:image/png;base64," in html


def test_smoke_mlflow_has_one_run_per_model(smoke_data):
    runs, client = _model_runs(smoke_data)
    model_runs = [r for r in runs if r.data.tags.get("transdyn.run_type") == "model"]
    keys = sorted(r.data.tags["transdyn.key"] for r in model_runs)
    assert keys == _expected_errors()  # none lost, none duplicated
    for run in model_runs:
        assert run.info.status == "FINISHED"
        assert "test_iid.mae.angle" in run.data.metrics and "validation_score" in run.data.metrics
        assert run.data.params["data_source"] == "emulator"
        # the training seed: the config's (recursive rollouts: their one-step model's)
        assert run.data.params["seed"] == str(load_config(SMOKE)["training"]["seed"])
        # Duration spans training and evaluation: at least the fit, plus the evaluation
        duration_s = (run.info.end_time - run.info.start_time) / 1000
        metrics = run.data.metrics
        assert duration_s >= metrics["fit_seconds"] + metrics["evaluate_seconds"] - 0.002, (duration_s, metrics)
        contexts = {t.value for i in run.inputs.dataset_inputs for t in i.tags if t.key == "mlflow.data.context"}
        block = int(run.data.params["train_block"])
        assert contexts == {"training", "validation", "test_iid"} | {f"test_transfer_{k}" for k in range(4)
                                                                     if k != block}, run.info.run_name
        assert run.data.tags["train_block"] == f"b{block}" and run.info.run_name.endswith(f" b{block}")
        # MLflow's own tags: the rule that made it, the commit, the user, a description naming the cell
        tags = run.data.tags
        assert tags["mlflow.source.name"].startswith("workflow/rules/evaluate.smk: rule ")
        assert re.fullmatch(r"[0-9a-f]{40}", tags["mlflow.source.git.commit"]) and tags["mlflow.user"]
        assert tags["mlflow.note.content"].startswith(f"{run.data.params['method']} at horizon p = ")
        assert metrics["iid.angle"] == metrics["test_iid.mae.angle"]
        if run.data.params["method"] in ("nn", "linear-sgd"):   # one grid candidate: one curve, a step per epoch
            curve = client.get_metric_history(run.info.run_id, "training.val_loss")
            assert len(curve) >= 2 and sorted(m.step for m in curve) == list(range(len(curve))), run.info.run_name
        names = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"model", "errors", "training_log"} <= names, names
        [output] = run.outputs.model_outputs    # the MLflow 3 logged model, the pyfunc
        logged = client.get_logged_model(output.model_id)
        assert logged.source_run_id == run.info.run_id and str(logged.status) == "READY"
        assert logged.name == run.info.run_name.replace(" · ", "-").replace(" ", "-"), (logged.name, run.info.run_name)
    [report] = [r for r in runs if r.data.tags.get("transdyn.run_type") == "report"]
    # every figure the aggregate rule declares reaches the report run (outputs.py, read by track_report)
    figures = {a.path for a in client.list_artifacts(report.info.run_id, "figures/Sines")}
    assert figures == {f"figures/Sines/{output.key}" for output in declared.figures()}, figures


def test_smoke_rerun_of_one_method_replaces_only_its_runs(smoke_data):
    before = {r.data.tags["transdyn.key"]: r.info.run_id for r in _model_runs(smoke_data)[0]
              if r.data.tags.get("transdyn.run_type") == "model"}
    proc = snakemake("-j2", "--configfile", str(SMOKE), "--directory", str(smoke_data), "-R", "train_eql")
    said = proc.stdout + proc.stderr
    assert "rule train_nn:" not in said and "rule train_linear:" not in said and "rule train_eql:" in said
    after = {r.data.tags["transdyn.key"]: r.info.run_id for r in _model_runs(smoke_data)[0]
             if r.data.tags.get("transdyn.run_type") == "model"}
    assert sorted(after) == sorted(before)
    for key in before:
        changed = before[key] != after[key]
        assert changed == (_method(key) in ("eql", "rec-eql")), key   # its rollouts too


def test_smoke_rerun_has_nothing_to_do(smoke_data):
    out = snakemake("-n", "--configfile", str(SMOKE), "--directory", str(smoke_data)).stdout
    assert "Nothing to be done" in out


def _planned_jobs(smoke_data: Path, tmp_path: Path, overlay: dict) -> dict[str, int]:
    """{rule: job count} a dry run plans after editing the config by overlay."""
    edit = tmp_path / "edit.yaml"
    edit.write_text(yaml.safe_dump(overlay))
    out = snakemake("-n", "--configfile", str(SMOKE), str(edit), "--directory", str(smoke_data)).stdout
    counts = {rule: int(n) for rule, n in re.findall(r"^(\w+)\s+(\d+)$", out, flags=re.M)}
    counts.pop("total", None)
    return counts


def test_editing_one_methods_hyperparameters_reruns_only_that_method(smoke_data, tmp_path):
    counts = _planned_jobs(smoke_data, tmp_path, {"methods": {"nn": {"hyperparameters": {"max_epochs": 9}}}})
    # nn-ensemble took the nn model of its cell over as member 0 (configured alike); now the two
    # differ, so it trains its own member 0 and reruns too
    methods = ("nn", "nn-ensemble")
    n_nn = sum(_method(key) == "nn" for key in _expected_models())
    n_ensemble = sum(_method(key) == "nn-ensemble" for key in _expected_models())
    n_rollouts = sum(_method(key) in methods and "/p1_" in key for key in _expected_models())   # one per one-step model
    assert n_ensemble > 0
    assert counts == {"train_nn": n_nn, "train_nn_ensemble": n_ensemble, "evaluate": n_nn + n_ensemble,
                      "rollout": n_rollouts, "track": 1, "aggregate": 1, "all": 1}


def test_editing_the_data_config_reruns_the_data_stages_and_everything_downstream(smoke_data, tmp_path):
    counts = _planned_jobs(smoke_data, tmp_path, {"emulator": {"seed": 7}})
    models = _expected_models()
    blocks = load_config(SMOKE)["benchmark"]["train_blocks"]
    assert counts["acquire"] == 2 and counts["twin"] == 2 and counts["split"] == 4 and counts["manifest"] == 1
    # normalization per (Sines real/sim, training block); a rotation block's splits per (variant, dataset)
    assert counts["normalize"] == 2 * len(blocks) and counts["split_block"] == 4 * (len(blocks) - 1)
    assert counts["data_figures"] == 1
    for method in {_method(key) for key in models}:
        rule = "train_" + method.replace("-", "_")
        assert counts[rule] == sum(_method(key) == method for key in models), rule
    assert counts["evaluate"] == len(models) and counts["track"] == 1 and counts["aggregate"] == 1
    assert counts["rollout"] == sum("/p1_" in key for key in models)


def test_cli_checks_a_recording(smoke_data, tmp_path):
    cli = str(Path(sys.executable).with_name("transdyn"))
    good = smoke_data / "results/emulator/data/real/Sines_full.npz"
    proc = subprocess.run([cli, "check", str(good), "--configfile", str(SMOKE)], capture_output=True, text=True)
    assert proc.returncode == 0 and "valid release-format recording, 24 rollouts x 2600 steps" in proc.stdout
    bad = tmp_path / "Sines_full.npz"
    bad.write_bytes(good.read_bytes()[:1000])
    proc = subprocess.run([cli, "check", str(bad)], capture_output=True, text=True)
    assert proc.returncode == 1 and "Sines_full.npz" in proc.stderr


def test_smoke_shift_measured_and_reported(smoke_data):
    """rule shift: one row per (cell, test split) for each variant; aggregate
    pairs every model's per-split error with it, draws the figure and puts
    the growth table in the report."""
    import pandas as pd

    config = load_config(SMOKE)
    bench = config["benchmark"]
    n_cells = len(bench["horizons"]) * len(bench["histories"]) * len(bench["averaging"])
    for variant, block in ((v, b) for v in bench["variants"] for b in bench["train_blocks"]):
        measured = pd.read_csv(smoke_data / f"results/emulator/shift/{variant}_Sines_b{block}.csv")
        assert len(measured) == n_cells * 4 and measured["mmd2"].notna().all(), variant
        assert measured["p_value"].between(0, 1).all() and (measured["n_permutations"] == 50).all()
        # every (training block, test block) pair: the block's own test set is its iid one
        assert (measured["block"] == block).all() and set(measured["test_block"]) == {0, 1, 2, 3}
        assert (measured.loc[measured["split"] == "test_iid", "test_block"] == block).all()
    table = pd.read_csv(smoke_data / "results/emulator/tables/shift.csv")
    assert len(table) == 4 * len(_expected_errors()) and table["mmd2"].notna().all()
    iid = table[table["split"] == "test_iid"]
    # 1 on test_iid, undefined (0 / 0) where a model is exact there (sysid-cad on its own twin)
    np.testing.assert_allclose(iid.loc[iid["iid_error"] > 0, "ratio"], 1.0)
    assert iid.loc[iid["iid_error"] == 0, "method"].isin(["sysid-cad", "rec-sysid-cad"]).all()
    assert (smoke_data / "results/emulator/figures/shift_Sines.png").read_bytes()[:4] == b"\x89PNG"
    assert "Error growth with covariate shift" in (smoke_data / "results/emulator/report.html").read_text()


def test_smoke_cost_of_every_model(smoke_data):
    """Each model's cost in the cost table (and the Pareto figure and report):
    fit and prediction time, parameters (sysid-cad: none), bytes, peak RSS."""
    import pandas as pd

    cost = pd.read_csv(smoke_data / "results/emulator/tables/cost.csv")
    assert len(cost) == len(_expected_errors())
    assert (cost["predict_us_per_window"] > 0).all() and (cost["model_bytes"] > 0).all()
    assert (cost["train_peak_rss_mb"] > 50).all() and (cost["fit_seconds"] > 0).all()
    fixed = cost["method"].isin(["sysid-cad", "rec-sysid-cad"])   # the CAD model fits nothing
    assert (cost.loc[fixed, "n_parameters"] == 0).all() and (cost.loc[~fixed, "n_parameters"] > 0).all()
    assert cost["iid_error"].notna().all() and cost["transfer_error"].notna().all()
    assert (smoke_data / "results/emulator/figures/cost_Sines.png").read_bytes()[:4] == b"\x89PNG"
    assert "Cost per model" in (smoke_data / "results/emulator/report.html").read_text()


def test_smoke_rotation_trains_each_block_on_its_own_rollouts(smoke_data):
    """The smoke config rotates over blocks 0 and 3. A block-3 model's run
    names training_b3, whose rollouts are block 3's training rollouts of the
    _full recording (values equal, not only indices); its normalization is
    that split's; its test roles name the right blocks; and the rotation
    summary ranks both blocks."""
    import json

    import pandas as pd

    from transdyn.data.recordings import load_metadata
    from transdyn.core.layout import block_size
    from transdyn.data.splits import split_indices
    from transdyn.evaluation.evaluate import load_errors

    root, layout = smoke_data / "results/emulator", load_config(SMOKE)["layout"]
    record = json.loads((root / "errors/real/Sines/b3/linear/p10_h1_raw.record.json").read_text())
    training = Path(record["data"]["training"])
    assert training.name == "Sines_training_b3.npz" and Path(record["data"]["validation"]).name == "Sines_validation_b3.npz"
    expected = split_indices(layout, (3,))["training_b3"]
    assert list(expected) == [3 * block_size(layout) + layout["n_test"] + layout["n_validation"] + i
                              for i in range(layout["n_training"])]
    part = load_recording(smoke_data / training)
    assert load_metadata(smoke_data / training)["rollouts"] == expected.tolist()
    full = load_recording(root / "data/real/Sines_full.npz")
    np.testing.assert_array_equal(part["measured_angles"], full["measured_angles"][expected, layout["n_prefix"]:])
    stats = Standardization.load(smoke_data / record["data"]["normalization"])
    observations, _ = observations_actions(part)
    np.testing.assert_allclose(stats.input_mean[3:12], observations.mean((0, 1)), atol=0.05)
    _, meta = load_errors(root / "errors/real/Sines/b3/linear/p10_h1_raw.npz")
    assert meta["block"] == 3 and meta["test_blocks"] == {"test_iid": 3, "test_transfer_0": 0,
                                                          "test_transfer_1": 1, "test_transfer_2": 2}
    assert Path(record["data"]["test_iid"]).name == "Sines_test_transfer_3.npz"
    assert Path(record["data"]["test_transfer_0"]).name == "Sines_test_iid.npz"
    rotation = pd.read_csv(root / "tables/rotation.csv")
    assert rotation["block"].tolist() == [0, 3] and rotation["distribution"].tolist() == ["left, low", "full, high"]
    assert rotation["tau"].between(-1, 1).all() and (rotation["tau_low"] <= rotation["tau_high"]).all()
    assert "Rotation over training blocks" in (root / "report.html").read_text()
    # the paper's tables stay block 0's
    assert set(pd.read_csv(root / "tables/summary.csv")["block"]) == {0, 3}
    ranks = pd.read_csv(root / "tables/average_ranks.csv")
    paper, every = ranks[ranks["label_set"] == "paper"], ranks[ranks["label_set"] == "all"]
    # the rotation ranks the paper's methods; the sensitivity set adds the closed form, the ensemble, rec-*
    assert len(paper) == rotation.loc[0, "n_labels"] and not paper["label"].str.startswith("rec-").any()
    assert every["label"].str.startswith("rec-").any() and set(paper["label"]) < set(every["label"])


def test_smoke_recursive_rollouts_of_every_one_step_model(smoke_data):
    """rule rollout: every p = 1 model's rollouts to p = 10 are errors files
    of rec-<method> with their MLflow records; a system-identification model
    integrates step by step anyway, so its rollout equals its direct p = 10
    model's prediction exactly (on real and sim); the recursive labels rank
    beside the direct ones and are listed with their diverged rollouts."""
    import pandas as pd

    from transdyn.plan import recursive_keys
    from transdyn.evaluation.evaluate import load_errors

    root = smoke_data / "results/emulator"
    pairs = [(key.path, one_step.path) for key, one_step in recursive_keys(load_config(SMOKE))]
    assert pairs and all("/p1_" in one_step for _, one_step in pairs)
    for key, one_step in pairs:
        assert (root / "errors" / f"{key}.npz").exists() and (root / "errors" / f"{key}.record.json").exists(), key
        assert (root / "models" / one_step / "method.json").exists(), one_step
    for variant in ("real", "sim"):
        rec, _ = load_errors(root / f"errors/{variant}/Sines/b0/rec-sysid-ls/p10_h1_raw.npz")
        direct, _ = load_errors(root / f"errors/{variant}/Sines/b0/sysid-ls/p10_h1_raw.npz")
        for split in direct:
            np.testing.assert_allclose(rec[split]["mae/angle"], direct[split]["mae/angle"], rtol=1e-9, atol=1e-15)
            np.testing.assert_array_equal(rec[split]["starts"], direct[split]["starts"])
    ranks = pd.read_csv(root / "tables/average_ranks.csv")
    assert {"rec-linear-his1", "rec-sysid-ls", "rec-nn-his1"} <= set(ranks["label"])
    diverged = pd.read_csv(root / "tables/diverged.csv")
    assert set(diverged["label"]) >= {"rec-linear-his1", "rec-svgp-his1"}
    assert (diverged["diverged"] <= diverged["n_rollouts"]).all()


def test_smoke_calibration_of_svgp_and_the_nn_ensemble(smoke_data):
    """svgp and nn-ensemble are scored on their predicted distributions
    (NLL, coverage, sharpness; iid beside transfer) and drawn in the
    reliability diagram; a deterministic method has no such rows."""
    import pandas as pd

    root = smoke_data / "results/emulator"
    table = pd.read_csv(root / "tables/calibration.csv")
    labels = set(table["label"])
    assert {"svgp-his1", "avg-svgp-his1", "nn-ensemble-his1"} <= labels
    assert not any(label.startswith(("linear", "nn-his", "sysid", "rec-")) for label in labels)
    for column in ("coverage50_iid", "coverage90_transfer"):
        assert table[column].between(0, 1).all(), column
    assert (table["coverage90_iid"] >= table["coverage50_iid"]).all()
    assert (table["sharpness_iid"] > 0).all() and table["nll_transfer"].notna().all()
    png = root / "figures/reliability_Sines.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert "Reliability of predicted distributions" in (root / "report.html").read_text()
