"""Logging runs: one MLflow run per trained model (params, metrics, metric
histories, datasets, its logged model, artifacts) and per report, each
replacing the earlier runs of its key.

The rules they keep are transdyn.tracking.store's (docs/architecture.md,
"Tracking"): they refuse a store or an experiment that ``init_store`` has not
created, and a key's new run is logged completely before its older runs are
deleted, so a failed rerun leaves the previous result in place.
"""

from __future__ import annotations

import contextlib
import getpass
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from transdyn.core.revision import git_commit
from transdyn.tracking import connection, store

# MLflow 3.18's limits (mlflow.utils.validation); longer params are truncated
# here so that a long config value never makes a whole run fail.
MAX_PARAM_VALUE = 6000
MAX_TAG_VALUE = 8000
BATCH = 100  # params/tags per log_batch call (MLflow's per-batch limit)
HISTORY_BATCH = 1000  # metric values per log_batch call (MLflow's limit)


def standard_tags(source: str, note: str | None = None) -> dict[str, str]:
    """MLflow's standard tags of a run logged from ``source`` (the rule or
    script that made it): source name and type, git commit where known, the
    user, and ``note`` as the run's description."""
    tags = {store.SOURCE_TAG: source, store.SOURCE_TYPE_TAG: "LOCAL", store.USER_TAG: _user()}
    commit = git_commit(short=False)
    if commit != "unknown":
        tags[store.COMMIT_TAG] = commit
    if note:
        tags[store.NOTE_TAG] = note
    return tags


def _user() -> str:
    """The login name, as MLflow's own fluent API finds it; "unknown" without one."""
    try:
        return getpass.getuser()
    except (KeyError, OSError):   # no passwd entry and no LOGNAME/USER (a bare container)
        return "unknown"


# ----------------------------------------------------------------- contents


def _params(params: Mapping) -> dict[str, str]:
    """Params as strings, truncated to MLflow's value limit."""
    return {str(k): connection._truncate(str(v), MAX_PARAM_VALUE) for k, v in params.items()}


def _metrics(metrics: Mapping) -> tuple[dict[str, float], list[str]]:
    """(finite metrics as floats, names of the non-finite ones skipped):
    MLflow would store NaN/inf but the UI and comparisons choke on them."""
    finite, skipped = {}, []
    for name, value in metrics.items():
        number = float(value)
        if math.isfinite(number):
            finite[str(name)] = number
        else:
            skipped.append(str(name))
    return finite, sorted(skipped)


def check_artifacts(artifacts: Mapping) -> dict[str, Path]:
    """Artifact paths, checked before any run exists (no half-logged runs)."""
    out = {}
    for name, path in artifacts.items():
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"artifact {name!r}: {path} does not exist")
        out[str(name)] = path
    return out


def _history_metrics(histories: Mapping | None, start_ms: int) -> list:
    """MLflow Metric objects of metric histories {key: [(step, value,
    seconds since the start), ...]}; non-finite values are left out."""
    from mlflow.entities import Metric  # heavy: MLflow, imported where used

    return [Metric(str(key), float(value), start_ms + int(round(1000 * elapsed)), int(step))
            for key, points in (histories or {}).items() for step, value, elapsed in points
            if math.isfinite(float(value))]


#: characters of a file's sha256 kept as an MLflow dataset's digest (the
#: store's column holds 36); the whole hash is the input's tag transdyn.sha256
DIGEST_CHARS = 12


def _dataset_inputs(datasets) -> list:
    """MLflow dataset inputs of [{name, sha256, source (a path or URL), context}, ...]."""
    from mlflow.data.dataset_source_registry import resolve_dataset_source  # heavy: MLflow, imported where used
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.entities import DatasetInput, InputTag

    out = []
    for d in datasets or ():
        with warnings.catch_warnings():   # a local path matches two registered file sources: either is right
            warnings.simplefilter("ignore", UserWarning)
            source = resolve_dataset_source(str(d["source"]))
        dataset = MetaDataset(source=source, name=str(d["name"]), digest=str(d["sha256"])[:DIGEST_CHARS])
        out.append(DatasetInput(dataset._to_mlflow_entity(),
                                tags=[InputTag("mlflow.data.context", str(d["context"])),
                                      InputTag("transdyn.sha256", str(d["sha256"]))]))
    return out


@dataclass(frozen=True)
class RunExtras:
    """What a model run holds beyond params, metrics, tags and artifacts.
    start_time / end_time: unix seconds the run stands for (None: the moment
    of logging); histories: {key: [(step, value, seconds since the run's
    start), ...]}; datasets: [{name, sha256, source, context}, ...];
    pyfunc_model: a directory written by Method.save, logged as the run's
    MLflow logged model model_name, with input_example (rows of its input)
    as its example; run_name: the run's name in the UI (None: its key)."""

    start_time: float | None = None
    end_time: float | None = None
    histories: Mapping | None = None
    datasets: list | None = None
    pyfunc_model: str | os.PathLike | None = None
    model_name: str | None = None
    input_example: list | None = None
    run_name: str | None = None


def _split_datasets(datasets) -> dict[str, tuple[str, str]]:
    """{context (test_iid, ...): (dataset name, digest)}, as _dataset_inputs logs them."""
    return {str(d["context"]): (str(d["name"]), str(d["sha256"])[:DIGEST_CHARS]) for d in datasets or ()}


def _final_metrics(metrics: Mapping, now: int, model_id: str | None, datasets) -> list:
    """The run's metrics at step 0; with a logged model, each names it, and
    a test split's ("test_iid.mae.angle") names that split's dataset, so
    that the Models tab shows the model's errors per dataset."""
    from mlflow.entities import Metric  # heavy: MLflow, imported where used

    by_split = _split_datasets(datasets) if model_id else {}
    out = []
    for key, value in metrics.items():
        name, digest = by_split.get(key.split(".", 1)[0], (None, None))
        out.append(Metric(key, value, now, 0, model_id=model_id, dataset_name=name, dataset_digest=digest))
    return out


def _log_contents(client, run, params, metrics, tags, artifacts, extras: RunExtras) -> None:
    """Log params, metrics, tags, metric histories, dataset inputs, the
    logged model and artifacts into an open run."""
    from mlflow.entities import Param, RunTag  # heavy: MLflow, imported where used

    run_id, now = run.info.run_id, int(time.time() * 1000)
    logged = None
    if extras.pyfunc_model is not None:
        from transdyn.tracking import serving   # heavy: imports MLflow's pyfunc

        source = {k: v for k, v in tags.items() if k.startswith("mlflow.source.") or k == store.USER_TAG}
        logged = serving.create_logged_model(client, run.info.experiment_id, run_id,
                                             extras.model_name or "model", extras.pyfunc_model, source)
    history = _history_metrics(extras.histories, run.info.start_time)
    for start in range(0, len(history), HISTORY_BATCH):
        client.log_batch(run_id, metrics=history[start : start + HISTORY_BATCH])
    param_list = [Param(k, v) for k, v in params.items()]
    tag_list = [RunTag(k, v) for k, v in tags.items()]
    metric_list = _final_metrics(metrics, now, logged.model_id if logged else None, extras.datasets)
    for start in range(0, max(len(param_list), len(tag_list), len(metric_list), 1), BATCH):
        client.log_batch(
            run_id,
            metrics=metric_list[start : start + BATCH],
            params=param_list[start : start + BATCH],
            tags=tag_list[start : start + BATCH],
        )
    inputs = _dataset_inputs(extras.datasets)
    if inputs:
        client.log_inputs(run_id, datasets=inputs)
    if logged is not None:
        serving.log_model_files(client, logged, extras.pyfunc_model, extras.input_example)
    for name, path in artifacts.items():
        if path.is_dir():
            client.log_artifacts(run_id, str(path), artifact_path=name)
        else:
            client.log_artifact(run_id, str(path), artifact_path=name)


# --------------------------------------------------------- replacing a run


def _ms(seconds: float | None) -> int | None:
    return None if seconds is None else int(round(float(seconds) * 1000))


def _replace_run(client, uri, experiment_name, key, run_type, params, metrics, tags, artifacts,
                 extras: RunExtras) -> str:
    """Log a complete new run for ``key``, then delete its older runs."""
    from mlflow.entities import RunStatus  # heavy: MLflow, imported where used

    experiment_id = store._experiment_id(client, uri, experiment_name)
    old = [r.info.run_id for r in store._search_all(client, experiment_id, store._key_filter(key))]
    run = client.create_run(experiment_id, start_time=_ms(extras.start_time),
                            tags={store.KEY_TAG: key, store.RUN_TYPE_TAG: run_type}, run_name=extras.run_name or key)
    run_id = run.info.run_id
    try:
        _log_contents(client, run, params, metrics, tags, artifacts, extras)
        client.set_terminated(run_id, RunStatus.to_string(RunStatus.FINISHED), end_time=_ms(extras.end_time))
    except BaseException:
        # Keep the previous result: drop the half-logged run, not the old one.
        with contextlib.suppress(Exception):
            store._purge(client, run_id)
        raise
    for old_id in old:
        store._purge(client, old_id)
    return run_id


def _log_keyed_run(uri, experiment_name, key, run_type, params, metrics, tags, artifacts,
                   extras: RunExtras = RunExtras()) -> str:
    """Validate, then replace the run for ``key``."""
    store.validate_key(key)
    store._require_store(uri)
    finite, skipped = _metrics(metrics)
    all_tags = {str(k): connection._truncate(str(v), MAX_TAG_VALUE) for k, v in tags.items()}
    if skipped:
        all_tags[store.NONFINITE_TAG] = ",".join(skipped)
    all_tags.pop(store.KEY_TAG, None)  # the key is set by create_run, never overridden
    files = check_artifacts(artifacts)
    client = connection._client(uri)
    return connection._with_retries(
        lambda: _replace_run(client, uri, experiment_name, key, run_type, _params(params), finite, all_tags, files,
                             extras),
        f"logging {key}",
    )


def log_model_run(
    uri: str,
    experiment_name: str,
    key: str,
    params: Mapping,
    metrics: Mapping,
    tags: Mapping,
    artifacts: Mapping[str, str | os.PathLike],
    start_time: float | None = None,
    end_time: float | None = None,
    histories: Mapping | None = None,
    datasets: list | None = None,
    pyfunc_model: str | os.PathLike | None = None,
    model_name: str | None = None,
    input_example: list | None = None,
    run_name: str | None = None,
) -> str:
    """Log one trained model's run (replacing any earlier run with ``key``);
    return its run id. ``artifacts`` maps an artifact directory name to a
    file or directory. Non-finite metrics are skipped and named in the tag
    ``transdyn.nonfinite_metrics``. start_time / end_time (unix seconds):
    what the run stands for, the model's training start and its
    evaluation's end, so that MLflow's Duration is the model's cost (None:
    the moment of logging). histories: metric histories {key: [(step,
    value, seconds since start_time), ...]}, e.g. a training curve.
    datasets: the data the model saw, [{name, sha256, source, context}, ...]
    (context: training, validation, test_iid, test_transfer_k).
    pyfunc_model: a directory written by Method.save, also logged as the
    run's MLflow logged model (a pyfunc, transdyn.tracking.serving) named
    model_name, with input_example (a few rows of its input) as its example;
    the run's metrics name that model, a test split's also that split's
    dataset. run_name: the run's name in the UI (None: the key)."""
    extras = RunExtras(start_time, end_time, histories, datasets, pyfunc_model, model_name, input_example,
                       run_name)
    return _log_keyed_run(uri, experiment_name, key, "model", params, metrics, tags, artifacts, extras)


def log_report_run(
    uri: str,
    experiment_name: str,
    key: str,
    files: Mapping[str, str | os.PathLike],
    params: Mapping,
    tags: Mapping,
) -> str:
    """Log the report's run (replacing any earlier one with ``key``): its
    ``files`` as artifacts, plus params and tags; return its run id."""
    return _log_keyed_run(uri, experiment_name, key, "report", params, {}, tags, files)


def log_parent_run(uri: str, experiment_name: str, key: str, params: Mapping, tags: Mapping,
                   run_name: str) -> str:
    """Log an experiment's parent run (run type "results", replacing any
    earlier one with ``key``): the run every model run and the report run of
    the experiment are children of (tag store.PARENT_TAG); return its run id."""
    return _log_keyed_run(uri, experiment_name, key, "results", params, {}, tags, {}, RunExtras(run_name=run_name))


def set_parent(uri: str, run_ids, parent_id: str) -> None:
    """Make the runs ``run_ids`` children of ``parent_id`` (kept runs whose
    parent run was logged anew)."""
    client = connection._client(uri)
    for run_id in run_ids:
        connection._with_retries(lambda: client.set_tag(run_id, store.PARENT_TAG, parent_id),
                                 f"setting the parent of {run_id}")


def log_candidate_run(uri: str, experiment_name: str, key: str, params: Mapping, tags: Mapping,
                      extras: RunExtras) -> str:
    """Log one grid candidate's (or ensemble member's) run, a child of its
    model run (tags carry store.PARENT_TAG): its params and training curves
    (extras.histories), replacing any earlier run with ``key``; return its run id."""
    return _log_keyed_run(uri, experiment_name, key, "candidate", params, {}, tags, {}, extras)
