"""A trained model as an MLflow pyfunc model, so that MLflow can load, serve
and register it.

The pyfunc wraps the Method interface: its input is one row per window, the
eq. (1) input (``x0 .. x{d-1}``, physical units, the order of
transdyn.data.windows) followed by the current observation y_t
(``y_t.angle0 .. y_t.torque2``); its output is the predicted observation
y_{t+p} (9 columns). ``mlflow.pyfunc.load_model(uri).predict(frame)`` calls
``Method.predict`` on exactly these arrays, so it reproduces the project's
predictions bit for bit.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from transdyn.methods import Method

#: the 9 observations, in the order of every (n, 9) array of the project
OBSERVATIONS = tuple(f"{quantity}{joint}" for quantity in ("angle", "velocity", "torque") for joint in range(3))
#: where the pyfunc model lies among a run's artifacts
ARTIFACT_PATH = "mlflow_model"

try:   # the class is defined only where MLflow is installed (it is, in the lock)
    import mlflow.pyfunc

    class MethodModel(mlflow.pyfunc.PythonModel):
        """Loads the saved Method from the artifact "model" and predicts with it."""

        def load_context(self, context) -> None:
            self.method = Method.load(context.artifacts["model"])
            self.input_dim = int(self.method.stats_.input_mean.size)

        def predict(self, context, model_input, params=None):
            values = np.asarray(getattr(model_input, "values", model_input), dtype=np.float64)
            if values.ndim != 2 or values.shape[1] != self.input_dim + len(OBSERVATIONS):
                raise ValueError(f"expected (n, {self.input_dim + len(OBSERVATIONS)}) rows: {self.input_dim} "
                                 f"eq. (1) inputs then y_t (9), got {values.shape}")

            predicted = self.method.predict(values[:, : self.input_dim], values[:, self.input_dim :])
            return pd.DataFrame(predicted, columns=[f"y_t+p.{name}" for name in OBSERVATIONS])
except ImportError:   # pragma: no cover - mlflow is part of the pinned environment
    MethodModel = None


def input_columns(input_dim: int) -> list[str]:
    """The pyfunc's input column names for an eq. (1) input of input_dim values."""
    return [f"x{i}" for i in range(input_dim)] + [f"y_t.{name}" for name in OBSERVATIONS]


def _signature(input_dim: int):
    from mlflow.models.signature import ModelSignature  # heavy: MLflow, imported where used
    from mlflow.types.schema import ColSpec, Schema

    return ModelSignature(inputs=Schema([ColSpec("double", name) for name in input_columns(input_dim)]),
                          outputs=Schema([ColSpec("double", f"y_t+p.{name}") for name in OBSERVATIONS]))


def model_input_dim(model_dir) -> int:
    """The eq. (1) input width of a saved model, from its standardization file."""
    with np.load(Path(model_dir) / "standardization.npz") as stats:
        return int(stats["input_mean"].size)


def save_pyfunc(model_dir, out_dir) -> Path:
    """Write the MLflow model (MLmodel, signature, the saved Method as its
    artifact) of the model in model_dir to out_dir (which must not exist)."""
    import mlflow.pyfunc  # heavy: MLflow, imported where used

    meta = json.loads((Path(model_dir) / "method.json").read_text())
    mlflow.pyfunc.save_model(
        str(out_dir), python_model=MethodModel(), artifacts={"model": str(model_dir)},
        signature=_signature(model_input_dim(model_dir)), pip_requirements=[],
        metadata={"transdyn.method": meta["method"], "transdyn.setting": meta["setting"]})
    return Path(out_dir)


def log_pyfunc(client, run_id: str, model_dir) -> None:
    """The model in model_dir as a pyfunc under the run's ARTIFACT_PATH."""
    with tempfile.TemporaryDirectory() as tmp:
        client.log_artifacts(run_id, str(save_pyfunc(model_dir, Path(tmp) / ARTIFACT_PATH)), ARTIFACT_PATH)
