"""A trained model as an MLflow 3 logged model (a pyfunc): logged with its
run, loaded back by MLflow (``runs:/<run id>/<name>`` and ``models:/<model
id>``) it predicts bit for bit what the Method predicts, its metrics name it
and their datasets, replacing its run deletes it, and `mlflow models serve`
answers a request with the same numbers (to JSON's parsing)."""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from transdyn.tracking import connection, run_log, serving, store
from transdyn.data.windows import Windows, compute_standardization
from transdyn.methods.linear import LinearRidge

EXPERIMENT = "transdyn-Serving"
P, H = 10, 2


def _walk(rng, n_rollouts: int, n_steps: int = 400):
    act = rng.normal(size=(n_rollouts, n_steps, 3))
    obs = np.cumsum(0.01 * np.concatenate([act, act, act], axis=2) + 0.001 * rng.normal(size=(n_rollouts, n_steps, 9)),
                    axis=1)
    return obs, act


KEY, NAME = "real/Walk/b0/linear/p10_h2_raw", "linear-p10-h2-raw-real-b0"
#: the data the run saw, as records.py hands it over
DATASETS = [{"name": "Walk_test_iid", "sha256": "ab" * 32, "source": "/data/Walk_test_iid.npz", "context": "test_iid"}]
METRICS = {"test_iid.mae.angle": 0.25, "validation_score": 0.5}


def _frame(test: Windows, rows) -> pd.DataFrame:
    values = np.hstack([test.inputs(rows), test.current(rows)])
    return pd.DataFrame(values, columns=serving.input_columns(test.input_dim))


def _log(uri, model_dir, test):
    return run_log.log_model_run(uri, EXPERIMENT, KEY, {"method": "linear"}, METRICS, {}, {"model": model_dir},
                                 datasets=DATASETS, pyfunc_model=model_dir, model_name=NAME,
                                 input_example=_frame(test, np.arange(3)).to_numpy().tolist(),
                                 run_name="linear p10 h2 raw · real b0")


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """(model, its directory, run id, store uri, test windows) of a linear model logged with its pyfunc."""
    root = tmp_path_factory.mktemp("serving")
    rng = np.random.default_rng(3)
    train, val, test = (Windows(*_walk(rng, n), P, H, False) for n in (3, 1, 2))
    model = LinearRidge(ridge=1e-3).fit(train, val, compute_standardization(train))
    model.save(root / "model")
    uri = f"sqlite:///{root}/mlflow.db"
    store.init_store(uri, connection.artifact_root(uri), [EXPERIMENT])
    return model, root / "model", _log(uri, root / "model", test), uri, test


def _logged_model(uri, run_id):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    run = client.get_run(run_id)
    [output] = run.outputs.model_outputs          # the run page's "Logged models"
    return client, run, client.get_logged_model(output.model_id)


def test_mlflow_loads_the_run_s_model_and_predicts_bit_for_bit(logged, monkeypatch):
    import mlflow.pyfunc

    model, _, run_id, uri, test = logged
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    loaded = mlflow.pyfunc.load_model(f"runs:/{run_id}/{NAME}")
    rows = np.arange(test.n)
    predicted = loaded.predict(_frame(test, rows))
    assert list(predicted.columns) == [f"y_t+p.{name}" for name in serving.OBSERVATIONS]
    np.testing.assert_array_equal(predicted.to_numpy(), model.predict(test.inputs(rows), test.current(rows)))
    names = loaded.metadata.get_input_schema().input_names()
    assert names[:2] == ["x0", "x1"] and names[-1] == "y_t.torque2" and len(names) == test.input_dim + 9
    assert loaded.metadata.metadata["transdyn.method"] == "linear"
    with pytest.raises(Exception, match="y_t"):   # the signature names what is missing
        loaded.predict(_frame(test, rows).iloc[:, :-1])


def test_the_logged_model_is_the_run_s_and_loads_by_its_id(logged, monkeypatch):
    """MLflow 3's logged model: READY, named, its source the run, listed in
    the experiment's models; models:/<id> predicts as the Method; the run's
    metrics name it, a test split's metric also that split's dataset; its
    input example is the rows given."""
    import mlflow.pyfunc

    model, _, run_id, uri, test = logged
    client, run, logged_model = _logged_model(uri, run_id)
    assert (logged_model.name, logged_model.source_run_id, str(logged_model.status)) == (NAME, run_id, "READY")
    listed = client.search_logged_models([run.info.experiment_id])
    assert [m.model_id for m in listed] == [logged_model.model_id]           # the Models tab
    assert logged_model.params["ridge"] == "0.001"
    metrics = {m.key: m for m in logged_model.metrics}
    assert metrics["test_iid.mae.angle"].value == 0.25 and metrics["validation_score"].value == 0.5
    assert (metrics["test_iid.mae.angle"].dataset_name, metrics["test_iid.mae.angle"].dataset_digest) == \
        ("Walk_test_iid", "ab" * 6)
    assert metrics["validation_score"].dataset_name is None
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    loaded = mlflow.pyfunc.load_model(f"models:/{logged_model.model_id}")
    rows = np.arange(test.n)
    np.testing.assert_array_equal(loaded.predict(_frame(test, rows)).to_numpy(),
                                  model.predict(test.inputs(rows), test.current(rows)))
    np.testing.assert_array_equal(np.asarray(loaded.input_example), _frame(test, np.arange(3)).to_numpy())
    assert run.info.run_name == "linear p10 h2 raw · real b0" and run.data.tags[store.KEY_TAG] == KEY


def test_the_logged_model_carries_its_code_and_pinned_requirements(logged):
    """Served in an environment MLflow builds, the model needs transdyn's code
    (code_paths) and its dependencies at this environment's versions."""
    from importlib import metadata
    from urllib.parse import urlparse

    _, _, run_id, uri, _ = logged
    _, _, model = _logged_model(uri, run_id)
    folder = Path(urlparse(model.artifact_location).path)
    copied = folder / "code" / "transdyn"
    assert (copied / "methods" / "linear.py").read_bytes() == Path(sys.modules[LinearRidge.__module__].__file__).read_bytes()
    files = sorted(p.relative_to(copied) for p in copied.rglob("*") if p.is_file())
    assert files == list(serving.code_files()) and Path("tracking/serving.py") in files
    assert Path("methods/svgp.py") in files and Path("data/windows.py") in files   # every method, what they import
    assert not any(p.parts[0] in ("reporting", "stages", "evaluation", "configs") for p in files)
    pins = (folder / "requirements.txt").read_text().split()
    assert f"numpy=={metadata.version('numpy')}" in pins and f"mlflow=={metadata.version('mlflow')}" in pins
    assert f"torch=={metadata.version('torch').split('+')[0]}" in pins and len(pins) >= 15


def test_the_logged_model_loads_from_its_own_code_where_transdyn_is_not_installed(logged, tmp_path):
    """A fresh Python whose transdyn install is hidden loads the logged
    model from its files alone (its code copy on sys.path, put there by
    MLflow) and predicts as the Method."""
    from urllib.parse import urlparse

    model, _, run_id, uri, test = logged
    folder = Path(urlparse(_logged_model(uri, run_id)[2].artifact_location).path)
    rows = np.arange(4)
    np.save(tmp_path / "rows.npy", _frame(test, rows).to_numpy())
    code = (
        "import sys\n"
        "sys.path = [p for p in sys.path if not p.endswith('/src')]\n"       # the editable install's entry
        "sys.meta_path = [f for f in sys.meta_path if 'editable' not in repr(f).lower()]\n"
        "import importlib.util, numpy as np, pandas as pd, mlflow.pyfunc\n"
        "assert importlib.util.find_spec('transdyn') is None\n"
        f"loaded = mlflow.pyfunc.load_model({str(folder)!r})\n"
        f"frame = pd.DataFrame(np.load({str(tmp_path / 'rows.npy')!r}), columns={serving.input_columns(test.input_dim)!r})\n"
        "import transdyn\n"
        f"np.save({str(tmp_path / 'out.npy')!r}, loaded.predict(frame).to_numpy())\n"
        "print(transdyn.__file__)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("code/transdyn/__init__.py") and "/src/" not in done.stdout
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), model.predict(test.inputs(rows), test.current(rows)))


def test_the_logged_model_registers_and_loads_by_its_registered_name(logged, monkeypatch):
    """What the UI's "Register model" does: mlflow.register_model on the
    logged model; version 1 loads and predicts as the Method."""
    import mlflow
    import mlflow.pyfunc

    model, _, run_id, uri, test = logged
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    logged_model = _logged_model(uri, run_id)[2]
    version = mlflow.register_model(f"models:/{logged_model.model_id}", "transdyn-walk-linear")
    assert int(version.version) == 1 and version.source == f"models:/{logged_model.model_id}"
    rows = np.arange(5)
    np.testing.assert_array_equal(
        mlflow.pyfunc.load_model("models:/transdyn-walk-linear/1").predict(_frame(test, rows)).to_numpy(),
        model.predict(test.inputs(rows), test.current(rows)))


def test_replacing_the_run_deletes_its_logged_model_and_files(tmp_path):
    """A key logged again keeps one run and one model: the replaced run's
    logged model is gone from the store (sqlite: purged) with its files."""
    rng = np.random.default_rng(4)
    train, val, test = (Windows(*_walk(rng, n), P, H, False) for n in (3, 1, 2))
    LinearRidge().fit(train, val, compute_standardization(train)).save(tmp_path / "model")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    store.init_store(uri, connection.artifact_root(uri), [EXPERIMENT])
    first = _logged_model(uri, _log(uri, tmp_path / "model", test))[2]
    client, run, second = _logged_model(uri, _log(uri, tmp_path / "model", test))
    assert second.model_id != first.model_id
    assert [m.model_id for m in client.search_logged_models([run.info.experiment_id])] == [second.model_id]
    with sqlite3.connect(tmp_path / "mlflow.db") as db:   # every model row, deleted ones too
        assert [row[0] for row in db.execute("SELECT model_id FROM logged_models")] == [second.model_id]
    assert not Path(first.artifact_location.removeprefix("file://")).exists()
    assert Path(second.artifact_location.removeprefix("file://"), "MLmodel").is_file()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_mlflow_models_serve_answers_with_the_same_predictions(logged):
    model, _, run_id, uri, test = logged
    port = _free_port()
    mlflow_cli = Path(sys.executable).with_name("mlflow")
    # the server execs uvicorn by name: the environment's bin directory goes first on PATH
    env = dict(os.environ, MLFLOW_TRACKING_URI=uri, PATH=f"{mlflow_cli.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    model_id = _logged_model(uri, run_id)[2].model_id     # as docs/operations.md serves it
    server = subprocess.Popen([str(mlflow_cli), "models", "serve", "-m", f"models:/{model_id}",
                               "--env-manager", "local", "-h", "127.0.0.1", "-p", str(port)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                if server.poll() is not None:
                    pytest.fail(f"mlflow models serve exited: {server.stderr.read()[-2000:]}")
                if time.monotonic() > deadline:
                    pytest.fail("mlflow models serve did not answer /ping within 120 s")
                time.sleep(0.5)
        rows = np.arange(5)
        frame = _frame(test, rows)
        body = json.dumps({"dataframe_split": {"columns": list(frame.columns), "data": frame.to_numpy().tolist()}})
        request = urllib.request.Request(f"http://127.0.0.1:{port}/invocations", data=body.encode(),
                                         headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(request, timeout=30) as response:
            answer = json.loads(response.read())
        served = pd.DataFrame(answer["predictions"]).to_numpy()
        # not bit for bit: the server parses JSON numbers with pandas' fast (not
        # round-trip) float parser, one unit in the last place off at most
        np.testing.assert_allclose(served, model.predict(test.inputs(rows), test.current(rows)), rtol=1e-12, atol=1e-15)
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
