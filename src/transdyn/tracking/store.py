"""MLflow tracking: one run per trained model (and per report), keyed by a stable tag.

Contract (docs/architecture.md, "Tracking"):

* The tracking URI comes from ``MLFLOW_TRACKING_URI``, else the config, else a
  sqlite store at ``results/mlflow/mlflow.db``; artifacts of a sqlite store
  live in ``artifacts/`` beside the database (``results/mlflow/artifacts`` by
  default). For an ``http(s)://`` URI the server decides where artifacts go.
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
* Waits are bounded: ``bounded_waits`` caps MLflow's HTTP retries, backoff
  and timeouts (where the user has not set them) so that one request gives
  up within ``tracking.max_wait_s``, and ``preflight`` fails in seconds when
  no server answers at an ``http(s)://`` URI.
* Credentials never leave this process: ``redact`` masks the userinfo of a
  URI (and of every URI in a message) wherever one is written or logged;
  links drop it. Give a server's credentials by ``MLFLOW_TRACKING_USERNAME``
  / ``MLFLOW_TRACKING_PASSWORD``, not in the URI.
"""

from __future__ import annotations

import contextlib
import getpass
import json
import logging
import math
import os
import re
import sqlite3
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping
from urllib.parse import urlparse

import requests

from transdyn.core.files import write_atomically
from transdyn.core.revision import git_commit

log = logging.getLogger(__name__)

KEY_TAG = "transdyn.key"
RUN_TYPE_TAG = "transdyn.run_type"   # "model" or "report"
NONFINITE_TAG = "transdyn.nonfinite_metrics"
DEFAULT_DB = Path("results") / "mlflow" / "mlflow.db"
# MLflow 3.18's limits (mlflow.utils.validation); longer params are truncated
# here so that a long config value never makes a whole run fail.
MAX_PARAM_VALUE = 6000
MAX_TAG_VALUE = 8000
BATCH = 100  # params/tags per log_batch call (MLflow's per-batch limit)
HISTORY_BATCH = 1000  # metric values per log_batch call (MLflow's limit)
RETRIES = 5
BACKOFF_S = 0.5
#: MLflow's own tags, which its UI shows as a run's Source, Created by and
#: Description (mlflow.utils.mlflow_tags); "LOCAL": a process on this machine
SOURCE_TAG, SOURCE_TYPE_TAG, COMMIT_TAG = "mlflow.source.name", "mlflow.source.type", "mlflow.source.git.commit"
USER_TAG, NOTE_TAG = "mlflow.user", "mlflow.note.content"


def standard_tags(source: str, note: str | None = None) -> dict[str, str]:
    """MLflow's standard tags of a run logged from ``source`` (the rule or
    script that made it): source name and type, git commit where known, the
    user, and ``note`` as the run's description."""
    tags = {SOURCE_TAG: source, SOURCE_TYPE_TAG: "LOCAL", USER_TAG: _user()}
    commit = git_commit(short=False)
    if commit != "unknown":
        tags[COMMIT_TAG] = commit
    if note:
        tags[NOTE_TAG] = note
    return tags


def _user() -> str:
    """The login name, as MLflow's own fluent API finds it; "unknown" without one."""
    try:
        return getpass.getuser()
    except (KeyError, OSError):   # no passwd entry and no LOGNAME/USER (a bare container)
        return "unknown"


class TrackingUnavailable(RuntimeError):
    """No tracking server answers (raised by ``preflight``)."""


# -------------------------------------------------------------- credentials

# scheme://userinfo@ -- the userinfo may hold a password (RFC 3986: no "/",
# "?" or "#" before the "@" of the authority)
_USERINFO = re.compile(r"(?P<scheme>\b[A-Za-z][A-Za-z0-9+.-]*://)[^/\s?#]+@")


def redact(text: str | None) -> str | None:
    """``text`` (a URI, or a message naming URIs) with every URI's userinfo
    (``user:password@``) replaced by ``***@``; None stays None."""
    if text is None:
        return None
    return _USERINFO.sub(r"\g<scheme>***@", str(text))


def without_userinfo(uri: str) -> str:
    """``uri`` with no userinfo at all (for links: a browser asks itself)."""
    return _USERINFO.sub(r"\g<scheme>", uri)


def has_userinfo(uri: str | None) -> bool:
    """True when a URI carries ``user[:password]@``."""
    return bool(uri) and _USERINFO.search(uri) is not None


def describe_failure(err: BaseException, limit: int = 400) -> str:
    """One redacted line naming what failed: ``Type: first line of message``."""
    lines = str(err).strip().splitlines()
    text = f"{type(err).__name__}: {lines[0].strip()}" if lines else type(err).__name__
    return _truncate(redact(text), limit)


# ------------------------------------------------------------ bounded waits

#: MLflow's HTTP client settings (mlflow.environment_variables) and their
#: defaults in MLflow 3.18: 7 retries, backoff factor 2, jitter 1 s, 120 s per
#: attempt -- minutes per request against a server that is down.
HTTP_DEFAULTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "7", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "2",
                 "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER": "1.0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "120",
                 "MLFLOW_HTTP_RESPECT_RETRY_AFTER_HEADER": "true"}
BACKOFF_MAX_S = 120.0  # urllib3's cap on one backoff sleep
#: set too within ``bounded_waits``: MLflow's client prints every run's URL,
#: built from the raw tracking URI (credentials included) to stdout, and
#: fetches the run once more to do so
QUIET_ENV = {"MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT": "true",
             # a progress bar per model: saving one with its input example loads it back
             "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}


def _backoff_s(retries: int, factor: float, jitter: float) -> float:
    """urllib3 2's sleeps before retries 1..n: 0, then factor * 2**(k-1) plus
    up to ``jitter``, each capped at 120 s."""
    return sum(min(BACKOFF_MAX_S, factor * 2 ** (k - 1) + jitter) for k in range(2, retries + 1))


def http_limits(max_wait_s: float) -> dict[str, str]:
    """MLflow HTTP settings whose worst case per request (every attempt timing
    out on connect and on read, plus the backoff sleeps) is within
    ``max_wait_s``: up to 2 retries, backoff factor 1, no jitter, the
    timeout what is left (at least 1 s), Retry-After headers ignored."""
    wait = max(1, int(max_wait_s))
    retries = 2 if wait >= 20 else 1 if wait >= 4 else 0
    timeout = max(1, int((wait - _backoff_s(retries, 1, 0.0)) // (2 * (retries + 1))))
    return {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": str(retries), "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
            "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER": "0.0", "MLFLOW_HTTP_REQUEST_TIMEOUT": str(timeout),
            "MLFLOW_HTTP_RESPECT_RETRY_AFTER_HEADER": "false"}


def request_worst_case_s(env: Mapping[str, str] | None = None) -> float:
    """Worst-case seconds of one MLflow HTTP request under ``env`` (default:
    os.environ; unset variables take MLflow's defaults). Infinite when
    Retry-After headers are obeyed, since a server may ask for any wait."""
    env = os.environ if env is None else env
    value = {name: env.get(name, default) for name, default in HTTP_DEFAULTS.items()}
    retries = int(value["MLFLOW_HTTP_REQUEST_MAX_RETRIES"])
    backoff = _backoff_s(retries, float(value["MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR"]),
                         float(value["MLFLOW_HTTP_REQUEST_BACKOFF_JITTER"]))
    total = (retries + 1) * 2 * float(value["MLFLOW_HTTP_REQUEST_TIMEOUT"]) + backoff
    obeys = value["MLFLOW_HTTP_RESPECT_RETRY_AFTER_HEADER"].strip().lower() in ("true", "1")
    return math.inf if obeys and retries > 0 else total


@contextlib.contextmanager
def bounded_waits(max_wait_s: float) -> Iterator[float]:
    """Within the block, MLflow's HTTP settings that the user has not set are
    those of ``http_limits(max_wait_s)`` (and ``QUIET_ENV``); yields the
    worst case per request (``request_worst_case_s``). MLflow reads them per
    request, so enter this before the first client call. urllib3's per-retry
    warnings are held back in the block (the caller logs one line if it all
    fails); both are restored on exit."""
    wanted = {**http_limits(max_wait_s), **QUIET_ENV}
    added = {name: value for name, value in wanted.items() if name not in os.environ}
    os.environ.update(added)
    retry_log = logging.getLogger("urllib3.connectionpool")
    level = retry_log.level
    retry_log.setLevel(logging.ERROR)
    try:
        yield request_worst_case_s()
    finally:
        retry_log.setLevel(level)
        for name in added:
            os.environ.pop(name, None)


def preflight(uri: str, timeout_s: float = 5.0) -> None:
    """For an ``http(s)://`` URI, GET ``<uri>/health`` (unauthenticated in
    MLflow, basic-auth app included); raise TrackingUnavailable when nothing
    answers within ``timeout_s`` or the server answers 5xx. Any other answer
    (even 401/404, e.g. a proxy) lets MLflow's own requests decide. No-op for
    other stores."""
    if urlparse(uri).scheme not in ("http", "https"):
        return
    url = without_userinfo(uri).rstrip("/") + "/health"
    insecure = os.environ.get("MLFLOW_TRACKING_INSECURE_TLS", "").strip().lower() in ("true", "1")
    verify = False if insecure else os.environ.get("MLFLOW_TRACKING_SERVER_CERT_PATH") or True
    try:
        response = requests.get(url, timeout=timeout_s, verify=verify, allow_redirects=False)
    except requests.RequestException as err:
        raise TrackingUnavailable(
            f"no MLflow server answers at {url} within {timeout_s:g} s ({type(err).__name__})") from None
    if response.status_code >= 500:
        raise TrackingUnavailable(f"MLflow server at {url} answers HTTP {response.status_code}")


# --------------------------------------------------------------------- URIs


def tracking_uri(configured: str | None = None) -> str:
    """The tracking URI: ``MLFLOW_TRACKING_URI`` wins, then ``configured``,
    else the default sqlite store under ``results/mlflow``.

    Relative sqlite paths are made absolute against the working directory,
    because MLflow resolves them against whatever directory a job runs in.
    """
    uri = os.environ.get("MLFLOW_TRACKING_URI") or configured
    if not uri:
        return _sqlite_uri(Path.cwd() / DEFAULT_DB)
    db = sqlite_path(uri)
    return _sqlite_uri(db) if db is not None else uri


def _sqlite_uri(path: Path) -> str:
    """``sqlite:///`` plus an absolute path (four slashes in all)."""
    return "sqlite:///" + str(path.absolute())


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI (absolute), else None."""
    if not uri.startswith("sqlite:///"):
        return None
    path = uri[len("sqlite:///"):].split("?", 1)[0]
    return Path(path).absolute() if path else None


def artifact_root(uri: str) -> str | None:
    """Where a store's experiments keep artifacts: ``artifacts/`` beside a
    sqlite database, as an absolute ``file://`` URI; None for a server,
    which decides itself."""
    db = sqlite_path(uri)
    return (db.parent / "artifacts").as_uri() if db is not None else None


#: MLflow 3's UI opens in its GenAI mode (traces, evaluations) unless told
#: otherwise, whatever the experiment's kind tag, in a browser that never
#: switched it (tests/test_browser.py); this query selects "Model training".
UI_MODE_QUERY = "?workflowType=machine_learning"


def run_url(uri: str, experiment_id: str, run_id: str, ui: str = "http://127.0.0.1:5000") -> str:
    """Link to a run in the MLflow UI, in its model-training mode. ``uri`` is
    unused for a sqlite store (the UI serves it); for a server URI the server
    itself is the UI. Any credentials in either URI are dropped (the browser
    asks for them)."""
    base = uri if urlparse(uri).scheme in ("http", "https") else ui
    return _ui_page(base, f"experiments/{experiment_id}/runs/{run_id}")


def _ui_page(ui: str, route: str, query: str = UI_MODE_QUERY) -> str:
    """The URL of one of the UI's pages (``route``, e.g. "experiments"),
    without credentials, in model-training mode."""
    return f"{without_userinfo(ui).rstrip('/')}/#/{route}{query}"


def experiments_url(ui: str) -> str:
    """The UI's experiment list, in its model-training mode."""
    return _ui_page(ui, "experiments")


def experiment_pages(db, ui: str) -> list[dict]:
    """[{name, runs, runs_url, models_url}] of every active experiment of the
    sqlite store at db: its number of active runs, and links to its runs
    table (in the view RUNS_VIEW) and its Models tab in model-training
    mode. Read with sqlite3 (no MLflow import); [] where the store does not
    exist yet."""
    db = Path(db)
    if not db.is_file():
        return []
    query = ("SELECT e.experiment_id, e.name, COUNT(r.run_uuid) FROM experiments e LEFT JOIN runs r "
             "ON r.experiment_id = e.experiment_id AND r.lifecycle_stage = 'active' "
             "WHERE e.lifecycle_stage = 'active' GROUP BY e.experiment_id ORDER BY e.name")
    with contextlib.closing(sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True, timeout=10)) as con:
        rows = con.execute(query).fetchall()
    view = f"{UI_MODE_QUERY}&viewStateShareKey={VIEW_KEY}"
    return [{"name": name, "runs": int(n), "runs_url": _ui_page(ui, f"experiments/{eid}/runs", view),
             "models_url": _ui_page(ui, f"experiments/{eid}/models")}
            for eid, name, n in rows if name != "Default" or n]


# ------------------------------------------------------------ retries


def _is_locked_error(err: BaseException) -> bool:
    """True when the error (or one it wraps) is sqlite's 'database is locked'."""
    seen: BaseException | None = err
    while seen is not None:
        if "database is locked" in str(seen):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _with_retries(action, what: str):
    """Run ``action()``, retrying with backoff while sqlite says it is locked
    (another reader, e.g. the UI, can hold it past the busy timeout)."""
    for attempt in range(RETRIES):
        try:
            return action()
        except Exception as err:  # MLflow wraps the OperationalError variously
            if attempt == RETRIES - 1 or not _is_locked_error(err):
                raise
            delay = BACKOFF_S * 2**attempt
            log.warning("%s: database is locked, retrying in %.1f s", what, delay)
            time.sleep(delay)
    raise AssertionError("unreachable")


# -------------------------------------------------------------- the store


def _client(uri: str):
    """An MlflowClient for ``uri`` (imported late: mlflow is slow to import)."""
    from mlflow.tracking import MlflowClient  # heavy: MLflow, imported where used

    return MlflowClient(tracking_uri=uri)


def init_store(uri: str, artifact_root_uri: str | None, experiment_names: list[str]) -> dict[str, str]:
    """Create/migrate the store and create the missing experiments; return
    ``{name: experiment_id}``. Idempotent; the one writer calls it first
    (see the module docstring).

    Each experiment's artifacts go to ``<artifact_root_uri>/<name>``; with
    ``artifact_root_uri`` None the server (or MLflow's default) decides.
    """
    db = sqlite_path(uri)
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    client = _client(uri)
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
    "One run per trained model, named like 'nn p10 h1 raw · real b0' (method, horizon p, history h, raw or "
    "averaged actions, data variant, training block; the stable key is its tag transdyn.key), and one report "
    "run. The links `make ui` prints open the runs table with the metrics "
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
    db = sqlite_path(uri)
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
    client = _client(uri)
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
    client = _client(uri)
    for run_id in run_ids:
        _with_retries(lambda: _purge(client, run_id), f"deleting run {run_id}")


def is_finished(run) -> bool:
    """True for a run logged completely (status FINISHED)."""
    return run.info.status == "FINISHED"


# ----------------------------------------------------------------- logging


def _params(params: Mapping) -> dict[str, str]:
    """Params as strings, truncated to MLflow's value limit."""
    return {str(k): _truncate(str(v), MAX_PARAM_VALUE) for k, v in params.items()}


def _truncate(text: str, limit: int) -> str:
    """``text`` cut to ``limit`` characters, marking the cut."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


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

        source = {k: v for k, v in tags.items() if k.startswith("mlflow.source.") or k == USER_TAG}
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


def _ms(seconds: float | None) -> int | None:
    return None if seconds is None else int(round(float(seconds) * 1000))


def _replace_run(client, uri, experiment_name, key, run_type, params, metrics, tags, artifacts,
                 extras: RunExtras) -> str:
    """Log a complete new run for ``key``, then delete its older runs."""
    from mlflow.entities import RunStatus  # heavy: MLflow, imported where used

    experiment_id = _experiment_id(client, uri, experiment_name)
    old = [r.info.run_id for r in _search_all(client, experiment_id, _key_filter(key))]
    run = client.create_run(experiment_id, start_time=_ms(extras.start_time),
                            tags={KEY_TAG: key, RUN_TYPE_TAG: run_type}, run_name=extras.run_name or key)
    run_id = run.info.run_id
    try:
        _log_contents(client, run, params, metrics, tags, artifacts, extras)
        client.set_terminated(run_id, RunStatus.to_string(RunStatus.FINISHED), end_time=_ms(extras.end_time))
    except BaseException:
        # Keep the previous result: drop the half-logged run, not the old one.
        with contextlib.suppress(Exception):
            _purge(client, run_id)
        raise
    for old_id in old:
        _purge(client, old_id)
    return run_id


def _log_keyed_run(uri, experiment_name, key, run_type, params, metrics, tags, artifacts,
                   extras: RunExtras = RunExtras()) -> str:
    """Validate, then replace the run for ``key``."""
    validate_key(key)
    _require_store(uri)
    finite, skipped = _metrics(metrics)
    all_tags = {str(k): _truncate(str(v), MAX_TAG_VALUE) for k, v in tags.items()}
    if skipped:
        all_tags[NONFINITE_TAG] = ",".join(skipped)
    all_tags.pop(KEY_TAG, None)  # the key is set by create_run, never overridden
    files = check_artifacts(artifacts)
    client = _client(uri)
    return _with_retries(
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


# ------------------------------------------------- the workflow-start check

#: the report run's key of a dataset (records.track_report logs it)
REPORT_KEY = "report/{dataset}"


def _claimed_runs(path) -> dict | None:
    """The runs a runs.json / report_run.json says were logged ({name: run
    id}); None when the file is missing, or says tracking failed or was off
    (an outage is re-logged on the user's word: RELOG_ADVICE)."""
    try:
        content = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if content.get("failed") or content.get("disabled"):
        return None
    return dict(content.get("runs") or {})


def _active_keyed_runs(db: Path, experiments: list[str]) -> list[tuple[str, str, str]]:
    """(run id, key, status) of every active keyed run of the active
    experiments named, read with sqlite3 from MLflow's own tables: no MLflow
    import, milliseconds for thousands of runs. mode=rw never creates a
    database, and may roll back the journal a killed writer left."""
    marks = ",".join("?" * len(experiments))
    query = ("SELECT r.run_uuid, t.value, r.status FROM runs r "
             "JOIN experiments e ON e.experiment_id = r.experiment_id "
             "JOIN tags t ON t.run_uuid = r.run_uuid AND t.key = ? "
             f"WHERE r.lifecycle_stage = 'active' AND e.lifecycle_stage = 'active' AND e.name IN ({marks})")
    with contextlib.closing(sqlite3.connect(f"{db.as_uri()}?mode=rw", uri=True, timeout=10)) as con:
        return [tuple(row) for row in con.execute(query, (KEY_TAG, *experiments))]


def _first(items, what: str) -> str:
    """'2 RUNNING runs (a, ...)': how many, and the first in order."""
    items = sorted(items)
    return f"{len(items)} {what}{'' if len(items) == 1 else 's'} ({items[0]}{', ...' if len(items) > 1 else ''})"


def _what_lacks(rows, considered: list[str], skipped: set[str], named: dict[str, str],
                reports: set[str]) -> list[str]:
    """What a store whose active keyed runs are ``rows`` lacks: a FINISHED
    run of a considered record's key, the runs ``named`` ({key: run id}) but
    for the skipped keys; or what it holds too much of: RUNNING runs and keys
    with several runs (of the considered, named and report keys)."""
    by_key: dict[str, list[str]] = {}
    for _, key, status in rows:
        by_key.setdefault(key, []).append(status)
    finished = {run_id for run_id, _, status in rows if status == "FINISHED"}
    wanted = set(considered) | set(named) | reports
    missing = [key for key in considered if "FINISHED" not in by_key.get(key, ())]
    running = [key for key in wanted if "RUNNING" in by_key.get(key, ())]
    several = [key for key in wanted if len(by_key.get(key, ())) > 1 and key not in running]
    gone = [key for key, run_id in named.items() if run_id not in finished and key not in {*missing, *skipped}]
    lacks = []
    if missing:
        lacks.append(f"lacks a FINISHED run for {len(missing)} of {len(considered)} records "
                     f"({missing[0]}{', ...' if len(missing) > 1 else ''})")
    if running:
        lacks.append(f"holds {_first(running, 'RUNNING run')} left by a killed job")
    if several:
        lacks.append(f"holds several runs for {_first(several, 'key')}")
    if gone:
        lacks.append(f"lacks {_first(gone, 'run')} named in runs.json or report_run.json")
    return lacks


def check_store(tracking_cfg: Mapping, records: Mapping[str, str | os.PathLike], experiments: list[str],
                datasets: list[str], runs_path, report_run_path, trigger_path) -> str | None:
    """The workflow's start check: does the store hold what should be there?
    One line saying what it lacks (None when all is well, or when it cannot
    tell), after writing it to ``trigger_path``, an input of the track rule
    while it exists: being newer than runs.json, it makes Snakemake rerun
    track, and so aggregate, where the store would otherwise never be
    repaired (a killed or interrupted track, a removed or restored store, a
    run deleted in the UI).

    records: {key: record path} of the run's models and rollouts (those on
    disk count);
    experiments: the results tree's experiment names; runs_path, report_run_path:
    what track and aggregate last wrote. Checked:

    * a record on disk with no active FINISHED run of its key -- those newer
      than runs.json are left out: Snakemake reruns track for them anyway;
    * a RUNNING run of a record's or a report's key (a killed job's), or a
      key with several runs (a killed replacement's);
    * a run that runs.json or report_run.json names but the store lacks (or
      the store itself missing), but for records Snakemake reruns track for.

    Only a sqlite store is checked, with sqlite3 (an ``http(s)://`` store
    would need MLflow and a network wait); nothing when tracking is off, or
    when runs.json says tracking failed (the outage advice applies). With
    neither runs.json nor a run of the results tree's experiments in the store,
    nothing was logged yet and there is nothing to check."""
    if not tracking_cfg.get("enabled", True):
        return None
    db = sqlite_path(tracking_uri(tracking_cfg.get("uri")))
    runs_path, report_run_path = Path(runs_path), Path(report_run_path)
    if db is None or (runs_path.exists() and _claimed_runs(runs_path) is None):
        return None
    claimed, reported = _claimed_runs(runs_path), _claimed_runs(report_run_path) or {}
    newest = runs_path.stat().st_mtime if claimed is not None else math.inf
    considered = sorted(key for key, path in records.items()
                        if Path(path).exists() and Path(path).stat().st_mtime <= newest)
    lacks: list[str] = []
    if not db.exists():
        if not claimed and not reported:
            return None
        lacks.append("does not exist")
    else:
        try:
            rows = _active_keyed_runs(db, experiments)
        except sqlite3.Error as err:
            return (f"transdyn: the MLflow store {db} could not be read ({err}), so it was not checked "
                    f"against {runs_path}")
        if claimed is None and not rows:
            return None
        named = {**(claimed or {}), **{REPORT_KEY.format(dataset=d): run_id for d, run_id in reported.items()}}
        # records missing or newer than runs.json: Snakemake reruns track for them anyway
        lacks = _what_lacks(rows, considered, set(records) - set(considered), named,
                            {REPORT_KEY.format(dataset=d) for d in datasets})
    if not lacks:
        return None
    message = (f"transdyn: the MLflow store {db} {', '.join(lacks)}: track reruns (then aggregate) "
               f"and logs what is missing")

    trigger = Path(trigger_path)
    write_atomically({trigger: lambda temp: temp.write_text(message + "\n")})
    return message
