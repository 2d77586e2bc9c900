"""MLflow tracking against a real sqlite store: replace-by-key, parallel jobs."""

from __future__ import annotations

import math
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from transdyn.tracking import connection, run_log, store_check, ui_links
from transdyn.tracking import store as tracking_store   # the fixture `store` is a store's (uri, id)

mlflow = pytest.importorskip("mlflow")
from mlflow.entities import ViewType  # noqa: E402
from mlflow.exceptions import MlflowException  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402

EXPERIMENT = "transdyn-Sines"


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A store created from scratch by init_store, once per module: creating
    and migrating a fresh sqlite store takes 10-20 s on two cores, so the
    other tests start from a copy of its database."""
    root = tmp_path_factory.mktemp("template")
    uri = connection.tracking_uri(connection._sqlite_uri(root / "mlflow" / "mlflow.db"))
    ids = tracking_store.init_store(uri, connection.artifact_root(uri), ["transdyn-Template"])
    return uri, ids


@pytest.fixture
def store(template, tmp_path):
    """(uri, experiment id) of a store in tmp_path with EXPERIMENT created."""
    db = tmp_path / "mlflow" / "mlflow.db"
    db.parent.mkdir()
    shutil.copy(connection.sqlite_path(template[0]), db)
    uri = connection._sqlite_uri(db)
    ids = tracking_store.init_store(uri, connection.artifact_root(uri), [EXPERIMENT, "transdyn-Faster"])
    return uri, ids[EXPERIMENT]


@pytest.fixture
def files(tmp_path):
    """A model file and an artifact directory with a nested file."""
    model = tmp_path / "model.pt"
    model.write_text("weights")
    folder = tmp_path / "preds"
    (folder / "sub").mkdir(parents=True)
    (folder / "pred.npz").write_text("p")
    (folder / "sub" / "more.txt").write_text("m")
    return {"model": model, "predictions": folder}


def _log(uri, key, value, artifacts=None):
    """Log a model run with one metric ``rmse`` = value."""
    return run_log.log_model_run(uri, EXPERIMENT, key, {"p": 10}, {"rmse": value}, {"dataset": "Sines"}, artifacts or {})


def _all_runs(uri, experiment_id, key=None):
    """Every run, deleted ones included (to see what a rerun left behind)."""
    filter_string = tracking_store._key_filter(key) if key else ""
    return MlflowClient(uri).search_runs([experiment_id], filter_string, run_view_type=ViewType.ALL)


# ------------------------------------------------------------------- URIs


def test_tracking_uri_precedence(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    default = connection.tracking_uri()
    assert default == "sqlite:///" + str(tmp_path / "results" / "mlflow" / "mlflow.db")
    assert connection.sqlite_path(default).is_absolute()
    assert connection.tracking_uri(None) == default
    assert connection.tracking_uri("http://127.0.0.1:5000") == "http://127.0.0.1:5000"
    # A relative sqlite path in the config is resolved against the cwd.
    assert connection.tracking_uri("sqlite:///x/db.sqlite") == "sqlite:///" + str(tmp_path / "x" / "db.sqlite")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://example:5000")
    assert connection.tracking_uri("http://127.0.0.1:5000") == "http://example:5000"
    assert connection.tracking_uri() == "http://example:5000"


def test_artifact_root_and_url(tmp_path):
    uri = connection._sqlite_uri(tmp_path / "m" / "mlflow.db")
    assert connection.artifact_root(uri) == (tmp_path / "m" / "artifacts").as_uri()
    assert connection.artifact_root("http://h:5000") is None
    assert ui_links.run_url(uri, "3", "abc") == "http://127.0.0.1:5000/#/experiments/3/runs/abc?workflowType=machine_learning"
    assert ui_links.run_url(uri, "3", "abc", ui="http://ui:1/") == "http://ui:1/#/experiments/3/runs/abc?workflowType=machine_learning"
    assert ui_links.run_url("http://srv:5000", "3", "abc") == "http://srv:5000/#/experiments/3/runs/abc?workflowType=machine_learning"


# ------------------------------------------------------------------- init


def test_init_store_creates_a_fresh_store(template):
    uri, ids = template
    assert connection.sqlite_path(uri).exists()
    experiment = MlflowClient(uri).get_experiment(ids["transdyn-Template"])
    assert experiment.name == "transdyn-Template"
    assert experiment.artifact_location == connection.artifact_root(uri) + "/transdyn-Template"
    # MLflow 3's UI opens a model-training experiment on its runs, not on the GenAI traces page
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"


def test_init_store_tags_an_experiment_made_before_the_tag(store):
    uri, experiment_id = store
    client = MlflowClient(uri)
    client.delete_experiment_tag(experiment_id, "mlflow.experimentKind")
    assert "mlflow.experimentKind" not in client.get_experiment(experiment_id).tags
    tracking_store.init_store(uri, connection.artifact_root(uri), [EXPERIMENT])
    assert client.get_experiment(experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"


def test_init_store_is_idempotent(store):
    uri, experiment_id = store
    before = MlflowClient(uri).search_experiments()
    again = tracking_store.init_store(uri, connection.artifact_root(uri), [EXPERIMENT, "transdyn-Faster"])
    after = MlflowClient(uri).search_experiments()
    assert again[EXPERIMENT] == experiment_id
    assert sorted(e.experiment_id for e in after) == sorted(e.experiment_id for e in before)
    names = [e.name for e in after]
    assert names.count(EXPERIMENT) == 1 and names.count("transdyn-Faster") == 1


def test_logging_refuses_an_uninitialised_store(tmp_path, store):
    missing = connection._sqlite_uri(tmp_path / "none" / "mlflow.db")
    with pytest.raises(RuntimeError, match="init_store"):
        _log(missing, "k", 1.0)
    assert not (tmp_path / "none" / "mlflow.db").exists()
    with pytest.raises(RuntimeError, match="init_store"):
        run_log.log_model_run(store[0], "transdyn-Nope", "k", {}, {}, {}, {})
    with pytest.raises(FileNotFoundError):
        _log(store[0], "k", 1.0, {"model": tmp_path / "absent.pt"})
    with pytest.raises(ValueError):
        _log(store[0], "it's", 1.0)
    assert _all_runs(*store) == []


# ---------------------------------------------------------------- logging


def test_log_model_run_records_everything(store, files):
    uri, experiment_id = store
    long_value = "x" * 7000
    run_id = run_log.log_model_run(
        uri,
        EXPERIMENT,
        "real/Sines/nn/p10_h1_raw",
        {"p": 10, "lr": 1e-3, "long": long_value},
        {"rmse": 0.25, "nll": -1},
        {"dataset": "Sines", "method": "nn"},
        files,
    )
    client = MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.info.experiment_id == experiment_id
    assert run.data.metrics == {"rmse": 0.25, "nll": -1.0}
    assert run.data.params["p"] == "10" and run.data.params["lr"] == "0.001"
    assert len(run.data.params["long"]) == run_log.MAX_PARAM_VALUE
    tags = run.data.tags
    assert tags["transdyn.key"] == "real/Sines/nn/p10_h1_raw"
    assert tags["transdyn.run_type"] == "model" and tags["method"] == "nn"
    assert tracking_store.NONFINITE_TAG not in tags
    assert sorted(a.path for a in client.list_artifacts(run_id)) == ["model", "predictions"]
    assert [a.path for a in client.list_artifacts(run_id, "model")] == ["model/model.pt"]
    listed = {a.path for a in client.list_artifacts(run_id, "predictions")}
    assert listed == {"predictions/pred.npz", "predictions/sub"}
    assert [a.path for a in client.list_artifacts(run_id, "predictions/sub")] == ["predictions/sub/more.txt"]
    assert tracking_store.runs_by_key(uri, EXPERIMENT)["real/Sines/nn/p10_h1_raw"].info.run_id == run_id


def test_rerun_replaces_only_its_own_run(store, files):
    uri, experiment_id = store
    first = _log(uri, "real/Sines/nn/a", 1.0, {"model": files["model"]})
    other = _log(uri, "real/Sines/nn/b", 2.0)
    old_dir = Path(MlflowClient(uri).get_run(first).info.artifact_uri.removeprefix("file://"))
    assert old_dir.exists()
    second = _log(uri, "real/Sines/nn/a", 3.0, {"model": files["model"]})
    assert second != first
    runs = tracking_store.runs_by_key(uri, EXPERIMENT)
    assert set(runs) == {"real/Sines/nn/a", "real/Sines/nn/b"}
    assert runs["real/Sines/nn/a"].info.run_id == second
    assert runs["real/Sines/nn/a"].data.metrics["rmse"] == 3.0
    assert runs["real/Sines/nn/b"].info.run_id == other
    # The replaced run is purged: no deleted row, no artifact folder left.
    assert [r.info.run_id for r in _all_runs(uri, experiment_id, "real/Sines/nn/a")] == [second]
    assert not old_dir.parent.exists()


def test_failed_rerun_keeps_the_previous_run(store, monkeypatch):
    uri, experiment_id = store
    first = _log(uri, "k", 1.0)

    def broken(*args):
        raise OSError("disk full")

    monkeypatch.setattr(run_log, "_log_contents", broken)
    with pytest.raises(OSError, match="disk full"):
        _log(uri, "k", 2.0)
    assert [r.info.run_id for r in _all_runs(uri, experiment_id)] == [first]


def test_non_finite_metrics_are_skipped_and_listed(store):
    uri, _ = store
    metrics = {"rmse": 0.5, "nll": math.nan, "gain": math.inf, "bias": -math.inf}
    run_id = run_log.log_model_run(uri, EXPERIMENT, "k", {}, metrics, {}, {})
    run = MlflowClient(uri).get_run(run_id)
    assert run.data.metrics == {"rmse": 0.5}
    assert run.data.tags[tracking_store.NONFINITE_TAG] == "bias,gain,nll"


def test_report_run_is_replaced_by_key(store, files, tmp_path):
    uri, experiment_id = store
    page = tmp_path / "report.html"
    page.write_text("<html></html>")
    first = run_log.log_report_run(uri, EXPERIMENT, "report", {"report": page}, {"n_runs": 3}, {"git": "abc"})
    second = run_log.log_report_run(uri, EXPERIMENT, "report", {"report": page, "figures": files["predictions"]}, {}, {})
    client = MlflowClient(uri)
    run = client.get_run(second)
    assert run.data.tags["transdyn.run_type"] == "report" and run.info.status == "FINISHED"
    assert [a.path for a in client.list_artifacts(second, "report")] == ["report/report.html"]
    assert second != first
    assert [r.info.run_id for r in _all_runs(uri, experiment_id)] == [second]


def test_retries_only_when_the_database_is_locked(monkeypatch):
    monkeypatch.setattr(connection, "BACKOFF_S", 0.0)
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise MlflowException("(sqlite3.OperationalError) database is locked")
        return "ok"

    assert connection._with_retries(flaky, "test") == "ok" and len(calls) == 3

    def broken():
        calls.append(1)
        raise MlflowException("no such table")

    calls.clear()
    with pytest.raises(MlflowException, match="no such table"):
        connection._with_retries(broken, "test")
    assert len(calls) == 1


# --------------------------------------------------------------- parallel

WORKER = textwrap.dedent(
    """
    import sys, pathlib
    from transdyn.tracking import run_log
    uri, worker, scratch = sys.argv[1], int(sys.argv[2]), pathlib.Path(sys.argv[3])
    def log(j, value):
        art = scratch / f"w{worker}_k{j}_{value}.txt"
        art.write_text(str(value))
        run_log.log_model_run(uri, "transdyn-Sines", f"w{worker}/k{j}", {"worker": worker, "j": j},
                              {"rmse": value}, {"worker": str(worker)}, {"model": art})
    for j in range(8):
        log(j, worker * 100 + j)
        if j == 3:  # re-log an earlier key while the other workers are busy
            log(0, worker * 100 + 50)
    log(0, worker * 100 + 51)
    """
)


def test_parallel_jobs_lose_nothing(store, tmp_path):
    uri, experiment_id = store
    start = time.monotonic()
    workers = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, uri, str(w), str(tmp_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for w in range(4)
    ]
    outputs = [w.communicate(timeout=100) for w in workers]
    elapsed = time.monotonic() - start
    for worker, (_, err) in zip(workers, outputs):
        assert worker.returncode == 0, err
        assert "Traceback" not in err
    runs = tracking_store.runs_by_key(uri, EXPERIMENT)
    expected = {f"w{w}/k{j}": w * 100 + (51 if j == 0 else j) for w in range(4) for j in range(8)}
    assert {key: run.data.metrics["rmse"] for key, run in runs.items()} == expected
    assert all(run.info.status == "FINISHED" for run in runs.values())
    assert all(MlflowClient(uri).list_artifacts(run.info.run_id, "model") for run in runs.values())
    # 32 rows in all: the re-logged runs were purged, none duplicated.
    assert len(_all_runs(uri, experiment_id)) == 32
    print(f"4 processes x 10 logs: {elapsed:.1f} s")


# ------------------------------------------------- credentials, bounded waits


def test_redact_masks_every_userinfo_and_links_drop_it():
    assert connection.redact("http://user:secret@127.0.0.1:5000") == "http://***@127.0.0.1:5000"
    assert connection.redact("https://token@h/x?y=1") == "https://***@h/x?y=1"
    message = "API request to http://u:p@ss@h:1/api/2.0 failed; see https://a:b@c"
    assert connection.redact(message) == "API request to http://***@h:1/api/2.0 failed; see https://***@c"
    assert connection.redact("sqlite:////data/a@b/mlflow.db") == "sqlite:////data/a@b/mlflow.db"   # a path, no userinfo
    assert connection.redact(None) is None
    assert connection.has_userinfo("http://u:p@h") and not connection.has_userinfo("http://h:5000")
    assert ui_links.run_url("http://user:secret@srv:5000", "3", "abc") == "http://srv:5000/#/experiments/3/runs/abc?workflowType=machine_learning"
    assert "secret" not in connection.describe_failure(RuntimeError("http://user:secret@h:1 down\nmore lines"))
    assert connection.describe_failure(RuntimeError("first\nsecond")) == "RuntimeError: first"


@pytest.mark.parametrize("max_wait_s", [1, 3, 5, 10, 20, 30, 120])
def test_http_limits_keep_one_request_within_max_wait(max_wait_s):
    limits = connection.http_limits(max_wait_s)
    worst = connection.request_worst_case_s(limits)
    assert worst <= max(max_wait_s, 2)   # 1 s is the shortest timeout MLflow takes (an int)
    assert limits["MLFLOW_HTTP_RESPECT_RETRY_AFTER_HEADER"] == "false"
    # MLflow's own defaults: minutes per request (unbounded with Retry-After obeyed)
    assert connection.request_worst_case_s({}) == math.inf
    assert connection.request_worst_case_s({"MLFLOW_HTTP_RESPECT_RETRY_AFTER_HEADER": "false"}) > 600


def test_bounded_waits_keeps_the_users_settings_and_restores_the_rest(monkeypatch):
    for name in connection.HTTP_DEFAULTS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "7")
    with connection.bounded_waits(5) as worst:
        assert os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] == "7"            # the user's, kept
        assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "1"
        assert worst == connection.request_worst_case_s() == 2 * 2 * 7
    assert os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] == "7"
    assert "MLFLOW_HTTP_REQUEST_MAX_RETRIES" not in os.environ


def test_preflight_fails_in_seconds_on_a_closed_port():
    with socket.socket() as s:   # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(connection.TrackingUnavailable, match="no MLflow server answers"):
        connection.preflight(f"http://user:secret@127.0.0.1:{port}", timeout_s=2)
    assert time.monotonic() - start < 2
    connection.preflight("sqlite:////nowhere/mlflow.db")   # not a server: nothing to check


def test_runs_by_key_prefers_the_finished_run(store):
    uri, experiment_id = store
    finished = _log(uri, "k", 1.0)
    client = MlflowClient(uri)
    time.sleep(0.01)
    # what a process killed while logging leaves: a newer RUNNING run with the key
    left = client.create_run(experiment_id, tags={tracking_store.KEY_TAG: "k"}).info.run_id
    assert client.get_run(left).info.status == "RUNNING"
    assert tracking_store.runs_by_key(uri, EXPERIMENT)["k"].info.run_id == finished
    # logging the key again replaces both, the RUNNING one included
    again = _log(uri, "k", 2.0)
    assert [r.info.run_id for r in _all_runs(uri, experiment_id, "k")] == [again]


# ------------------------------------------------- the workflow-store check


def _check(uri, tmp_path, records, **cfg):
    """check_store on ``uri`` with runs.json / report_run.json / the trigger in tmp_path/state."""
    state = tmp_path / "state"
    return store_check.check_store({"uri": uri, **cfg}, records, [EXPERIMENT], ["Sines"], state / "runs.json",
                                   state / "report_run.json", state / "store_check.txt")


def _write(path, content):
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content))


def test_check_store_names_what_the_store_lacks_and_writes_the_trigger(store, tmp_path):
    uri, experiment_id = store
    keys = ["real/Sines/b0/nn/p1_h1_raw", "real/Sines/b0/nn/p10_h1_raw", "real/Sines/b0/linear/p1_h1_raw"]
    records = {}
    for key in keys:
        records[key] = tmp_path / "errors" / f"{key}.record.json"
        _write(records[key], {"key": key})
    state, trigger = tmp_path / "state", tmp_path / "state" / "store_check.txt"
    assert _check(uri, tmp_path, records) is None   # nothing logged yet: nothing to check
    ids = {key: _log(uri, key, 1.0) for key in keys}
    report = run_log.log_report_run(uri, EXPERIMENT, "report/Sines", {}, {}, {})
    _write(state / "runs.json", {"uri": uri, "results_name": "x", "experiments": {EXPERIMENT: experiment_id}, "runs": ids})
    _write(state / "report_run.json", {"uri": uri, "datasets": ["Sines"], "runs": {"Sines": report}})
    assert _check(uri, tmp_path, records) is None and not trigger.exists()   # all there

    client = MlflowClient(uri)
    half = client.create_run(experiment_id, tags={tracking_store.KEY_TAG: keys[0]}).info.run_id   # a killed job's
    said = _check(uri, tmp_path, records)
    assert said == (f"transdyn: the MLflow store {connection.sqlite_path(uri)} holds 1 RUNNING run ({keys[0]}) "
                    "left by a killed job: track reruns (then aggregate) and logs what is missing")
    assert trigger.read_text() == said + "\n"
    client.delete_run(half)
    client.delete_run(ids[keys[1]])   # deleted in the UI
    said = _check(uri, tmp_path, records)
    assert "lacks a FINISHED run for 1 of 3 records (real/Sines/b0/nn/p10_h1_raw)" in said and "RUNNING" not in said
    # a record newer than runs.json is left to Snakemake (it reruns track for it anyway)
    os.utime(records[keys[1]], (time.time() + 60, time.time() + 60))
    assert _check(uri, tmp_path, records) is None
    os.utime(records[keys[1]], (0, 0))
    # the report run that report_run.json names is gone, and a key has two runs
    tracking_store.purge_runs(uri, [report])
    _log(uri, keys[1], 2.0)
    later = run_log.log_model_run(uri, EXPERIMENT, "spare", {}, {}, {}, {})
    client.set_tag(later, tracking_store.KEY_TAG, keys[2])
    said = _check(uri, tmp_path, records)
    assert "holds several runs for 1 key (real/Sines/b0/linear/p1_h1_raw)" in said
    assert "lacks 2 runs (real/Sines/b0/nn/p10_h1_raw, ...) named in runs.json or report_run.json" in said
    # no store at all, where runs.json names runs
    db = connection.sqlite_path(uri)
    db.rename(db.with_suffix(".gone"))
    assert _check(uri, tmp_path, records).startswith(f"transdyn: the MLflow store {db} does not exist: track reruns")


def test_check_store_leaves_outages_servers_and_disabled_tracking_alone(store, tmp_path):
    uri, _ = store
    records = {"k": tmp_path / "k.record.json"}
    _write(records["k"], {})
    _write(tmp_path / "state" / "runs.json", {"uri": uri, "failed": "OperationalError: x", "runs": {}})
    assert _check(uri, tmp_path, records) is None    # the outage's advice applies: -R track
    _write(tmp_path / "state" / "runs.json", {"uri": uri, "runs": {"k": "f" * 32}})
    assert "lacks a FINISHED run for 1 of 1 records (k)" in _check(uri, tmp_path, records)
    assert _check(uri, tmp_path, records, enabled=False) is None
    assert _check("http://127.0.0.1:1", tmp_path, records) is None
    db = connection.sqlite_path(uri)
    db.write_bytes(b"not a database" * 100)
    said = _check(uri, tmp_path, records)
    assert said.startswith(f"transdyn: the MLflow store {db} could not be read (") and "\n" not in said


def test_check_store_imports_no_mlflow(store, tmp_path):
    uri, _ = store
    script = textwrap.dedent("""
        import sys
        from transdyn.tracking import store_check
        for enabled in (True, False):
            store_check.check_store({"uri": sys.argv[1], "enabled": enabled}, {}, ["e"], ["Sines"], "runs.json",
                                    "report_run.json", "store_check.txt")
        assert not [m for m in sys.modules if m.split(".")[0] == "mlflow"], "mlflow imported"
    """)
    subprocess.run([sys.executable, "-c", script, uri], check=True, cwd=tmp_path)


def test_check_store_names_a_lost_parent_run(store, tmp_path):
    """runs.json's parent run (one per dataset, every model run its child)
    gone from the store: the check says so, and track reruns to log it anew."""
    uri, experiment_id = store
    key = "real/Sines/b0/nn/p1_h1_raw"
    records = {key: tmp_path / "errors" / f"{key}.record.json"}
    _write(records[key], {"key": key})
    state = tmp_path / "state"
    parent = run_log.log_parent_run(uri, EXPERIMENT, "results/Sines", {}, {}, run_name="x · Sines")
    run_id = _log(uri, key, 1.0)
    _write(state / "runs.json", {"uri": uri, "results_name": "x", "experiments": {EXPERIMENT: experiment_id},
                                 "runs": {key: run_id}, "parents": {"Sines": parent}})
    _write(state / "report_run.json", {"uri": uri, "datasets": ["Sines"], "runs": {}})
    assert _check(uri, tmp_path, records) is None
    tracking_store.purge_runs(uri, [parent])
    assert "lacks 1 run (results/Sines) named in runs.json or report_run.json" in _check(uri, tmp_path, records)
