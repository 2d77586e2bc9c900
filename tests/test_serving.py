"""A trained model as an MLflow pyfunc: logged with its run, loaded back by
MLflow it predicts bit for bit what the Method predicts, and `mlflow models
serve` answers a request with the same numbers (to JSON's parsing)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from transdyn.tracking import serving
from transdyn.tracking import store as tracking
from transdyn.data.windows import Windows, compute_standardization
from transdyn.methods.linear import LinearRidge

EXPERIMENT = "transdyn-Serving"
P, H = 10, 2


def _walk(rng, n_rollouts: int, n_steps: int = 400):
    act = rng.normal(size=(n_rollouts, n_steps, 3))
    obs = np.cumsum(0.01 * np.concatenate([act, act, act], axis=2) + 0.001 * rng.normal(size=(n_rollouts, n_steps, 9)),
                    axis=1)
    return obs, act


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """(model, its directory, run id, store uri, test windows) of a linear model logged with its pyfunc."""
    root = tmp_path_factory.mktemp("serving")
    rng = np.random.default_rng(3)
    train, val, test = (Windows(*_walk(rng, n), P, H, False) for n in (3, 1, 2))
    model = LinearRidge(ridge=1e-3).fit(train, val, compute_standardization(train))
    model.save(root / "model")
    uri = f"sqlite:///{root}/mlflow.db"
    tracking.init_store(uri, tracking.artifact_root(uri), [EXPERIMENT])
    run_id = tracking.log_model_run(uri, EXPERIMENT, "real/Walk/linear/p10_h2_raw", {"method": "linear"}, {}, {},
                                    {"model": root / "model"}, pyfunc_model=root / "model")
    return model, root / "model", run_id, uri, test


def _frame(test: Windows, rows) -> pd.DataFrame:
    values = np.hstack([test.inputs(rows), test.current(rows)])
    return pd.DataFrame(values, columns=serving.input_columns(test.input_dim))


def test_mlflow_loads_the_run_s_model_and_predicts_bit_for_bit(logged, monkeypatch):
    import mlflow.pyfunc

    model, _, run_id, uri, test = logged
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    loaded = mlflow.pyfunc.load_model(f"runs:/{run_id}/{serving.ARTIFACT_PATH}")
    rows = np.arange(test.n)
    predicted = loaded.predict(_frame(test, rows))
    assert list(predicted.columns) == [f"y_t+p.{name}" for name in serving.OBSERVATIONS]
    np.testing.assert_array_equal(predicted.to_numpy(), model.predict(test.inputs(rows), test.current(rows)))
    names = loaded.metadata.get_input_schema().input_names()
    assert names[:2] == ["x0", "x1"] and names[-1] == "y_t.torque2" and len(names) == test.input_dim + 9
    assert loaded.metadata.metadata["transdyn.method"] == "linear"
    with pytest.raises(Exception, match="y_t"):   # the signature names what is missing
        loaded.predict(_frame(test, rows).iloc[:, :-1])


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
    server = subprocess.Popen([str(mlflow_cli), "models", "serve", "-m", f"runs:/{run_id}/{serving.ARTIFACT_PATH}",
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
