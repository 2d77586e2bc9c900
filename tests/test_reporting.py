"""The tracking job: records -> one MLflow run per model, unchanged records keep their runs."""

import json
from pathlib import Path

import pytest

from transdyn import reporting, tracking


def _record(root: Path, key: str, angle: float) -> Path:
    """A model run record as the evaluate job writes it, with real artifact files."""
    variant, dataset, method, cell = key.split("/")
    model = root / "models" / key
    model.mkdir(parents=True)
    (model / "method.json").write_text("{}")
    (model / "training_log.json").write_text("[]")
    errors = root / "errors" / f"{key}.npz"
    errors.parent.mkdir(parents=True, exist_ok=True)
    errors.write_bytes(b"npz")
    path = errors.with_suffix(".record.json")
    path.write_text(json.dumps({
        "key": key, "experiment": reporting.experiment_name(dataset),
        "params": {"method": method, "variant": variant, "horizon": int(cell[1:].split("_")[0])},
        "metrics": {"test_iid.angle": angle, "validation_score": 0.5},
        "tags": {"data_source": "emulator"},
        "artifacts": {"model": str(model), "errors": str(errors), "training_log": str(model / "training_log.json")},
        "evaluated_at": 1.0,
    }))
    return path


@pytest.fixture
def tracked(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = {"uri": f"sqlite:///{tmp_path}/mlflow/mlflow.db"}
    keys = ["real/Sines/linear/p1_h1_raw", "real/Sines/nn/p10_h1_avg", "sim/Sines/linear/p1_h1_raw"]
    records = [_record(tmp_path, key, 0.1 * (i + 1)) for i, key in enumerate(keys)]
    runs_path = tmp_path / "mlflow" / "runs.json"
    reporting.track_models(records, runs_path, cfg, ["Sines"])
    return cfg, records, runs_path


def _store_runs(cfg) -> dict:
    return tracking.runs_by_key(tracking.tracking_uri(cfg["uri"]), "transdyn-Sines")


def test_one_finished_run_per_record(tracked):
    cfg, records, runs_path = tracked
    tracked_runs = json.loads(runs_path.read_text())
    runs = _store_runs(cfg)
    assert sorted(runs) == sorted(tracked_runs["runs"]) and len(runs) == 3
    for key, run in runs.items():
        assert run.info.run_id == tracked_runs["runs"][key]
        assert run.info.status == "FINISHED"
        assert len(run.data.tags[reporting.RECORD_TAG]) == 64   # the record's sha256
    assert runs["real/Sines/nn/p10_h1_avg"].data.metrics["test_iid.angle"] == pytest.approx(0.2)
    assert set(tracked_runs["experiments"]) == {"transdyn-Sines"}


def test_unchanged_records_keep_their_runs_and_a_changed_one_is_replaced(tracked):
    cfg, records, runs_path = tracked
    before = json.loads(runs_path.read_text())["runs"]
    reporting.track_models(records, runs_path, cfg, ["Sines"])
    assert json.loads(runs_path.read_text())["runs"] == before   # nothing re-logged
    record = json.loads(records[1].read_text())
    record["evaluated_at"] = 2.0                                  # re-evaluated: a new record
    records[1].write_text(json.dumps(record))
    reporting.track_models(records, runs_path, cfg, ["Sines"])
    after = json.loads(runs_path.read_text())["runs"]
    changed = sorted(k for k in before if before[k] != after[k])
    assert changed == ["real/Sines/nn/p10_h1_avg"]
    assert sorted(_store_runs(cfg)) == sorted(before)            # replaced, not duplicated


def test_report_links_point_at_the_tracked_runs(tracked):
    _, _, runs_path = tracked
    tracked_runs = json.loads(runs_path.read_text())
    links = dict(reporting._links(runs_path, "http://127.0.0.1:5000"))
    experiment = tracked_runs["experiments"]["transdyn-Sines"]
    run_id = tracked_runs["runs"]["sim/Sines/linear/p1_h1_raw"]
    assert links["sim/Sines/linear/p1_h1_raw"] == f"http://127.0.0.1:5000/#/experiments/{experiment}/runs/{run_id}"


def test_a_record_naming_a_missing_artifact_is_refused(tracked, tmp_path):
    cfg, records, runs_path = tracked
    record = json.loads(records[0].read_text())
    record["artifacts"]["model"] = str(tmp_path / "nowhere")
    records[0].write_text(json.dumps(record))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        reporting.track_models(records, runs_path, cfg, ["Sines"])
