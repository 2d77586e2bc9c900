"""Real faults, end to end: `kill -9` of the whole snakemake process tree in
training, in track and in aggregate, then what Snakemake tells the user to do
(`--unlock`, then the same command with `--rerun-incomplete`); a model write
killed half-way; a tracking outage; and the same config run twice giving the
same bits.

The workflow runs use the smoke data of Sines on one grid cell (real, p = 1,
h = 1, raw), so that every stage exists and a run takes about a minute. Two
whole runs are made (the module's uninterrupted `reference` and the outage
run, which is also the second run of the same bits); every kill starts from a
copy of the reference and forces only the stage it kills.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from transdyn.evaluation.evaluate import load_errors
from transdyn.methods import Method, get
from transdyn.data.windows import Windows, compute_standardization

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = str(Path(sys.executable).with_name("snakemake"))
SMOKE = REPO / "workflow" / "config" / "smoke.yaml"
ONE_CELL = {"data": {"datasets": ["Sines"]},
            "benchmark": {"variants": ["real"], "horizons": [1], "histories": [1], "averaging": [False]}}


# ----------------------------------------------------------------- a model write killed half-way


def _linear_model(seed: int = 0) -> Method:
    rng = np.random.default_rng(seed)
    observations, actions = rng.normal(size=(3, 200, 9)), rng.normal(size=(3, 200, 3))
    train = Windows(observations, actions, 1, 1, False)
    model = get("linear")(seed=seed)
    return model.fit(train, train, compute_standardization(train))


def test_save_never_leaves_the_destination_without_a_model(tmp_path):
    """A reader polling the model directory while it is rewritten 30 times
    always finds a complete model (the old one or the new one)."""
    target = tmp_path / "p1_h1_raw"
    model = _linear_model()
    model.save(target)
    missing, stop = [], threading.Event()

    def watch():
        while not stop.is_set():
            if not (target / "method.json").exists():
                missing.append(time.perf_counter())

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        for _ in range(30):
            model.save(target)
    finally:
        stop.set()
        watcher.join()
    assert missing == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p1_h1_raw"]   # no temp left


KILLED_SAVE = textwrap.dedent("""
    import sys, time
    from transdyn.methods import Method

    model = Method.load(sys.argv[1])
    cls = type(model)
    original = cls._save_state

    def slow(self, directory):
        original(self, directory)
        (directory / "written").touch()
        time.sleep(60)          # killed here, with the new model half-placed

    cls._save_state = slow
    model.save(sys.argv[1])
""")


def test_save_killed_midway_keeps_the_old_model_and_the_next_save_cleans_up(tmp_path):
    target = tmp_path / "p1_h1_raw"
    _linear_model(seed=0).save(target)
    before = (target / "weights.npz").read_bytes() if (target / "weights.npz").exists() else None
    old_meta = (target / "method.json").read_text()
    proc = subprocess.Popen([sys.executable, "-c", KILLED_SAVE, str(target)])
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".p1_h1_raw.tmp-*/written")):
        assert proc.poll() is None and time.monotonic() < deadline, "the writer never reached its sleep"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (target / "method.json").read_text() == old_meta
    if before is not None:
        assert (target / "weights.npz").read_bytes() == before
    Method.load(target)                      # the old model is whole
    assert len(list(tmp_path.glob(".p1_h1_raw.tmp-*"))) == 1
    _linear_model(seed=1).save(target)       # the next write removes the debris
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p1_h1_raw"]
    assert json.loads((target / "method.json").read_text())["seed"] == 1


KILLED_WRITE = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from transdyn.core.files import write_atomically

    def slow(temp):
        temp.write_text("half")
        time.sleep(60)          # killed here, the temp file half-written

    write_atomically({Path(sys.argv[1]): slow})
""")


def test_a_write_killed_midway_leaves_the_old_file_and_its_temp_is_swept_next_time(tmp_path):
    """A killed aggregate's half-written table must neither replace the old
    one nor be uploaded later with the tables/ folder."""
    from transdyn.core.files import write_atomically

    target = tmp_path / "tables" / "summary.csv"
    write_atomically({target: lambda temp: temp.write_text("old")})
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITE, str(target)])
    deadline = time.monotonic() + 60
    while not [p for p in target.parent.glob(".summary.csv.*.tmp") if p.read_text() == "half"]:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert target.read_text() == "old"
    write_atomically({target: lambda temp: temp.write_text("new")})
    assert target.read_text() == "new" and sorted(p.name for p in target.parent.iterdir()) == ["summary.csv"]


# ------------------------------------------------------------------------ kill -9 of snakemake


def _command(workdir: Path, *overlays: Path) -> list[str]:
    """The run's command line; overlays go into the one --configfile list (a
    second --configfile option would replace the first list, not extend it)."""
    overlay = workdir / "one_cell.yaml"
    overlay.write_text(yaml.safe_dump(ONE_CELL))
    return [SNAKEMAKE, "-s", str(REPO / "Snakefile"), "-j2", "--configfile", str(SMOKE), str(overlay),
            *map(str, overlays), "--directory", str(workdir)]


def _run(args, check=True) -> subprocess.CompletedProcess:
    proc = subprocess.run(args, capture_output=True, text=True, timeout=1200)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def _runs(workdir: Path) -> list:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{workdir}/results/mlflow/mlflow.db")
    experiment = client.get_experiment_by_name("transdyn-emulator-Sines")
    return client.search_runs([experiment.experiment_id], run_view_type=3, max_results=5000)   # ALL


def _outcome_errors(root: Path) -> dict:
    return {str(p.relative_to(root)): load_errors(p)[0] for p in sorted((root / "errors").rglob("*.npz"))}


#: cost.csv columns that measure the machine, not the result (the bytes of a
#: model directory vary with the digits of its method.json's clocks)
COST_CLOCKS = ["fit_seconds", "predict_us_per_window", "model_bytes", "train_peak_rss_mb"]


def _tables(root: Path) -> dict[str, str]:
    """Every table's text; the cost table without its clock columns."""
    import pandas as pd

    tables = {p.name: p.read_text() for p in sorted((root / "tables").glob("*.csv"))}
    if "cost.csv" in tables:
        tables["cost.csv"] = pd.read_csv(root / "tables" / "cost.csv").drop(columns=COST_CLOCKS).to_csv(index=False)
    return tables


def _outcome(workdir: Path) -> dict:
    """What must not depend on interruptions: error arrays, tables, runs."""
    root = workdir / "results/emulator"
    errors = _outcome_errors(root)
    tables = _tables(root)
    runs = _runs(workdir)
    return {"errors": errors, "tables": tables, "runs": runs, "report": (root / "report.html").exists(),
            "root": root, "workdir": workdir}


def _model_files(root: Path) -> dict[str, bytes]:
    """Every file of every saved model but those holding wall-clock timings."""
    timed = {"method.json", "training_log.json"}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / "models").rglob("*"))
            if p.is_file() and p.name not in timed}


def _untimed_meta(root: Path) -> dict:
    out = {}
    for path in sorted((root / "models").rglob("method.json")):
        meta = json.loads(path.read_text())
        for clock in ("fit_seconds", "fit_started_at", "train_peak_rss_mb"):   # when, how long, how much memory
            assert clock in meta, path
            meta.pop(clock)
        out[str(path.relative_to(root))] = meta
    return out


def _same_errors(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        for split in a[key]:
            for name, values in a[key][split].items():
                np.testing.assert_array_equal(values, b[key][split][name], err_msg=f"{key} {split} {name}")


def _check_runs(runs: list, expected_keys: list[str]) -> None:
    """One FINISHED active run per model key, nothing RUNNING, no duplicates."""
    models = [r for r in runs if r.data.tags.get("transdyn.run_type") == "model"]
    active = [r for r in models if r.info.lifecycle_stage == "active"]
    assert sorted(r.data.tags["transdyn.key"] for r in active) == expected_keys
    assert all(r.info.status == "FINISHED" for r in active), [(r.data.tags["transdyn.key"], r.info.status)
                                                               for r in active]
    assert not [r for r in runs if r.info.status == "RUNNING"]
    reports = [r for r in runs if r.data.tags.get("transdyn.run_type") == "report" and r.info.lifecycle_stage == "active"]
    assert len(reports) == 1 and reports[0].info.status == "FINISHED"


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The uninterrupted run."""
    workdir = tmp_path_factory.mktemp("reference")
    _run(_command(workdir))
    return _outcome(workdir)


def _expected_keys(reference: dict) -> list[str]:
    return sorted(r.data.tags["transdyn.key"] for r in reference["runs"]
                  if r.data.tags.get("transdyn.run_type") == "model")


#: the log of the training job the kill interrupts (svgp: the slowest to train)
TRAINING_LOG = "results/emulator/logs/train_svgp/real_Sines_b0_p1_h1_raw.log"


@pytest.mark.workflow
@pytest.mark.faults
def test_kill_9_in_training_then_unlock_and_rerun_incomplete_equals_an_uninterrupted_run(tmp_path, reference):
    """A copy of the uninterrupted run, its svgp models trained again
    (--forcerun train_svgp) and the run killed a second into a training job.
    What Snakemake then asks for (--unlock, the same command with
    --rerun-incomplete) gives the uninterrupted run's errors, tables and runs.
    (Kills of track and aggregate: the tests of a killed rerun below.)"""
    workdir = _copy_tree(reference["workdir"], tmp_path)
    log = workdir / TRAINING_LOG
    log.unlink()
    since: list[float] = []

    def training() -> bool:   # a second after the job's first line
        if not since and log.exists() and log.stat().st_size > 0:
            since.append(time.monotonic())
        return bool(since) and time.monotonic() - since[0] > 1.0

    forced = ["--forcerun", "train_svgp"]
    killed = _kill_when(_command(workdir) + forced, workdir, training)
    assert "(100%) done" not in killed
    assert "fitted in" not in log.read_text()                      # killed while it trained
    _resume_told(workdir, forced)
    outcome = _outcome(workdir)
    assert "fitted in" in log.read_text()                          # trained again, to the end
    _same_errors(outcome["errors"], reference["errors"])
    assert outcome["tables"] == reference["tables"]
    assert outcome["report"]
    _check_runs(outcome["runs"], _expected_keys(reference))
    assert not list((workdir / "results/emulator/models").rglob(".*.tmp-*"))


@pytest.fixture(scope="module")
def outage_run(tmp_path_factory) -> dict:
    """The whole run again, in fresh processes, against an MLflow URI where
    nothing listens (it changes no model, error or figure: only tracking)."""
    import socket

    workdir = tmp_path_factory.mktemp("outage")
    with socket.socket() as probe:          # a port that was free a moment ago: nothing listens
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    down = workdir / "down.yaml"
    down.write_text(yaml.safe_dump({"tracking": {"uri": f"http://127.0.0.1:{port}", "max_wait_s": 5}}))
    started = time.monotonic()
    _run(_command(workdir, down))
    root = workdir / "results/emulator"
    return {"workdir": workdir, "root": root, "seconds": time.monotonic() - started,
            "models": _model_files(root), "meta": _untimed_meta(root),
            "figures": {p.name: p.read_bytes() for p in sorted((root / "figures").glob("*.png"))}}


@pytest.mark.workflow
@pytest.mark.faults
def test_same_config_twice_gives_the_same_bits(outage_run, reference):
    """A second whole run in fresh processes (the outage run): identical error
    arrays, tables, model files and figures."""
    root = outage_run["root"]
    _same_errors(_outcome_errors(root), reference["errors"])
    assert _tables(root) == reference["tables"]
    ours, theirs = outage_run["models"], _model_files(reference["root"])
    assert sorted(ours) == sorted(theirs) and len(ours) > 20
    assert [name for name in ours if ours[name] != theirs[name]] == []
    assert outage_run["meta"] == _untimed_meta(reference["root"])
    figures = sorted((reference["root"] / "figures").glob("*.png"))
    assert any(f.name.startswith("cost_") for f in figures)
    assert sorted(outage_run["figures"]) == [f.name for f in figures]
    for figure in figures:
        if figure.name.startswith("cost_"):   # error against measured fit seconds: a clock on one axis
            continue
        assert outage_run["figures"][figure.name] == figure.read_bytes(), figure.name


@pytest.mark.workflow
@pytest.mark.faults
def test_a_tracking_outage_costs_no_result_and_the_next_run_logs_everything(outage_run, reference):
    """The whole run against an MLflow URI where nothing listens: every result
    is produced and the report says tracking failed; pointing the config back
    at a store reruns `track` (its params changed), which logs every model."""
    workdir, root = outage_run["workdir"], outage_run["root"]
    assert "failed" in json.loads((root / "mlflow/runs.json").read_text())
    html = (root / "report.html").read_text()
    assert "MLflow tracking failed" in html and "--forcerun track" in html
    _same_errors(_outcome_errors(root), reference["errors"])
    assert _tables(root) == reference["tables"]
    assert outage_run["seconds"] < 600
    _run(_command(workdir))                  # the default store again: track and aggregate rerun
    assert "failed" not in json.loads((root / "mlflow/runs.json").read_text())
    _check_runs(_runs(workdir), _expected_keys(reference))
    assert "MLflow tracking failed" not in (root / "report.html").read_text()


# ------------------------------------- a rerun of track or aggregate killed on a complete tree
#
# The user's recoveries (README, "Troubleshooting"): `--forcerun track` after an
# outage or a lost store, `-R aggregate`. Killed with kill -9 part-way, the next
# plain run (after --unlock, with --rerun-incomplete) must leave the store with
# exactly one FINISHED run per record, none RUNNING, and runs.json and the
# report's links naming those runs. Each scenario starts from a copy of the
# module's uninterrupted run (`reference`), so none costs a whole run.

RUNS_JSON, REPORT_RUN = "results/emulator/mlflow/runs.json", "results/emulator/mlflow/report_run.json"


def _copy_tree(source: Path, target: Path) -> Path:
    """A copy of a finished run's workdir. MLflow keeps absolute artifact
    locations in the store: rewritten to the copy's, so that it never logs
    into (or deletes from) the shared tree."""
    shutil.copytree(source, target, symlinks=True, dirs_exist_ok=True)
    db = target / "results/mlflow/mlflow.db"
    with sqlite3.connect(db) as con:
        tables = {name for (name,) in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        for table, column in (("experiments", "artifact_location"), ("runs", "artifact_uri"),
                              ("logged_models", "artifact_location")):
            if table in tables:
                con.execute(f"UPDATE {table} SET {column} = replace({column}, ?, ?)",
                            (str(source), str(target)))
        [(left,)] = con.execute("SELECT count(*) FROM runs WHERE artifact_uri LIKE ?", (f"%{source}%",))
    assert left == 0
    return target


def _store_states(workdir: Path) -> dict[str, list[str]]:
    """{run key: statuses of its active runs}, read with sqlite3 while a job may be writing."""
    db = workdir / "results/mlflow/mlflow.db"
    if not db.exists():
        return {}
    try:
        with sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True, timeout=1) as con:
            rows = con.execute("SELECT t.value, r.status FROM runs r JOIN tags t ON t.run_uuid = r.run_uuid "
                               "WHERE t.key = 'transdyn.key' AND r.lifecycle_stage = 'active'").fetchall()
    except sqlite3.OperationalError:   # the writer holds it, or has not made the tables yet
        return {}
    states: dict[str, list[str]] = {}
    for key, status in rows:
        states.setdefault(key, []).append(status)
    return states


def _counts(states: dict[str, list[str]], keys: list[str]) -> str:
    """The store's runs per key as 'FINISHED/RUNNING: n keys', over the records' keys and the report's."""
    from collections import Counter

    per_key = Counter(f"{states.get(k, []).count('FINISHED')}/{states.get(k, []).count('RUNNING')}"
                      for k in [*keys, "report/Sines"])
    return ", ".join(f"{state} x{n}" for state, n in sorted(per_key.items()))


def _kill_when(args: list[str], workdir: Path, ready) -> str:
    """Run args in their own process group; SIGKILL the whole group once
    ready() holds. Returns the run's output."""
    log = open(workdir / "killed.log", "w")
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 900
    try:
        while not ready():
            if proc.poll() is not None:
                raise AssertionError(f"the run ended (code {proc.returncode}) before the kill point:\n"
                                     f"{(workdir / 'killed.log').read_text()[-3000:]}")
            assert time.monotonic() < deadline
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
        log.close()
    return (workdir / "killed.log").read_text()


def _report_running(workdir: Path) -> bool:
    return "RUNNING" in _store_states(workdir).get("report/Sines", [])


def _aggregate_started(workdir: Path):
    """True a second after Snakemake removed aggregate's outputs (its job began)."""
    since: list[float] = []

    def ready() -> bool:
        if not since and not (workdir / REPORT_RUN).exists():
            since.append(time.monotonic())
        return bool(since) and time.monotonic() - since[0] > 1.0
    return ready


def _check_store_matches(workdir: Path, keys: list[str]) -> None:
    """One FINISHED run per record, none RUNNING; runs.json, report_run.json
    and the report's links name exactly those runs."""
    runs = _runs(workdir)
    _check_runs(runs, keys)
    active = {r.data.tags["transdyn.key"]: r.info.run_id for r in runs if r.info.lifecycle_stage == "active"}
    tracked = json.loads((workdir / RUNS_JSON).read_text())
    assert tracked["runs"] == {k: v for k, v in active.items()
                               if k not in ("report/Sines", "results/Sines") and "#candidate" not in k}
    assert json.loads((workdir / REPORT_RUN).read_text())["runs"] == {"Sines": active["report/Sines"]}
    assert tracked["parents"] == {"Sines": active["results/Sines"]}     # the one parent run, every run its child
    assert {r.data.tags.get("mlflow.parentRunId") for r in runs if r.info.lifecycle_stage == "active"
            and r.data.tags["transdyn.run_type"] in ("model", "report")} == {active["results/Sines"]}
    # an ensemble's members: children of their model run, one FINISHED run each
    members = [r for r in runs if r.info.lifecycle_stage == "active" and r.data.tags["transdyn.run_type"] == "candidate"]
    assert all(r.info.status == "FINISHED" and r.data.tags["mlflow.parentRunId"]
                           == active[r.data.tags["transdyn.key"].split("#")[0]] for r in members)
    assert len({r.data.tags["transdyn.key"] for r in members}) == len(members)
    html = (workdir / "results/emulator/report.html").read_text()
    assert sorted(set(re.findall(r"/runs/([0-9a-f]{32})", html))) == sorted(tracked["runs"].values())


def _resume_told(workdir: Path, options: list[str] = ()) -> str:
    """What Snakemake tells the user after a kill: unlock, then the same
    command (with options) and --rerun-incomplete. Returns what the last
    command printed."""
    refused = _run(_command(workdir) + [*options], check=False)
    said = refused.stdout + refused.stderr
    assert refused.returncode != 0 and ("--unlock" in said or "--rerun-incomplete" in said), said[-2000:]
    _run(_command(workdir) + ["--unlock"])
    done = _run(_command(workdir) + [*options, "--rerun-incomplete"])
    return done.stdout + done.stderr


@pytest.mark.workflow
@pytest.mark.faults
@pytest.mark.parametrize("rerun,point", [
    ("track", "first runs"),      # the store gone (removed, or an outage's): killed once it holds 5 runs
    ("track", "report run"),      # the same, killed while aggregate logs the report's run
    ("aggregate", "start"),       # -R aggregate killed a second into its job
    ("aggregate", "report run"),  # -R aggregate killed while it logs the report's run
])
def test_a_killed_rerun_of_track_or_aggregate_is_finished_by_the_next_run(tmp_path, reference, rerun, point,
                                                                          capsys):
    workdir = _copy_tree(reference["workdir"], tmp_path)
    keys = _expected_keys(reference)
    if rerun == "track":
        shutil.rmtree(workdir / "results/mlflow")
        args = _command(workdir) + ["--forcerun", "track"]
    else:
        args = _command(workdir) + ["-R", "aggregate"]
    if point == "first runs":
        ready = lambda: sum(len(v) for v in _store_states(workdir).values()) >= 5   # noqa: E731
    elif point == "report run":
        ready = lambda: _report_running(workdir)   # noqa: E731
    else:
        ready = _aggregate_started(workdir)
    started = time.monotonic()
    _kill_when(args, workdir, ready)
    killed = _counts(_store_states(workdir), keys)
    if point == "report run":
        assert _report_running(workdir)
    if rerun == "track":
        assert not (workdir / RUNS_JSON).exists() or point == "report run"
    told = _resume_told(workdir)
    # the store lacks runs or holds a RUNNING one: the store check says so (-R aggregate
    # killed early leaves it whole, and aggregate reruns as incomplete)
    assert ("track reruns (then aggregate)" in told) == (point != "start"), told[-3000:]
    if point == "report run":
        assert "holds 1 RUNNING run (report/Sines) left by a killed job" in told, told[-3000:]
    _check_store_matches(workdir, keys)
    assert _tables(workdir / "results/emulator") == reference["tables"]
    assert "Nothing to be done" in _run(_command(workdir) + ["-n"]).stdout
    with capsys.disabled():
        print(f"\n{rerun} killed at {point}: after the kill {killed}; after the rerun "
              f"{_counts(_store_states(workdir), keys)} (FINISHED/RUNNING per key; {time.monotonic() - started:.0f} s)")


@pytest.mark.workflow
@pytest.mark.faults
def test_the_next_plain_run_relogs_what_the_store_lost(tmp_path, reference):
    """The store edited behind the workflow's back while runs.json stays: a
    run deleted (in the UI, say) and a RUNNING run beside a key's FINISHED one
    (a killed writer's). The store check says so in one line, a dry run lists
    track and aggregate, and the plain run repairs the store."""
    from mlflow.tracking import MlflowClient

    workdir = _copy_tree(reference["workdir"], tmp_path)
    keys = _expected_keys(reference)
    tracked = json.loads((workdir / RUNS_JSON).read_text())
    client = MlflowClient(f"sqlite:///{workdir}/results/mlflow/mlflow.db")
    client.delete_run(tracked["runs"][keys[0]])
    [experiment_id] = tracked["experiments"].values()
    client.create_run(experiment_id, tags={"transdyn.key": keys[1], "transdyn.run_type": "model"})
    before = _counts(_store_states(workdir), keys)
    planned = _run(_command(workdir) + ["-n"])
    said = [line for line in (planned.stdout + planned.stderr).splitlines() if line.startswith("transdyn:")]
    assert said == [f"transdyn: the MLflow store {workdir}/results/mlflow/mlflow.db lacks a FINISHED run for 1 of "
                    f"{len(keys)} records ({keys[0]}), holds 1 RUNNING run ({keys[1]}) left by a killed job: "
                    "track reruns (then aggregate) and logs what is missing"], said
    assert re.search(r"^track\s+1$", planned.stdout, re.M) and re.search(r"^aggregate\s+1$", planned.stdout, re.M)
    _run(_command(workdir))
    _check_store_matches(workdir, keys)
    # the FINISHED run beside the RUNNING one is kept (the RUNNING one deleted)
    assert json.loads((workdir / RUNS_JSON).read_text())["runs"][keys[1]] == tracked["runs"][keys[1]]
    assert "Nothing to be done" in _run(_command(workdir) + ["-n"]).stdout
    print(f"\nstore edited: before the run {before}; after it {_counts(_store_states(workdir), keys)}")
