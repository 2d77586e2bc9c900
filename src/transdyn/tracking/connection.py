"""The connection to an MLflow tracking store: which store a URI names, how
long one request may wait, whether a server answers at all, retries while
sqlite is locked, the client, and credentials kept out of every message.

Contract (docs/architecture.md, "Tracking"; the store's own rules are
transdyn.tracking.store's):

* The tracking URI comes from ``MLFLOW_TRACKING_URI``, else the config, else a
  sqlite store at ``results/mlflow/mlflow.db``; artifacts of a sqlite store
  live in ``artifacts/`` beside the database (``results/mlflow/artifacts`` by
  default). For an ``http(s)://`` URI the server decides where artifacts go.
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
import logging
import math
import os
import re
import time
from pathlib import Path
from typing import Iterator, Mapping
from urllib.parse import urlparse

import requests

log = logging.getLogger(__name__)

DEFAULT_DB = Path("results") / "mlflow" / "mlflow.db"
RETRIES = 5
BACKOFF_S = 0.5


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


def _truncate(text: str, limit: int) -> str:
    """``text`` cut to ``limit`` characters, marking the cut."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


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


# --------------------------------------------------------------- the client


def _client(uri: str):
    """An MlflowClient for ``uri`` (imported late: mlflow is slow to import)."""
    from mlflow.tracking import MlflowClient  # heavy: MLflow, imported where used

    return MlflowClient(tracking_uri=uri)
