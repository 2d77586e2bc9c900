"""The tracking job: records -> one MLflow run per model, unchanged records keep their runs."""

import json
import logging
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from transdyn.evaluation import evaluate
from transdyn.evaluation.findings import FINDING_COLUMNS

from transdyn.reporting import assemble, outputs
from transdyn.core import grid
from transdyn.core.grid import ModelKey
from transdyn.tracking import connection, curves, run_log, store, ui_links
from transdyn.tracking import records as run_records


STARTED = 1_765_000_000.0   # a unix time in December 2025


def _record(root: Path, key: str, angle: float) -> Path:
    """A model run record as the evaluate job writes it, with real artifact files."""
    variant, dataset, _, method, cell = key.split("/")
    model = root / "models" / key
    model.mkdir(parents=True)
    (model / "method.json").write_text("{}")
    (model / "training_log.json").write_text("[]")
    errors = root / "errors" / f"{key}.npz"
    errors.parent.mkdir(parents=True, exist_ok=True)
    errors.write_bytes(b"npz")
    path = errors.with_suffix(".record.json")
    path.write_text(json.dumps({
        "key": key, "experiment": grid.experiment_name("emulator", dataset),
        "params": {"method": method, "variant": variant, "horizon": int(cell[1:].split("_")[0])},
        "metrics": {"test_iid.mae.angle": angle, "validation_score": 0.5},
        "tags": {"data_source": "emulator"},
        "artifacts": {"model": str(model), "errors": str(errors), "training_log": str(model / "training_log.json")},
        # training began at STARTED, evaluation ended 12.5 s later (+ angle, to tell runs apart)
        "started_at": STARTED, "evaluated_at": STARTED + 12.5 + angle,
    }))
    return path


@pytest.fixture
def tracked(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = {"uri": f"sqlite:///{tmp_path}/mlflow/mlflow.db"}
    keys = ["real/Sines/b0/linear/p1_h1_raw", "real/Sines/b0/nn/p10_h1_avg", "sim/Sines/b0/linear/p1_h1_raw"]
    records = [_record(tmp_path, key, 0.1 * (i + 1)) for i, key in enumerate(keys)]
    runs_path = tmp_path / "mlflow" / "runs.json"
    run_records.track_models(records, runs_path, cfg, "emulator", ["Sines"])
    return cfg, records, runs_path


def _store_runs(cfg, parents: bool = False) -> dict:
    """{key: run} of the experiment's keyed runs: the model runs (and the parent run, with parents)."""
    runs = store.runs_by_key(connection.tracking_uri(cfg["uri"]), "transdyn-emulator-Sines")
    return runs if parents else {k: r for k, r in runs.items()
                                 if r.data.tags[store.RUN_TYPE_TAG] not in ("results", "candidate")}


def test_one_finished_run_per_record(tracked):
    cfg, records, runs_path = tracked
    tracked_runs = json.loads(runs_path.read_text())
    runs = _store_runs(cfg, parents=True)
    # one parent run per results tree and dataset, every model run its child
    parent = runs.pop(store.PARENT_KEY.format(dataset="Sines"))
    assert tracked_runs["parents"] == {"Sines": parent.info.run_id} and parent.info.status == "FINISHED"
    assert parent.data.tags[store.RUN_TYPE_TAG] == "results" and parent.info.run_name == "emulator · Sines"
    assert store.PARENT_TAG not in parent.data.tags
    assert {run.data.tags[store.PARENT_TAG] for run in runs.values()} == {parent.info.run_id}
    assert sorted(runs) == sorted(tracked_runs["runs"]) and len(runs) == 3
    for key, run in runs.items():
        assert run.info.run_id == tracked_runs["runs"][key]
        assert run.info.status == "FINISHED"
        assert len(run.data.tags[run_records.RECORD_TAG]) == 64   # the record's sha256
        # the run spans the model's training start to its evaluation's end: MLflow's Duration is its cost
        assert run.info.start_time == STARTED * 1000
        assert run.info.end_time - run.info.start_time == pytest.approx(1000 * (12.5 + run.data.metrics["test_iid.mae.angle"]), abs=1)
    assert runs["real/Sines/b0/nn/p10_h1_avg"].data.metrics["test_iid.mae.angle"] == pytest.approx(0.2)
    assert set(tracked_runs["experiments"]) == {"transdyn-emulator-Sines"}


def test_unchanged_records_keep_their_runs_and_a_changed_one_is_replaced(tracked):
    cfg, records, runs_path = tracked
    before = json.loads(runs_path.read_text())["runs"]
    run_records.track_models(records, runs_path, cfg, "emulator", ["Sines"])
    assert json.loads(runs_path.read_text())["runs"] == before   # nothing re-logged
    record = json.loads(records[1].read_text())
    record["evaluated_at"] = 2.0                                  # re-evaluated: a new record
    records[1].write_text(json.dumps(record))
    run_records.track_models(records, runs_path, cfg, "emulator", ["Sines"])
    after = json.loads(runs_path.read_text())["runs"]
    changed = sorted(k for k in before if before[k] != after[k])
    assert changed == ["real/Sines/b0/nn/p10_h1_avg"]
    assert sorted(_store_runs(cfg)) == sorted(before)            # replaced, not duplicated


def test_report_links_point_at_the_tracked_runs(tracked):
    _, _, runs_path = tracked
    tracked_runs = json.loads(runs_path.read_text())
    links = dict(run_records.links(runs_path, "http://127.0.0.1:5000"))
    experiment = tracked_runs["experiments"]["transdyn-emulator-Sines"]
    run_id = tracked_runs["runs"]["sim/Sines/b0/linear/p1_h1_raw"]
    assert links["sim/Sines/b0/linear/p1_h1_raw"] == f"http://127.0.0.1:5000/#/experiments/{experiment}/runs/{run_id}?workflowType=machine_learning"


def test_a_record_naming_a_missing_artifact_is_refused(tracked, tmp_path):
    cfg, records, runs_path = tracked
    record = json.loads(records[0].read_text())
    record["artifacts"]["model"] = str(tmp_path / "nowhere")
    records[0].write_text(json.dumps(record))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        run_records.track_models(records, runs_path, cfg, "emulator", ["Sines"])


# ---- the aggregate job: findings and convergence tables, verdicts in the report run ---------

# {(variant, method, h): {p: (iid, transfer)}} mean angle errors (velocity the same)
CELLS = {
    ("real", "nn", 1): {1: (1, 20), 10: (2, 40)},
    ("real", "linear", 1): {1: (2, 10), 10: (3, 20)},
    ("real", "sysid-ls", 1): {1: (3, 30), 10: (4, 50)},
    ("sim", "nn", 1): {1: (0.1, 0.2), 10: (0.2, 0.4)},
    ("sim", "linear", 1): {1: (0.2, 0.3), 10: (0.3, 0.5)},
    ("sim", "sysid-ls", 1): {1: (0.0, 0.0), 10: (0.0, 0.0)},   # an exact fit of its own twin
}
TRANSFER = ("test_transfer_1", "test_transfer_2", "test_transfer_3")


def _errors(iid: float, transfer: float) -> dict:
    errors = {}
    for split in ("test_iid",) + TRANSFER:
        values = (iid if split == "test_iid" else transfer) * np.array([0.99, 1.01])
        errors[split] = {f"mae/{name}": values for name in ("angle", "velocity", "torque")}
        errors[split].update({f"mae/baseline_{name}": np.full(2, 10.0) for name in ("angle", "velocity", "torque")})
    return errors


def _convergence(variant: str, method: str):
    """nn on real stopped while improving; linear gives no verdict."""
    if method == "nn":
        return dict(converged=variant != "real", criterion="validation curve", tail_improvement=0.2)
    return None if method == "linear" else dict(converged=True, criterion="closed form", tail_improvement=None)


def _errors_files(root: Path) -> list[Path]:
    paths = []
    for (variant, method, h), per_p in CELLS.items():
        for p, (iid, transfer) in per_p.items():
            meta = dict(variant=variant, dataset="Sines", block=0, method=method, p=p, h=h, averaging=False,
                        validation_score=0.1, fit_seconds=2.0,
                        test_blocks={"test_iid": 0, **{split: int(split[-1]) for split in TRANSFER}})
            if _convergence(variant, method) is not None:
                meta["convergence"] = _convergence(variant, method)
            path = root / "errors" / variant / method / f"p{p}.npz"
            paths.append(evaluate.save_errors(path, dict(errors=_errors(iid, transfer), metadata=meta)))
    return paths


def _outputs(root: Path) -> dict:
    return outputs.paths(root, ["Sines"])


def _config(uri: str) -> dict:
    return {"budget": "smoke", "data": {"source": "emulator"},
            "benchmark": {"datasets": ["Sines"], "horizons": [1, 10]},
            "report": {"n_bootstrap": 20, "rank_metric": "mae"}, "training": {"seed": 0},
            "tracking": {"uri": uri, "ui": "http://127.0.0.1:5000"}, "evaluation": {"stride": 1, "metrics": ["mae"]},
            "layout": {"n_test": 2, "n_validation": 1, "n_training": 3, "n_steps_recorded": 2600, "n_prefix": 1000},
            "methods": {m: {"hyperparameters": {}} for m in ("nn", "linear", "sysid-ls")}}


def test_aggregate_all_writes_findings_and_logs_their_verdicts(tmp_path, monkeypatch):
    import pandas as pd

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)   # timings_table reads results/benchmarks here: none
    uri = f"sqlite:///{tmp_path}/mlflow/mlflow.db"
    runs_path = tmp_path / "mlflow" / "runs.json"
    run_records.track_models([], runs_path, {"uri": uri}, "emulator", ["Sines"])
    outputs = _outputs(tmp_path / "results")
    assemble.aggregate(_errors_files(tmp_path), runs_path, outputs, _config(uri))

    found = pd.read_csv(outputs["findings"]).set_index(["label_set", "id"])
    assert list(found.reset_index().columns) == ["label_set", "id", "dataset", *FINDING_COLUMNS[2:]]
    paper, every = found.loc["paper"], found.loc["all"]
    # the paper's label set here is nn-his1 and sysid-ls (linear-his1 is the closed form, beyond the paper)
    assert paper.loc[["a1", "b3", "c2", "d2"], "verdict"].tolist() == ["not testable"] * 4
    # nn-his1 wins c1, but its real models stopped while improving: inconclusive, and the note says who
    assert paper.loc["c1", "verdict"] == "inconclusive"
    assert paper.loc["c1", "note"] == "would be 'holds', but decided with models not shown converged: nn-his1"
    assert paper.loc["c1", "value"] == "best: nn-his1 (rank 1.00 [1.00, 1.00] of 2); P(a neural network best) = 1.000"
    # on every label: nn-his1 best on iid (1 < 2), linear-his1 on transfer (10 < 20): a reversal of every
    # rollout (2 iid and 6 transfer rollouts within 1 % of each mean), decided by models not shown converged
    # (nn-his1 stopped early, linear-his1's files predate the convergence record)
    assert every.loc["d3", "value"].startswith("1 of 3 label pairs reverse significantly")
    assert every.loc["d3", "verdict"] == "inconclusive" and "linear-his1, nn-his1" in every.loc["d3", "note"]
    # a2: sysid-ls is exact on sim (0) and (3 + 4) / 2 ... x the best learned (nn-his1: 1, 2) on real:
    # geometric mean of 3 / 1 and 4 / 2 = sqrt(6) = 2.45
    assert paper.loc["a2", "estimate"] == pytest.approx(6 ** 0.5, rel=0.02)

    convergence = pd.read_csv(outputs["convergence"]).set_index("method")
    assert convergence.loc["nn", ["models", "converged", "not_converged", "unknown"]].tolist() == [4, 2, 2, 0]
    assert convergence.loc["nn", "max_tail_improvement"] == pytest.approx(0.2)
    assert convergence.loc["linear", ["models", "unknown"]].tolist() == [4, 4]

    text = Path(outputs["report"]).read_text(encoding="utf-8")
    assert text.index("Findings") < text.index("<img")
    # two nn models did not converge: the page's first line says its findings are previews
    assert text.index("<div class='warning preview'>Preview: 6 of 12 models are not shown converged (linear 4 of 4, nn 2 of 4)") \
        < text.index("<h1>")
    assert "<td class='verdict inconclusive'>inconclusive</td>" in text
    # the two unconverged nn models are listed by cell in the report
    start = text.index("<section id='models-not-converged-by-the-plateau-rule")
    unconverged = text[start:text.index("</section>", start)]
    assert unconverged.count("<td>nn</td>") == 2
    report_run = _store_runs({"uri": uri})["report/Sines"]
    params = {k: v for k, v in report_run.data.params.items() if k.startswith("finding.")}
    assert len(params) == 2 * 11
    assert params["finding.c1"] == "inconclusive" and params["finding.a1"] == "not testable"
    assert params["finding.d3.all"] == "inconclusive"


# ---- outages: the science never depends on the tracking store ------------------------------


def _closed_port_uri(userinfo: str = "") -> str:
    """An http URI where nothing listens (the port was free a moment ago)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://{userinfo}127.0.0.1:{s.getsockname()[1]}"


def _block_mlflow(monkeypatch) -> None:
    """Make every import of mlflow (or of a submodule already loaded) fail."""
    for name in [n for n in sys.modules if n == "mlflow" or n.startswith("mlflow.")] + ["mlflow"]:
        monkeypatch.setitem(sys.modules, name, None)


def test_a_run_left_running_by_a_killed_job_is_replaced(tracked):
    from mlflow.entities import ViewType
    from mlflow.tracking import MlflowClient

    cfg, records, runs_path = tracked
    uri = connection.tracking_uri(cfg["uri"])
    key = "real/Sines/b0/nn/p10_h1_avg"
    finished = _store_runs(cfg)[key]
    client = MlflowClient(uri)
    # Exactly what a track job killed during the artifact upload leaves: the
    # key's only run RUNNING, already tagged with its record's digest.
    store._purge(client, finished.info.run_id)
    half = client.create_run(finished.info.experiment_id, tags={
        store.KEY_TAG: key, store.RUN_TYPE_TAG: "model",
        run_records.RECORD_TAG: finished.data.tags[run_records.RECORD_TAG]}).info.run_id
    run_records.track_models(records, runs_path, cfg, "emulator", ["Sines"])
    runs = client.search_runs([finished.info.experiment_id], store._key_filter(key), run_view_type=ViewType.ALL)
    assert [r.info.status for r in runs] == ["FINISHED"] and runs[0].info.run_id != half
    assert json.loads(runs_path.read_text())["runs"][key] == runs[0].info.run_id
    assert [a.path for a in client.list_artifacts(runs[0].info.run_id)] == ["errors", "model", "training_log"]


def test_aggregate_all_writes_everything_when_tracking_fails(tmp_path, monkeypatch, caplog):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    config = _config(_closed_port_uri())
    config["tracking"]["max_wait_s"] = 5
    runs_path = tmp_path / "mlflow" / "runs.json"
    outputs = _outputs(tmp_path / "results")
    start = time.monotonic()
    with caplog.at_level(logging.INFO):
        run_records.track_models([_record(tmp_path, "real/Sines/b0/nn/p1_h1_raw", 0.1)], runs_path, config["tracking"],
                               "emulator", ["Sines"])
        assemble.aggregate(_errors_files(tmp_path), runs_path, outputs, config)
    elapsed = time.monotonic() - start

    assert json.loads(runs_path.read_text())["failed"].startswith("TrackingUnavailable")
    for key, path in outputs.items():   # every figure, table, the report and its run file
        for one in (path.values() if isinstance(path, dict) else [path]):
            assert Path(one).exists(), key
    text = Path(outputs["report"]).read_text(encoding="utf-8")
    assert "MLflow tracking failed" in text and "--forcerun track" in text and "/#/experiments/" not in text
    assert "Findings" in text and "<img" in text
    report_run = json.loads(Path(outputs["run"]).read_text())
    assert report_run["runs"] == {} and "no MLflow server answers" in report_run["failed"]
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 2, warnings   # one line per job: the model runs, the report run
    assert all("MLflow tracking failed" in w and "--forcerun track" in w for w in warnings)
    print(f"track + aggregate against a closed port: {elapsed:.1f} s")


def test_tracking_off_imports_no_mlflow_and_the_report_says_so(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    _block_mlflow(monkeypatch)
    config = _config(f"sqlite:///{tmp_path}/mlflow/mlflow.db")
    config["tracking"]["enabled"] = False
    runs_path = tmp_path / "mlflow" / "runs.json"
    outputs = _outputs(tmp_path / "results")
    run_records.track_models([_record(tmp_path, "real/Sines/b0/nn/p1_h1_raw", 0.1)], runs_path, config["tracking"],
                           "emulator", ["Sines"])
    assemble.aggregate(_errors_files(tmp_path), runs_path, outputs, config)
    assert json.loads(runs_path.read_text()) == {"uri": None, "results_name": "emulator", "disabled": True,
                                                 "experiments": {}, "runs": {}}
    assert json.loads(Path(outputs["run"]).read_text())["disabled"] is True
    assert "MLflow tracking was off (tracking.enabled: false)" in Path(outputs["report"]).read_text(encoding="utf-8")
    assert not (tmp_path / "mlflow" / "mlflow.db").exists()


def test_training_curves_from_a_grid_search_log():
    log = [dict(candidate=c, epoch=e, train_loss=1.0 / (e + 1 + c), val_loss=2.0 / (e + 1), seconds=0.5, lr=1e-3 * (c + 1))
           for c in (0, 1) for e in range(3)]
    found = curves.training_curves(log)
    # lr is constant within a candidate: a hyper-parameter, not a curve
    assert sorted(found) == ["training.train_loss.candidate0", "training.train_loss.candidate1",
                             "training.val_loss.candidate0", "training.val_loss.candidate1"]
    assert found["training.val_loss.candidate1"] == [(0, 2.0, 0.5), (1, 1.0, 1.0), (2, 2.0 / 3, 1.5)]
    single = curves.training_curves([dict(step=50, elbo=1.0), dict(step=100, elbo=3.0), dict(stage="done")])
    assert single == {"training.elbo": [(50, 1.0, 0.0), (100, 3.0, 0.0)]}
    assert curves.training_curves([dict(windows=10, seconds=0.1)]) == {}   # a closed-form fit has no curve


def test_a_record_s_training_curve_becomes_a_metric_history(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    path = _record(tmp_path, "real/Sines/b0/nn/p1_h1_raw", 0.1)
    record = json.loads(path.read_text())
    record["histories"] = {"training.val_loss": [[0, 3.0, 0.25], [1, 2.0, 0.5], [2, float("nan"), 0.75], [3, 1.5, 1.0]]}
    path.write_text(json.dumps(record))
    cfg = {"uri": f"sqlite:///{tmp_path}/mlflow/mlflow.db"}
    run_records.track_models([path], tmp_path / "runs.json", cfg, "emulator", ["Sines"])
    run = _store_runs(cfg)["real/Sines/b0/nn/p1_h1_raw"]
    history = connection._client(connection.tracking_uri(cfg["uri"])).get_metric_history(run.info.run_id, "training.val_loss")
    points = sorted((m.step, m.value, m.timestamp - run.info.start_time) for m in history)
    assert points == [(0, 3.0, 250), (1, 2.0, 500), (3, 1.5, 1000)]   # the NaN epoch left out


def test_a_run_lists_the_splits_it_saw_as_datasets(tmp_path, monkeypatch):
    from transdyn.data.recordings import sha256_of

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    path = _record(tmp_path, "real/Sines/b0/nn/p1_h1_raw", 0.1)
    data = {}
    for role in ("training", "validation", "normalization", "test_iid", "test_transfer_2"):
        data[role] = tmp_path / "splits" / f"Sines_{role}.npz"
        data[role].parent.mkdir(exist_ok=True)
        data[role].write_bytes(role.encode())
    record = json.loads(path.read_text())
    record["data"] = {role: str(p) for role, p in data.items()}
    path.write_text(json.dumps(record))
    cfg = {"uri": f"sqlite:///{tmp_path}/mlflow/mlflow.db"}
    run_records.track_models([path], tmp_path / "runs.json", cfg, "emulator", ["Sines"])
    run = _store_runs(cfg)["real/Sines/b0/nn/p1_h1_raw"]
    inputs = {i.tags[0].value if i.tags[0].key == "mlflow.data.context" else None: i
              for i in run.inputs.dataset_inputs}
    # the normalization file is not a dataset; each split is, with its role as context
    assert sorted(inputs) == ["test_iid", "test_transfer_2", "training", "validation"]
    for role, given in inputs.items():
        tags = {t.key: t.value for t in given.tags}
        assert given.dataset.name == f"Sines_{role}"
        assert tags["transdyn.sha256"] == sha256_of(data[role])
        assert given.dataset.digest == tags["transdyn.sha256"][:12]
        assert json.loads(given.dataset.source)["uri"] == str(data[role].resolve())


def test_headline_metrics_and_the_run_s_description_by_hand():
    metrics = {"test_iid.mae.angle": 0.002, "test_transfer_1.mae.angle": 0.004, "test_transfer_2.mae.angle": 0.008,
               "test_iid.rmse.angle": 9.0, "test_transfer_1.mae.velocity": 7.0}
    assert run_records._headline(metrics) == {"iid.angle": 0.002, "transfer.angle": pytest.approx(0.006, rel=1e-15)}
    metrics.update(run_records._headline(metrics))
    key = ModelKey.parse("real/Sines/b3/nn/p10_h1_raw")
    meta = {"convergence": {"converged": True, "criterion": "early stopping after 12 checks"}}
    note = run_records.run_note(key, {"data_source": "emulator", "budget": "default"}, meta, metrics)
    assert note == ("nn at horizon p = 10, history h = 1, raw actions, trained on block 3's training rollouts of "
                    "Sines (real variant, emulator data, default budget). Training: converged (early stopping "
                    "after 12 checks). Angle error (mae, mean over test rollouts): 2 mrad iid, 6 mrad transfer.")
    unknown = run_records.run_note(key.replace(cell=key.cell._replace(averaging=True)), {"data_source": "edmond", "budget": "paper"}, {}, {})
    assert unknown.endswith("averaged actions, trained on block 3's training rollouts of Sines (real variant, "
                            "edmond data, paper budget). Training: convergence unknown.")


def test_standard_tags_name_the_source_commit_and_user():
    import getpass
    import subprocess

    tags = run_log.standard_tags("workflow/rules/evaluate.smk: rule evaluate", "a note")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                          text=True, check=True).stdout.strip()
    assert tags == {"mlflow.source.name": "workflow/rules/evaluate.smk: rule evaluate",
                    "mlflow.source.type": "LOCAL", "mlflow.user": getpass.getuser(),
                    "mlflow.source.git.commit": head, "mlflow.note.content": "a note"}
    assert "mlflow.note.content" not in run_log.standard_tags("x")


def test_ui_links_name_each_experiment_s_runs_table_and_models(tmp_path, capsys):
    from transdyn import cli

    db = tmp_path / "mlflow.db"
    uri = f"sqlite:///{db}"
    ids = store.init_store(uri, connection.artifact_root(uri), ["transdyn-emulator-Sines", "transdyn-emulator-GPs"])
    run_log.log_report_run(uri, "transdyn-emulator-Sines", "report/Sines", {}, {"budget": "smoke"}, {})
    pages = ui_links.experiment_pages(db, "http://user:secret@127.0.0.1:5001/")
    sines = ids["transdyn-emulator-Sines"]
    assert [(p["name"], p["runs"]) for p in pages] == [("transdyn-emulator-GPs", 0), ("transdyn-emulator-Sines", 1)]
    assert pages[1]["runs_url"] == (f"http://127.0.0.1:5001/#/experiments/{sines}/runs"
                                    "?workflowType=machine_learning&viewStateShareKey=transdyn")
    assert pages[1]["models_url"] == f"http://127.0.0.1:5001/#/experiments/{sines}/models?workflowType=machine_learning"
    assert ui_links.experiment_pages(tmp_path / "none.db", "http://x") == []
    assert cli.main(["ui-links", "--db", str(db), "--ui", "http://127.0.0.1:5001"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "MLflow UI, model training: http://127.0.0.1:5001/#/experiments?workflowType=machine_learning"
    assert out[4:7] == ["  transdyn-emulator-Sines (1 run)", f"    runs table: {pages[1]['runs_url']}",
                        f"    models:     {pages[1]['models_url']}"]
    assert cli.main(["ui-links", "--db", str(tmp_path / "none.db"), "--ui", "http://127.0.0.1:5001"]) == 0
    assert "no experiments in" in capsys.readouterr().out


def test_a_lost_parent_run_is_logged_anew_and_the_kept_runs_follow_it(tracked):
    """The parent run deleted (say, in the UI): the next track logs a new one
    and makes the unchanged model runs, kept as they were, its children."""
    cfg, records, runs_path = tracked
    uri = connection.tracking_uri(cfg["uri"])
    before = json.loads(runs_path.read_text())
    store.purge_runs(uri, [before["parents"]["Sines"]])
    run_records.track_models(records, runs_path, cfg, "emulator", ["Sines"])
    after = json.loads(runs_path.read_text())
    assert after["runs"] == before["runs"]                              # the model runs are kept
    assert after["parents"]["Sines"] != before["parents"]["Sines"]
    runs = _store_runs(cfg)
    assert {run.data.tags[store.PARENT_TAG] for run in runs.values()} == {after["parents"]["Sines"]}
    assert _store_runs(cfg, parents=True)[store.PARENT_KEY.format(dataset="Sines")].info.run_id \
        == after["parents"]["Sines"]


def test_grid_candidates_are_child_runs_of_their_model_run(tmp_path, monkeypatch):
    """A grid search's candidates (or an ensemble's members): one child run
    each, with its own curves and constant fields as params; the model run
    holds no curves of its own. Unchanged, they are kept; a re-evaluated
    model's new run gets new children."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    log = [dict(candidate=c, epoch=e, val_loss=2.0 / (e + 1 + c), seconds=0.5, lr=1e-3 * (c + 1))
           for c in (0, 1) for e in range(3)]
    assert curves.run_curves(log[:3])[1] == {}          # one candidate: the model run's own curves
    own, candidates = curves.run_curves(log)
    assert candidates["1"] == {"histories": {"training.val_loss": [(0, 1.0, 0.5), (1, 2.0 / 3, 1.0), (2, 0.5, 1.5)]},
                               "params": {"candidate": "1", "lr": 0.002}}
    # what a record holds, grouped once: several candidates are children only, one is the model run's own curves
    assert own == {} and set(candidates) == {"0", "1"}
    one = curves.run_curves(log[:3])
    assert one == (curves.training_curves(log[:3]), {}) and one[0]["training.val_loss"][0] == (0, 2.0, 0.5)
    path = _record(tmp_path, "real/Sines/b0/nn/p1_h1_raw", 0.1)
    record = json.loads(path.read_text())
    path.write_text(json.dumps({**record, "histories": {}, "run_name": "nn p1 h1 raw · real b0",
                                "candidates": json.loads(json.dumps(candidates))}))
    cfg = {"uri": f"sqlite:///{tmp_path}/mlflow/mlflow.db"}
    uri = connection.tracking_uri(cfg["uri"])
    run_records.track_models([path], tmp_path / "runs.json", cfg, "emulator", ["Sines"])

    def children():
        runs = _store_runs(cfg, parents=True)
        return runs["real/Sines/b0/nn/p1_h1_raw"], {k: r for k, r in runs.items() if "#candidate" in k}

    model, kids = children()
    assert sorted(kids) == ["real/Sines/b0/nn/p1_h1_raw#candidate0", "real/Sines/b0/nn/p1_h1_raw#candidate1"]
    one = kids["real/Sines/b0/nn/p1_h1_raw#candidate1"]
    assert one.data.tags[store.PARENT_TAG] == model.info.run_id and one.data.params == {"candidate": "1", "lr": "0.002"}
    assert one.info.run_name == "nn p1 h1 raw · real b0 · candidate 1" and one.info.status == "FINISHED"
    history = connection._client(uri).get_metric_history(one.info.run_id, "training.val_loss")
    assert sorted((m.step, m.value) for m in history) == [(0, 1.0), (1, 2.0 / 3), (2, 0.5)]
    assert one.info.end_time - one.info.start_time == 1500
    run_records.track_models([path], tmp_path / "runs.json", cfg, "emulator", ["Sines"])   # unchanged: kept
    assert {k: r.info.run_id for k, r in children()[1].items()} == {k: r.info.run_id for k, r in kids.items()}
    path.write_text(json.dumps({**json.loads(path.read_text()), "metrics": {"test_iid.mae.angle": 0.3}}))
    run_records.track_models([path], tmp_path / "runs.json", cfg, "emulator", ["Sines"])   # re-evaluated
    model, again = children()
    assert sorted(again) == sorted(kids) and {r.data.tags[store.PARENT_TAG] for r in again.values()} == {model.info.run_id}
    assert not {r.info.run_id for r in again.values()} & {r.info.run_id for r in kids.values()}
