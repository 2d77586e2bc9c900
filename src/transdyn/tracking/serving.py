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

import ast
import functools
import json
import re
import shutil
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd

from transdyn.methods import Method

#: the 9 observations, in the order of every (n, 9) array of the project
OBSERVATIONS = tuple(f"{quantity}{joint}" for quantity in ("angle", "velocity", "torque") for joint in range(3))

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


def requirements() -> list[str]:
    """transdyn's declared runtime dependencies, each pinned to the version
    installed here: the environment the pyfunc needs where MLflow builds one
    (`mlflow models serve` without --env-manager local)."""
    declared = [r for r in metadata.requires("transdyn") or [] if "extra ==" not in r]
    names = [re.split(r"[<>=!~ ;\[]", requirement, maxsplit=1)[0] for requirement in declared]
    # a local label (torch's "+cpu") names a wheel index PyPI does not have
    return [f"{name}=={metadata.version(name).split('+')[0]}" for name in names]


#: the package's root folder (src/transdyn)
PACKAGE = Path(__file__).resolve().parents[1]


def _module_file(module: str) -> Path | None:
    """The source file of a transdyn module or package (None: not one)."""
    path = PACKAGE.parent.joinpath(*module.split("."))
    for candidate in (path / "__init__.py", path.with_suffix(".py")):
        if candidate.is_file():
            return candidate
    return None


def _imported(path: Path) -> set[str]:
    """The transdyn modules a source file imports, at any place in it (a
    function's heavy import included) and with a name imported from a
    package that is a module itself."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("transdyn"):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names if _module_file(f"{node.module}.{a.name}"))
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("transdyn"))
    return found


@functools.cache
def code_files() -> tuple[Path, ...]:
    """The package's files a loaded model needs, relative to PACKAGE: this
    module (the pyfunc), every method module (the registry imports all of
    them where a model loads) and what they import, at any depth, with
    their packages' __init__.py; read from the sources, so that a logged
    model carries the quarter of the package it runs, not all of it."""
    todo = [__name__] + [f"transdyn.methods.{p.stem}" for p in (PACKAGE / "methods").glob("*.py")]
    seen: set[str] = set()
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        parts = module.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))   # its packages
        path = _module_file(module)
        if path is not None:
            todo.extend(_imported(path))
    return tuple(sorted({_module_file(m).relative_to(PACKAGE) for m in seen if _module_file(m)}))


def _code_copy(folder: Path) -> Path:
    """code_files in folder/transdyn: the pyfunc's code_paths, which MLflow
    puts on sys.path where it loads the model, so that serving needs no
    install of transdyn itself."""
    for relative in code_files():
        target = folder / "transdyn" / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(PACKAGE / relative, target)
    return folder / "transdyn"


def save_pyfunc(model_dir, out_dir, input_example=None, mlflow_model=None) -> Path:
    """Write the MLflow model (MLmodel, signature, the saved Method as its
    artifact) of the model in model_dir to out_dir (which must not exist).
    input_example: rows of the model's input (input_columns), saved with it;
    mlflow_model: the logged model's MLmodel to fill (its id and run)."""
    import mlflow.pyfunc  # heavy: MLflow, imported where used

    meta = json.loads((Path(model_dir) / "method.json").read_text())
    input_dim = model_input_dim(model_dir)
    example = None if input_example is None else pd.DataFrame(np.asarray(input_example, dtype=np.float64),
                                                              columns=input_columns(input_dim))
    with tempfile.TemporaryDirectory() as tmp:
        mlflow.pyfunc.save_model(
            str(out_dir), python_model=MethodModel(), artifacts={"model": str(model_dir)},
            signature=_signature(input_dim), input_example=example, pip_requirements=requirements(),
            code_paths=[str(_code_copy(Path(tmp)))], mlflow_model=mlflow_model,
            metadata={"transdyn.method": meta["method"], "transdyn.cell": meta["cell"]})
    return Path(out_dir)


def create_logged_model(client, experiment_id: str, run_id: str, name: str, model_dir, tags=None):
    """A PENDING MLflow logged model ``name`` of the run, its params the
    saved model's hyper-parameters, its tags ``tags`` (the run's source)
    and the method: created before the run's metrics, so that they can name
    it (Metric.model_id)."""
    meta = json.loads((Path(model_dir) / "method.json").read_text())
    params = {str(k): json.dumps(v) if isinstance(v, (dict, list)) else str(v)
              for k, v in meta["hyperparameters"].items()}
    return client.create_logged_model(experiment_id, name=name, source_run_id=run_id, params=params,
                                      tags={**(tags or {}), "transdyn.method": meta["method"]},
                                      model_type="dynamics model")


def log_model_files(client, logged, model_dir, input_example=None) -> None:
    """Upload the pyfunc of model_dir as the files of the logged model
    ``logged`` (create_logged_model's), list it among its run's outputs and
    mark it READY: the run page's "Logged models" and the experiment's
    Models tab show it, ``models:/<model id>`` and ``runs:/<run id>/<name>``
    load it."""
    from mlflow.entities import LoggedModelOutput, LoggedModelStatus  # heavy: MLflow, imported where used
    from mlflow.models import Model

    mlmodel = Model(artifact_path=logged.artifact_location, model_uuid=logged.model_id,
                    run_id=logged.source_run_id, model_id=logged.model_id)
    with tempfile.TemporaryDirectory() as tmp:
        folder = save_pyfunc(model_dir, Path(tmp) / "model", input_example, mlflow_model=mlmodel)
        client.log_model_artifacts(logged.model_id, str(folder))
    client.log_outputs(logged.source_run_id, [LoggedModelOutput(logged.model_id, step=0)])
    client.finalize_logged_model(logged.model_id, LoggedModelStatus.READY)
