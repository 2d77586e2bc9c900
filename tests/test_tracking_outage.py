"""Tracking outages provoked for real: a port with nothing listening, a server
that accepts and never answers, a corrupt sqlite file, a track job killed
with SIGKILL mid-upload, and a real basic-auth ``mlflow server`` on
127.0.0.1 that is stopped while the track job logs. In each the job goes on
(runs.json says what failed), gives up within tracking.max_wait_s, leaks no
credentials, and a later track logs every record."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from transdyn.core import grid
from transdyn.tracking import connection, run_log, store
from transdyn.tracking import records as run_records

mlflow = pytest.importorskip("mlflow")
from mlflow.entities import ViewType  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402

LABEL = "emulator"
EXPERIMENT = grid.experiment_name(LABEL, "Sines")
MAX_WAIT_S = 5
MLFLOW = str(Path(sys.executable).with_name("mlflow"))
SERVER_START_S = 180   # ~8 s idle on 2 cores, much more on a loaded machine
N_SERVER_RECORDS = 30  # enough that the server's stop lands while the track job logs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _record(root: Path, key: str, angle: float, n_files: int = 0) -> Path:
    """A model run record as the evaluate job writes it, with real artifacts
    (``n_files`` extra files in the model folder make its upload slow)."""
    variant, dataset, _, method, cell = key.split("/")
    model = root / "models" / key
    model.mkdir(parents=True)
    (model / "method.json").write_text("{}")
    (model / "training_log.json").write_text("[]")
    for i in range(n_files):
        sub = model / "weights" / f"part{i // 500}"
        sub.mkdir(parents=True, exist_ok=True)
        (sub / f"w{i}.bin").write_bytes(b"w")
    errors = root / "errors" / f"{key}.npz"
    errors.parent.mkdir(parents=True, exist_ok=True)
    errors.write_bytes(b"npz")
    path = errors.with_suffix(".record.json")
    path.write_text(json.dumps({
        "key": key, "experiment": grid.experiment_name(LABEL, dataset),
        "params": {"method": method, "variant": variant},
        "metrics": {"test_iid.mae.angle": angle}, "tags": {"data_source": LABEL},
        "artifacts": {"model": str(model), "errors": str(errors), "training_log": str(model / "training_log.json")},
        "evaluated_at": 1.0,
    }))
    return path


def _records(root: Path, n: int) -> list[Path]:
    return [_record(root, f"real/Sines/b0/nn/p{i + 1}_h1_raw", 0.1 * (i + 1)) for i in range(n)]


def _track(records, runs_path: Path, uri: str, **cfg) -> tuple[dict, float]:
    """track_models on ``uri``: (runs.json, seconds it took)."""
    start = time.monotonic()
    run_records.track_models(records, runs_path, {"uri": uri, "max_wait_s": MAX_WAIT_S, **cfg}, LABEL, ["Sines"])
    return json.loads(runs_path.read_text()), time.monotonic() - start


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def _assert_failed(tracked: dict, caplog, what: str) -> None:
    """runs.json and the log of a track job that could not track."""
    assert set(tracked) == {"uri", "results_name", "failed", "experiments", "runs", "parents"}
    assert tracked["experiments"] == {} and tracked["runs"] == {} == tracked["parents"] and what in tracked["failed"]
    assert "\n" not in tracked["failed"]
    failures = [w for w in _warnings(caplog) if "MLflow tracking failed" in w]
    assert len(failures) == 1, _warnings(caplog)
    assert "--forcerun track" in failures[0] and "nothing is lost" in failures[0] and what in failures[0]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)   # an http store's lock file goes to ./results/mlflow
    for name in ("MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD",
                 *connection.HTTP_DEFAULTS, *connection.QUIET_ENV):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture(scope="module")
def template_db(tmp_path_factory) -> Path:
    """A migrated sqlite store, made once (a fresh one takes 10-20 s); no
    experiment, since its artifact location would point into the template."""
    db = tmp_path_factory.mktemp("template") / "mlflow.db"
    store.init_store(connection._sqlite_uri(db), None, [])
    return db


def _sqlite_store(template_db: Path, root: Path) -> str:
    """A copy of the template in ``root``, with the experiment."""
    db = root / "store" / "mlflow.db"
    db.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(template_db, db)
    uri = connection._sqlite_uri(db)
    store.init_store(uri, connection.artifact_root(uri), [EXPERIMENT])
    return uri


def _runs_of(uri: str, view=ViewType.ALL, run_type: str = "model") -> list:
    """The experiment's runs of one type: the model runs (or the parent run, "results")."""
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([experiment.experiment_id], run_view_type=view, max_results=1000)
    return [r for r in runs if r.data.tags.get("transdyn.run_type") == run_type]


# ------------------------------------------------------------ no server


def test_closed_port_the_track_job_gives_up_in_seconds(tmp_path, caplog):
    records = _records(tmp_path, 3)
    caplog.set_level(logging.INFO)
    tracked, elapsed = _track(records, tmp_path / "runs.json", f"http://127.0.0.1:{_free_port()}")
    _assert_failed(tracked, caplog, "no MLflow server answers")
    assert elapsed < MAX_WAIT_S
    assert not any(name in os.environ for name in [*connection.HTTP_DEFAULTS, *connection.QUIET_ENV])   # restored
    assert all(path.exists() for path in records)                            # nothing lost
    print(f"closed port: track gave up after {elapsed:.2f} s (max_wait_s {MAX_WAIT_S})")


@contextlib.contextmanager
def _silent_server():
    """A TCP port whose kernel backlog accepts connections that nobody ever
    answers: every request hangs until its timeout."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(64)
        yield f"http://127.0.0.1:{s.getsockname()[1]}"


def test_a_server_that_never_answers_costs_at_most_max_wait_s(tmp_path, caplog):
    records = _records(tmp_path, 2)
    caplog.set_level(logging.INFO)
    with _silent_server() as uri:
        tracked, elapsed = _track(records, tmp_path / "runs.json", uri)
        _assert_failed(tracked, caplog, "no MLflow server answers")
        assert elapsed < MAX_WAIT_S
        # past the pre-flight (a server that hangs mid-way), MLflow's own
        # client gives up within the bound too: 2 attempts x 1 s read timeout
        with connection.bounded_waits(MAX_WAIT_S) as worst:
            start = time.monotonic()
            with pytest.raises(Exception):
                MlflowClient(uri).search_experiments(max_results=1)
            request_s = time.monotonic() - start
    assert worst <= MAX_WAIT_S and request_s < worst + 1
    print(f"silent server: track gave up after {elapsed:.2f} s; one MLflow request after {request_s:.2f} s "
          f"(worst case {worst:.0f} s)")


# -------------------------------------------------------- corrupt store


def test_a_corrupt_store_fails_nothing_and_a_repaired_one_logs_every_record(tmp_path, template_db, caplog):
    records = _records(tmp_path, 3)
    uri = _sqlite_store(template_db, tmp_path)
    db = connection.sqlite_path(uri)
    db.write_bytes(os.urandom(8192))   # garbage where the database was
    caplog.set_level(logging.INFO)
    tracked, elapsed = _track(records, tmp_path / "runs.json", uri)
    _assert_failed(tracked, caplog, "file is not a database")
    # the store is back (restored from a copy): the rerun logs every record
    shutil.copy(template_db, db)
    tracked, _ = _track(records, tmp_path / "runs.json", uri)
    assert "failed" not in tracked and len(tracked["runs"]) == 3
    runs = _runs_of(uri)
    assert sorted(r.info.run_id for r in runs) == sorted(tracked["runs"].values())
    assert all(r.info.status == "FINISHED" for r in runs)
    [parent] = _runs_of(uri, run_type="results")     # the experiment's one parent run, every model run its child
    assert tracked["parents"] == {"Sines": parent.info.run_id}
    assert {r.data.tags["mlflow.parentRunId"] for r in runs} == {parent.info.run_id}
    print(f"corrupt store: track gave up after {elapsed:.2f} s")


# ------------------------------------------------ a track job killed -9

KILLED_TRACK = textwrap.dedent(
    """
    import sys
    from transdyn.tracking import records as run_records
    uri, runs_path, records = sys.argv[1], sys.argv[2], sys.argv[3:]
    run_records.track_models(records, runs_path, {"uri": uri}, "emulator", ["Sines"])
    """
)


def _half_logged(db: Path) -> list[str]:
    """Runs RUNNING in the store that already carry their record tag: the
    state a job killed during the artifact upload leaves."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)) as con:
            rows = con.execute("SELECT r.run_uuid FROM runs r JOIN tags t ON t.run_uuid = r.run_uuid "
                               "WHERE r.status = 'RUNNING' AND t.key = ?", (run_records.RECORD_TAG,)).fetchall()
    except sqlite3.OperationalError:   # the writer holds the database a moment: ask again
        return []
    return [row[0] for row in rows]


def _artifact_dir(db: Path, run_id: str) -> Path:
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)) as con:
        [(artifact_uri,)] = con.execute("SELECT artifact_uri FROM runs WHERE run_uuid = ?", (run_id,)).fetchall()
    return Path(artifact_uri.removeprefix("file://"))


def test_a_track_job_killed_mid_upload_leaves_no_run_that_counts(tmp_path, template_db):
    uri = _sqlite_store(template_db, tmp_path)
    db = connection.sqlite_path(uri)
    records = [_record(tmp_path, "real/Sines/b0/nn/p1_h1_raw", 0.1, n_files=40000)]
    child = subprocess.Popen([sys.executable, "-c", KILLED_TRACK, uri, str(tmp_path / "killed.json"),
                              *map(str, records)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not _half_logged(db):
            assert child.poll() is None, f"track finished before it could be killed:\n{child.stdout.read()}"
            assert time.monotonic() < deadline, "no run appeared in the store"
            time.sleep(0.02)
        # and its artifact upload has begun
        weights = _artifact_dir(db, _half_logged(db)[0]) / "model" / "weights"
        while next(weights.glob("part*/w*.bin"), None) is None:
            assert child.poll() is None, f"track finished before it could be killed:\n{child.stdout.read()}"
            assert time.monotonic() < deadline, "the artifact upload did not start"
            time.sleep(0.01)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == -signal.SIGKILL
    [half] = _half_logged(db)   # the killed job's run, its record tag already logged
    uploaded = list(_artifact_dir(db, half).rglob("w*.bin"))
    assert 0 < len(uploaded) < 40000   # killed mid-upload

    tracked, _ = _track(records, tmp_path / "runs.json", uri)
    runs = _runs_of(uri)
    assert [r.info.status for r in runs] == ["FINISHED"] and runs[0].info.run_id != half
    assert tracked["runs"] == {"real/Sines/b0/nn/p1_h1_raw": runs[0].info.run_id}
    assert not _half_logged(db)
    print(f"killed after {len(uploaded)} of 40000 artifact files; the rerun replaced the half-logged run")


# ------------------------------------------------------------ credentials


def test_credentials_never_reach_runs_json_the_report_or_the_log(tmp_path, caplog):
    import pandas as pd

    uri = f"http://user:secret@127.0.0.1:{_free_port()}"
    caplog.set_level(logging.DEBUG)
    tracked, _ = _track(_records(tmp_path, 1), tmp_path / "runs.json", uri)
    assert tracked["uri"].startswith("http://***@127.0.0.1:")
    # the report's run (same URI, the server still unreachable)
    outputs = {"report": tmp_path / "report.html", "summary": tmp_path / "tables" / "summary.csv",
               "figure4": {"Sines": tmp_path / "f4.png"}, "figure5": {"Sines": tmp_path / "f5.png"},
               "run": tmp_path / "report_run.json"}
    config = {"tracking": {"uri": uri, "max_wait_s": MAX_WAIT_S}, "benchmark": {"datasets": ["Sines"]},
              "budget": "smoke", "data": {"source": LABEL}}
    found = pd.DataFrame({"dataset": ["Sines"], "id": ["a"], "verdict": ["holds"]})
    run_records.track_report(outputs, config, [{"dataset": "Sines", "tau": 1.0, "low": 1.0, "high": 1.0}], found,
                             figures={"figure4": outputs["figure4"], "figure5": outputs["figure5"]})
    # links, even from a runs.json written with the raw URI
    raw = tmp_path / "raw_runs.json"
    raw.write_text(json.dumps({"uri": uri, "results_name": LABEL, "experiments": {EXPERIMENT: "1"},
                               "runs": {"real/Sines/b0/nn/p1_h1_raw": "abc"}}))
    [(_, link)] = run_records.links(raw, "http://127.0.0.1:5000")
    assert link.startswith("http://127.0.0.1:") and "@" not in link
    written = (tmp_path / "runs.json").read_text() + outputs["run"].read_text() + link + caplog.text
    assert "secret" not in written and "user:" not in written
    assert "***@" in outputs["run"].read_text()


# ------------------------------------------- a real basic-auth mlflow server


class _Server:
    """``mlflow server --app-name basic-auth`` on 127.0.0.1 with its own
    generated admin password, auth database and artifact folder."""

    def __init__(self, root: Path):
        self.root, self.port = root, _free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.password = secrets.token_urlsafe(16)
        ini = root / "auth.ini"
        ini.write_text(textwrap.dedent(f"""\
            [mlflow]
            default_permission = NO_PERMISSIONS
            database_uri = sqlite:///{root}/auth.db
            admin_username = admin
            admin_password = {self.password}
            authorization_function = mlflow.server.auth:authenticate_request_basic_auth
            auth_cache_ttl_seconds = 60
            """))
        self.env = {**os.environ, "MLFLOW_AUTH_CONFIG_PATH": str(ini), "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
                    "MLFLOW_FLASK_SERVER_SECRET_KEY": secrets.token_hex(16)}
        for name in ("MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
            self.env.pop(name, None)
        self.proc = None

    def start(self) -> float:
        """Start it (on the same port and stores as before) and wait for /health."""
        import requests

        start = time.monotonic()
        with open(self.root / "server.log", "a") as log:
            self.proc = subprocess.Popen(
                [MLFLOW, "server", "--app-name", "basic-auth", "--host", "127.0.0.1", "--port", str(self.port),
                 "--backend-store-uri", f"sqlite:///{self.root}/mlflow.db",
                 "--artifacts-destination", str(self.root / "artifacts"), "--workers", "1"],
                stdout=log, stderr=subprocess.STDOUT, env=self.env, cwd=self.root, start_new_session=True)
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"mlflow server exited ({self.proc.returncode}):\n{self.log()}")
            with contextlib.suppress(requests.RequestException):
                if requests.get(f"{self.uri}/health", timeout=2).status_code == 200:
                    return time.monotonic() - start
            if time.monotonic() - start > SERVER_START_S:
                pytest.fail(f"mlflow server not healthy after {SERVER_START_S} s:\n{self.log()}")
            time.sleep(0.5)

    def stop(self) -> None:
        """Terminate it for real (the whole process group) and wait until it is gone."""
        if self.proc is None or self.proc.poll() is not None:
            return
        for sig, wait_s in ((signal.SIGTERM, 30), (signal.SIGKILL, 10)):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=wait_s)
                return
            except subprocess.TimeoutExpired:
                continue

    def log(self) -> str:
        return (self.root / "server.log").read_text()[-3000:]


@pytest.fixture
def auth_server(tmp_path):
    pytest.importorskip("flask_wtf", reason="mlflow's basic-auth app needs Flask-WTF (mlflow[auth])")
    root = tmp_path / "server"
    root.mkdir()
    server = _Server(root)
    try:
        yield server
    finally:
        server.stop()


def _login(monkeypatch, password: str | None) -> None:
    if password is None:
        monkeypatch.delenv("MLFLOW_TRACKING_USERNAME", raising=False)
        monkeypatch.delenv("MLFLOW_TRACKING_PASSWORD", raising=False)
    else:
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "admin")
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", password)


@pytest.mark.workflow
@pytest.mark.faults
def test_basic_auth_server_login_refusal_outage_and_recovery(auth_server, tmp_path, monkeypatch, caplog, capsys):
    server = auth_server
    started_s = server.start()
    timings = []
    caplog.set_level(logging.INFO)

    # the right credentials, by environment: the store and a run with artifacts
    _login(monkeypatch, server.password)
    experiments = store.init_store(server.uri, None, [EXPERIMENT])
    artifact = tmp_path / "model.pt"
    artifact.write_text("weights")
    run_id = run_log.log_model_run(server.uri, EXPERIMENT, "probe", {"p": 1}, {"rmse": 0.5}, {}, {"model": artifact})
    client = MlflowClient(server.uri)
    assert client.get_run(run_id).info.status == "FINISHED"
    assert [a.path for a in client.list_artifacts(run_id, "model")] == ["model/model.pt"]

    # no credentials, then a wrong password: refused fast, one line, nothing secret
    records = _records(tmp_path / "records", N_SERVER_RECORDS)
    for password in (None, "wrong-" + secrets.token_hex(4)):
        _login(monkeypatch, password)
        caplog.clear()
        tracked, elapsed = _track(records, tmp_path / "runs.json", server.uri)
        _assert_failed(tracked, caplog, "401")
        assert elapsed < MAX_WAIT_S
        assert server.password not in (tmp_path / "runs.json").read_text() + caplog.text
        timings.append(f"basic-auth, password {password and 'wrong' or 'none'}: refused after {elapsed:.2f} s")

    # the server stops for real while the track job logs
    _login(monkeypatch, server.password)
    caplog.clear()
    (tmp_path / "runs.json").unlink()
    outcome = []
    job = threading.Thread(target=lambda: outcome.append(_track(records, tmp_path / "runs.json", server.uri)))
    job.start()
    deadline = time.monotonic() + 120
    while not [r for r in _runs_of(server.uri) if r.data.tags.get(store.KEY_TAG, "").startswith("real/")]:
        assert job.is_alive() and time.monotonic() < deadline, "no model run logged before the stop"
        time.sleep(0.05)
    server.stop()
    stopped = time.monotonic()
    job.join(timeout=120)
    after_stop_s = time.monotonic() - stopped
    assert not job.is_alive() and outcome, "the track job raised"
    tracked = outcome[0][0]
    _assert_failed(tracked, caplog, "")
    assert after_stop_s < MAX_WAIT_S
    timings.append(f"server stopped mid-way: the track job gave up {after_stop_s:.2f} s after the server exited "
                   f"({tracked['failed'][:120]})")

    # the outage path on the now-dead URI
    caplog.clear()
    tracked, elapsed = _track(records, tmp_path / "runs.json", server.uri)
    _assert_failed(tracked, caplog, "no MLflow server answers")
    assert elapsed < MAX_WAIT_S
    timings.append(f"dead server: gave up after {elapsed:.2f} s")

    # the server is back: the rerun logs every record, one FINISHED run per key
    restarted_s = server.start()
    tracked, elapsed = _track(records, tmp_path / "runs.json", server.uri)
    assert "failed" not in tracked and tracked["experiments"] == experiments and len(tracked["runs"]) == N_SERVER_RECORDS
    runs = [r for r in _runs_of(server.uri, ViewType.ACTIVE_ONLY) if r.data.tags[store.KEY_TAG] != "probe"]
    assert sorted(r.info.run_id for r in runs) == sorted(tracked["runs"].values())
    assert all(r.info.status == "FINISHED" for r in runs)
    timings.append(f"server up in {started_s:.1f} s, again in {restarted_s:.1f} s; re-logged {N_SERVER_RECORDS} records "
          f"in {elapsed:.1f} s")

    # credentials in the URI itself (discouraged, but it must not leak): a new record is logged
    _login(monkeypatch, None)
    caplog.clear()
    capsys.readouterr()
    secret_uri = server.uri.replace("http://", f"http://admin:{server.password}@")
    records.append(_record(tmp_path / "records", "sim/Sines/b0/nn/p1_h1_raw", 0.5))
    tracked, _ = _track(records, tmp_path / "runs.json", secret_uri)
    assert "failed" not in tracked and len(tracked["runs"]) == N_SERVER_RECORDS + 1
    shown = capsys.readouterr()
    written = (tmp_path / "runs.json").read_text() + caplog.text + shown.out + shown.err
    _login(monkeypatch, server.password)
    for run in _runs_of(server.uri):   # nor in what MLflow holds
        written += json.dumps({**run.data.params, **run.data.tags, "name": run.info.run_name})
    assert server.password not in written and "sim/Sines/b0/nn/p1_h1_raw" in written
    with capsys.disabled():
        print("\n" + "\n".join(timings))
