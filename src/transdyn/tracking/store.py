"""The MLflow store and its experiments: one run per trained model (and per
report), keyed by a stable tag; creating the store, finding a key's run,
purging runs.

Contract (docs/architecture.md, "Tracking"; which store, bounded waits and
credentials: transdyn.tracking.connection; logging a run:
transdyn.tracking.run_log):

* One process writes: the track job creates and migrates the store
  (``init_store``) and logs every model's run; the aggregate job, after it,
  logs the report's. The logging functions refuse to create a store or an
  experiment (they raise and name ``init_store``), so a stray writer fails
  instead of migrating a store twice.
* Every run carries the tag ``transdyn.key``. Logging a key again replaces its
  run: the new run is logged completely first, then the older runs with that
  key are deleted, so a failed rerun leaves the previous result in place.
* Replaced runs are purged (metadata and artifacts, as ``mlflow gc`` does)
  where the store supports hard deletion, i.e. the sqlite store; against a
  server they are only soft-deleted (lifecycle stage ``deleted``, hidden from
  the UI and from default searches) until someone runs ``mlflow gc`` there.
* Only a FINISHED run counts as a key's run (``runs_by_key`` prefers it): a
  process killed while logging leaves a RUNNING run, which the next logging
  of that key replaces and deletes like any older run.
"""

from __future__ import annotations

import contextlib
import json
import logging
from pathlib import Path
from urllib.parse import urlparse

from transdyn.tracking import connection

log = logging.getLogger(__name__)

KEY_TAG = "transdyn.key"
RUN_TYPE_TAG = "transdyn.run_type"   # "model", "report" or "results" (a parent run)
#: MLflow's tag of a child run: its parent's run id (the UI nests the child under it)
PARENT_TAG = "mlflow.parentRunId"
#: the key of an experiment's parent run: one per results tree and dataset,
#: every model run and the report run its children
PARENT_KEY = "results/{dataset}"
#: the report run's key of a dataset (records.track_report logs it)
REPORT_KEY = "report/{dataset}"
NONFINITE_TAG = "transdyn.nonfinite_metrics"
#: MLflow's own tags, which its UI shows as a run's Source, Created by and
#: Description (mlflow.utils.mlflow_tags); "LOCAL": a process on this machine
SOURCE_TAG, SOURCE_TYPE_TAG, COMMIT_TAG = "mlflow.source.name", "mlflow.source.type", "mlflow.source.git.commit"
USER_TAG, NOTE_TAG = "mlflow.user", "mlflow.note.content"


# -------------------------------------------------------------- the store


def init_store(uri: str, artifact_root_uri: str | None, experiment_names: list[str]) -> dict[str, str]:
    """Create/migrate the store and create the missing experiments; return
    ``{name: experiment_id}``. Idempotent; the one writer calls it first
    (see the module docstring).

    Each experiment's artifacts go to ``<artifact_root_uri>/<name>``; with
    ``artifact_root_uri`` None the server (or MLflow's default) decides.
    """
    db = connection.sqlite_path(uri)
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    client = connection._client(uri)
    client.search_experiments(max_results=1)  # creates and migrates the schema
    return {name: _ensure_experiment(client, name, artifact_root_uri) for name in experiment_names}


#: MLflow 3's experiment kind for classic model training: its UI then opens
#: an experiment on the runs table, not on the GenAI traces page
EXPERIMENT_KIND_TAG, EXPERIMENT_KIND = "mlflow.experimentKind", "custom_model_development"


#: a model run's headline metrics, short names that sort before the per-split
#: ones: eq. (2)'s angle error on test_iid and its mean over the transfer splits
HEADLINE = {"iid": "iid.angle", "transfer": "transfer.angle"}
#: the experiment's description (its mlflow.note.content): what a run is and
#: which of its metrics to show, as the runs table shows none unasked
EXPERIMENT_NOTE = (
    "One parent run per results tree (named like 'emulator · Sines'; expand it with the + left of its name) "
    "and, as its children, one run per trained model, named like 'nn p10 h1 raw · real b0' (method, horizon p, "
    "history h, raw or averaged actions, data variant, training block; the stable key is its tag "
    "transdyn.key), and one report run. The links `make ui` prints open the runs table with the metrics "
    f"{HEADLINE['iid']} and {HEADLINE['transfer']} (else add them under Columns): the mean absolute angle "
    "error (rad, eq. 2) on the training block's test rollouts and its mean over the other blocks' (transfer); "
    "the per-split errors are test_iid.mae.angle, test_transfer_1.mae.velocity and so on. Each model run's "
    "model is in the Models tab, loadable by its id as models:/ followed by the id.")


#: the runs table as the printed links open it: a view MLflow's UI shares
#: through an experiment tag mlflow.sharedViewState.<key> and the URL's
#: viewStateShareKey=<key> (its "Share" button writes the same; the state's
#: names are MLflow 3.18's UI's, checked by tests/test_browser.py): the run
#: name wide enough for the longest ("rec-linear-sgd p1000 h10 avg · real b3"),
#: the headline metrics beside it
VIEW_KEY = "transdyn"
VIEW_TAG = f"mlflow.sharedViewState.{VIEW_KEY}"
_HEADLINE_COLUMNS = [f"metrics.`{name}`" for name in HEADLINE.values()]
RUNS_VIEW = {
    "selectedColumns": ["attributes.`Source`", "attributes.`Models`", "attributes.`Dataset`", *_HEADLINE_COLUMNS],
    "columnOrder": ["attributes.`Run Name`", *_HEADLINE_COLUMNS, "runDateAndNestInfo", "attributes.`Dataset`",
                    "attributes.`Duration`", "attributes.`Source`", "attributes.`Models`"],
    "columnWidths": {"attributes.`Run Name`": 320, **{column: 130 for column in _HEADLINE_COLUMNS}},
}


def _ensure_experiment(client, name: str, root: str | None) -> str:
    """The id of experiment ``name``, created (or restored) if need be,
    tagged as a model-training experiment, with its description and the
    runs table's view."""
    tags = {EXPERIMENT_KIND_TAG: EXPERIMENT_KIND, NOTE_TAG: EXPERIMENT_NOTE, VIEW_TAG: json.dumps(RUNS_VIEW)}
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        location = f"{root.rstrip('/')}/{name}" if root else None
        return client.create_experiment(name, artifact_location=location, tags=tags)
    if experiment.lifecycle_stage == "deleted":
        client.restore_experiment(experiment.experiment_id)
    for key, value in tags.items():
        if experiment.tags.get(key) != value:   # a store made before the tag
            client.set_experiment_tag(experiment.experiment_id, key, value)
    return experiment.experiment_id


def _experiment_id(client, uri: str, name: str) -> str:
    """The id of an existing experiment; refuse to create one here: only
    init_store creates experiments (and migrates the store)."""
    experiment = client.get_experiment_by_name(name)
    if experiment is None or experiment.lifecycle_stage != "active":
        raise RuntimeError(f"MLflow experiment {name!r} does not exist in {uri}: run tracking.init_store first")
    return experiment.experiment_id


def _require_store(uri: str) -> None:
    """Refuse to touch a sqlite store that init_store has not created."""
    db = connection.sqlite_path(uri)
    if db is not None and not db.exists():
        raise RuntimeError(f"MLflow store {db} does not exist: run tracking.init_store first")


# ------------------------------------------------------------------ search


def _key_filter(key: str) -> str:
    """search_runs filter for one key (MLflow's grammar has no quote escape)."""
    return f"tags.\"{KEY_TAG}\" = '{key}'"


def validate_key(key: str) -> None:
    """Keys go into a filter string, so quotes would break the search."""
    if not key or "'" in key or '"' in key:
        raise ValueError(f"run key must be non-empty and free of quotes: {key!r}")


def _search_all(client, experiment_id: str, filter_string: str = "") -> list:
    """Every active run matching the filter (search_runs pages at 1000)."""
    runs, token = [], None
    while True:
        page = client.search_runs(
            [experiment_id], filter_string=filter_string, max_results=1000, page_token=token
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def keyed_runs(uri: str, experiment_name: str) -> dict[str, list]:
    """``{key: [Run, ...]}`` for the active keyed runs of an experiment, the
    one that counts first: the newest FINISHED run, else the newest run;
    newest by end time, since a model run's start is its training's start,
    the same for a re-evaluated model. A key has several where a process was
    killed mid-way (a RUNNING run beside the FINISHED one, or an old run not
    yet deleted). Empty if the experiment does not exist."""
    client = connection._client(uri)
    experiment = client.get_experiment_by_name(experiment_name)
    if experiment is None:
        return {}
    runs = _search_all(client, experiment.experiment_id, f"tags.\"{KEY_TAG}\" != ''")
    out: dict[str, list] = {}
    for run in sorted(runs, key=lambda r: (is_finished(r), r.info.end_time or r.info.start_time or 0))[::-1]:
        out.setdefault(run.data.tags[KEY_TAG], []).append(run)
    return out


def runs_by_key(uri: str, experiment_name: str) -> dict:
    """``{key: Run}``: the run that counts of each key (``keyed_runs``)."""
    return {key: runs[0] for key, runs in keyed_runs(uri, experiment_name).items()}


def purge_runs(uri: str, run_ids) -> None:
    """Delete runs (and, on sqlite, their rows and artifacts)."""
    client = connection._client(uri)
    for run_id in run_ids:
        connection._with_retries(lambda: _purge(client, run_id), f"deleting run {run_id}")


def is_finished(run) -> bool:
    """True for a run logged completely (status FINISHED)."""
    return run.info.status == "FINISHED"


# ----------------------------------------------------------------- purging


def _purge(client, run_id: str) -> None:
    """Delete a run; where the store can hard-delete (sqlite), also drop its
    rows and artifacts as ``mlflow gc`` does, so reruns leave no debris."""
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository  # heavy: MLflow, imported where used

    run = client.get_run(run_id)
    models = [client.get_logged_model(output.model_id) for output in (run.outputs.model_outputs if run.outputs else ())]
    for model in models:
        client.delete_logged_model(model.model_id)
    client.delete_run(run_id)
    # MLflow exposes hard deletion only to `mlflow gc` (private store
    # methods); without them (a server), run and models stay soft-deleted.
    store = getattr(getattr(client, "_tracking_client", None), "store", None)
    if not hasattr(store, "_hard_delete_run"):
        return
    for uri in [run.info.artifact_uri, *(m.artifact_location for m in models)]:
        try:
            get_artifact_repository(uri).delete_artifacts()
            _remove_empty_run_dir(uri)
        except Exception as err:  # debris only: the run is already deleted
            log.warning("could not delete artifacts %s of replaced run %s: %s", uri, run_id, err)
    for model in models:
        store._hard_delete_logged_model(model.model_id)
    store._hard_delete_run(run_id)


def _remove_empty_run_dir(artifact_uri: str) -> None:
    """Remove the ``<run_id>/`` folder that a local artifact store leaves
    behind once the run's ``artifacts/`` folder is gone (if now empty)."""
    parsed = urlparse(artifact_uri)
    if parsed.scheme not in ("", "file"):
        return
    with contextlib.suppress(OSError):
        Path(parsed.path).parent.rmdir()
