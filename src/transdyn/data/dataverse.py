"""A small client for a Dataverse installation's native API (Edmond is one).

Two calls of the documented API are used:

* ``GET {base_url}/api/datasets/:persistentId/?persistentId=doi:{doi}``: the
  dataset's latest version, with its files (id, name, size, MD5);
* ``GET {base_url}/api/access/datafile/{id}``: one file's bytes (installations
  that keep files in an object store answer 303 to a storage URL; it is followed).

``download`` caches a file under its release name, checks it against the MD5
the installation lists (and a pinned sha256 when there is one), retries a few
times after transient failures (HTTP 5xx, a dropped connection, a body that
arrives truncated or corrupted) and never leaves a partial file in the cache.
Its errors are DataverseError with a one-line message naming the file, the
URL, the config key to look at and the problem. A plain-http base_url is
refused before any request unless the caller allows it (``allow_http``,
config ``data.edmond.allow_http``): the listing that names the checksums
would travel unprotected.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

from transdyn.data.recordings import sha256_of
from transdyn.core.files import write_json
import requests
from urllib3.exceptions import IncompleteRead, NewConnectionError, ReadTimeoutError
import pooch

log = logging.getLogger(__name__)

BACKOFF_S = 0.5  # wait before the first retry; doubles for each further one
MAX_BACKOFF_S = 8.0  # longest single wait
MAX_TOTAL_WAIT_S = 30.0  # longest total wait over the retries of one request
_RECORD_SUFFIX = ".dataverse.json"  # beside a cached file: where it came from
_ADVICE = "or use data.source: local/emulator"  # ends every error about the server

T = TypeVar("T")


class DataverseError(RuntimeError):
    """A file could not be listed or downloaded (one-line message)."""


class _Transient(Exception):
    """A failure worth another try (5xx, dropped connection, bad body); message only."""


@dataclass(frozen=True)
class ReleaseFile:
    """One file of a dataset as the installation lists it."""

    name: str
    id: int
    size: int
    md5: str | None  # hex digest; None when the installation lists no MD5


def dataset_url(base_url: str, doi: str) -> str:
    """The native API URL of the dataset with this DOI (without the ``doi:`` prefix)."""
    return f"{base_url.rstrip('/')}/api/datasets/:persistentId/?persistentId=doi:{doi}"


def datafile_url(base_url: str, file_id: int) -> str:
    """The native API URL that answers a file's bytes (possibly by a redirect)."""
    return f"{base_url.rstrip('/')}/api/access/datafile/{file_id}"


def check_base_url(base_url: str, allow_http: bool = False) -> None:
    """Refuse a base_url that is not https (plain http only when allow_http), before any request."""
    scheme = str(base_url).split("://", 1)[0].lower() if "://" in str(base_url) else ""
    if scheme == "https" or (scheme == "http" and allow_http):
        return
    if scheme == "http":
        raise DataverseError(
            f"data.edmond.base_url {base_url} is plain http, refused before any request "
            "(files and checksums would travel unprotected): use https, or set data.edmond.allow_http: true "
            "for a trusted local server"
        )
    raise DataverseError(f"data.edmond.base_url {base_url!r} is not an https:// URL, refused before any request")


# --- errors and retries ---------------------------------------------------------------------


def _causes(error: BaseException):
    """error, then what it wraps (args, __cause__, __context__, .reason), depth first."""
    seen: set[int] = set()
    stack = [error]
    while stack:
        current = stack.pop()
        if id(current) in seen:
            continue
        seen.add(id(current))
        yield current
        inner = [arg for arg in getattr(current, "args", ()) if isinstance(arg, BaseException)]
        for attr in ("reason", "__cause__", "__context__"):
            value = getattr(current, attr, None)
            if isinstance(value, BaseException):
                inner.append(value)
        stack.extend(reversed(inner))


def _os_reason(error: BaseException) -> str:
    """The OS's words for a failed connection, e.g. 'connection refused'."""
    for cause in _causes(error):
        if isinstance(cause, ConnectionRefusedError) or "refused" in str(cause).lower():
            return "connection refused"
    for cause in _causes(error):
        if type(cause).__name__ == "NameResolutionError" or "resolve" in str(cause).lower():
            return "host name could not be resolved"
    text = str(error).splitlines()[0] if str(error) else type(error).__name__
    return f"cannot connect ({text[:200]})"


def _classify(error: Exception, timeout_s: float) -> Exception:
    """Map a requests failure to _Transient (try again) or DataverseError (give up).

    The message is the problem alone; callers add the file, URL and config key.
    """
    if isinstance(error, requests.HTTPError) and error.response is not None:
        status = error.response.status_code
        text = f"HTTP {status} {error.response.reason or ''}".rstrip()
        return _Transient(text) if status >= 500 else DataverseError(text)
    causes = list(_causes(error))
    if isinstance(error, requests.Timeout) or any(isinstance(c, ReadTimeoutError) for c in causes):
        return DataverseError(f"no answer within {timeout_s} s (data.edmond.timeout_s)")
    if any(isinstance(c, NewConnectionError) for c in causes):
        return DataverseError(_os_reason(error))  # nothing listens: another try will not help
    if isinstance(error, (requests.exceptions.ChunkedEncodingError, requests.exceptions.ContentDecodingError)):
        short = [c for c in causes if isinstance(c, IncompleteRead)]
        if short:
            detail = f"{short[0].partial} bytes read, {short[0].expected} more expected"
        else:
            detail = _first_line(error)
        return _Transient(f"body truncated, connection broken ({detail})")
    if isinstance(error, requests.ConnectionError):
        return _Transient(f"connection dropped ({_first_line(error)})")
    return DataverseError(f"{type(error).__name__}: {_first_line(error)}")


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0][:300] if text else type(error).__name__


def _backoff(try_index: int, waited: float) -> float:
    """Seconds to wait before try try_index + 1 (0-based index of the try that failed)."""
    return max(0.0, min(BACKOFF_S * 2**try_index, MAX_BACKOFF_S, MAX_TOTAL_WAIT_S - waited))


def _with_retries(attempt: Callable[[], T], retries: int, fail: Callable[[str], DataverseError], what: str) -> T:
    """Run attempt; after a _Transient failure wait (doubling) and run it again, retries times.

    fail(problem) makes the error raised for a failure: at once for a
    DataverseError, after the last try for a _Transient.
    """
    tries = 1 + max(0, int(retries))
    waited = 0.0
    for index in range(tries):
        try:
            result = attempt()
        except DataverseError as error:
            raise fail(str(error)) from error
        except _Transient as error:
            if index == tries - 1:
                raise fail(
                    f"{error}, after {tries} tries and {waited:.1f} s of waiting (data.edmond.retries = {retries})"
                ) from error
            wait = _backoff(index, waited)
            log.warning("%s: %s; try %d of %d in %.1f s", what, error, index + 2, tries, wait)
            time.sleep(wait)
            waited += wait
        else:
            if index:
                log.info("%s: succeeded on try %d of %d after %.1f s of waiting", what, index + 1, tries, waited)
            return result
    raise AssertionError("unreachable")


# --- listing --------------------------------------------------------------------------------


def _parse_files(payload, url: str) -> dict[str, ReleaseFile]:
    """The files of a dataset call's JSON answer, by file name."""
    try:
        entries = payload["data"]["latestVersion"]["files"]
    except (KeyError, TypeError) as error:
        raise DataverseError(f"unexpected JSON from {url}: no data.latestVersion.files") from error
    files = {}
    for entry in entries:
        try:
            datafile = entry["dataFile"]
            name = entry.get("label") or datafile["filename"]  # the name in this version
            checksum = datafile.get("checksum") or {}
            md5 = datafile.get("md5")
            if not md5 and str(checksum.get("type", "")).upper() == "MD5":
                md5 = checksum.get("value")
            files[name] = ReleaseFile(
                name=name, id=int(datafile["id"]), size=int(datafile.get("filesize", -1)), md5=md5 or None
            )
        except (KeyError, TypeError, ValueError) as error:
            raise DataverseError(f"unexpected JSON from {url}: a file entry without {error}") from error
    return files


def _list(base_url: str, doi: str, timeout_s: float, retries: int, subject: str) -> dict[str, ReleaseFile]:
    url = dataset_url(base_url, doi)

    def attempt() -> dict[str, ReleaseFile]:
        try:
            response = requests.get(url, timeout=timeout_s)
        except requests.RequestException as error:
            raise _classify(error, timeout_s) from error
        if response.status_code == 404:
            raise DataverseError(
                f"DOI not found on {base_url.rstrip('/')} (HTTP 404{_server_message(response)})"
            )
        try:
            response.raise_for_status()
        except requests.HTTPError as error:
            raise _classify(error, timeout_s) from error
        try:
            payload = response.json()
        except ValueError as error:
            content_type = response.headers.get("Content-Type", "?")
            raise DataverseError(
                f"invalid JSON ({content_type}, {len(response.content)} bytes): "
                "is data.edmond.base_url a Dataverse installation?"
            ) from error
        return _parse_files(payload, url)

    def fail(problem: str) -> DataverseError:
        return DataverseError(
            f"could not list the files of doi:{doi}{subject} from {url}: {problem}; "
            f"check data.edmond.base_url and data.edmond.doi, {_ADVICE}"
        )

    return _with_retries(attempt, retries, fail, f"listing doi:{doi}")


def _server_message(response) -> str:
    try:
        message = response.json().get("message")
    except (ValueError, AttributeError):
        return ""
    return f": {str(message).splitlines()[0][:200]}" if message else ""


def list_files(
    base_url: str, doi: str, timeout_s: float = 60, retries: int = 3, allow_http: bool = False
) -> dict[str, ReleaseFile]:
    """The files of the latest version of dataset ``doi`` on a Dataverse installation.

    base_url: the installation, e.g. "https://edmond.mpg.de"; doi: without "doi:".
    allow_http: accept a plain-http base_url (else refused, see check_base_url).
    Returns file name -> ReleaseFile (id, size, MD5). Raises DataverseError.
    """
    check_base_url(base_url, allow_http)
    return _list(base_url, doi, timeout_s, retries, "")


# --- the cache ------------------------------------------------------------------------------


def _record_path(cache_dir: Path, filename: str) -> Path:
    return cache_dir / f"{filename}{_RECORD_SUFFIX}"


def cached_record(cache_dir: str | os.PathLike, filename: str) -> dict | None:
    """Where the cached filename came from (doi, base_url, url, file_id, md5, size), or None.

    None when the file was not downloaded by ``download`` (e.g. put there by hand).
    """
    try:
        return json.loads(_record_path(Path(cache_dir), filename).read_text())
    except (OSError, ValueError):
        return None


def evict(cache_dir: str | os.PathLike, filename: str) -> None:
    """Remove a cached file and its record (the next download fetches it again)."""
    (Path(cache_dir) / filename).unlink(missing_ok=True)
    _record_path(Path(cache_dir), filename).unlink(missing_ok=True)


def _write_record(cache_dir: Path, filename: str, record: dict) -> None:
    write_json(_record_path(cache_dir, filename), record, indent=2, sort_keys=True)


def _cache_hit(target: Path, base_url: str, doi: str, sha256: str | None) -> bool:
    """The cached file may be used: present, from this dataset, and matching a pinned sha256."""
    if not target.is_file():
        return False
    record = cached_record(target.parent, target.name)
    if record is not None and (record.get("doi"), record.get("base_url")) != (doi, base_url):
        log.info(
            "cached %s came from doi:%s on %s: downloading it again", target, record.get("doi"), record.get("base_url")
        )
        return False
    if sha256 is not None and sha256_of(target) != sha256.lower():
        log.info("cached %s does not match its pinned sha256: downloading it again", target)
        return False
    return True


# --- downloading ----------------------------------------------------------------------------


def _progressbar() -> bool:
    """pooch's tqdm bar only on a terminal, and only when tqdm is installed."""
    return sys.stderr.isatty() and importlib.util.find_spec("tqdm") is not None


def _fetch_once(url: str, entry: ReleaseFile, cache_dir: Path, timeout_s: float) -> Path:
    """One pooch download of url into cache_dir/<name>, checked against the listed MD5."""
    downloader = pooch.HTTPDownloader(timeout=timeout_s, progressbar=_progressbar())
    try:
        return Path(
            pooch.retrieve(
                url,
                known_hash=f"md5:{entry.md5}" if entry.md5 else None,
                fname=entry.name,
                path=cache_dir,
                downloader=downloader,
            )
        )
    except requests.RequestException as error:
        raise _classify(error, timeout_s) from error
    except ValueError as error:
        # pooch checked the MD5 of its temp file and deleted it: the body went wrong in transit.
        problem = f"MD5 checksum mismatch with the listed md5 {entry.md5} (truncated or corrupted body)"
        raise _Transient(problem) from error
    except OSError as error:
        raise DataverseError(f"cannot write to the cache {cache_dir} (data.edmond.cache_dir): {error}") from error


def download(
    base_url: str,
    doi: str,
    filename: str,
    cache_dir: str | os.PathLike,
    sha256: str | None = None,
    timeout_s: float = 60,
    retries: int = 3,
    allow_http: bool = False,
) -> Path:
    """Return the path of ``cache_dir/filename``, downloading it from dataset ``doi`` if needed.

    A file already cached is returned without contacting the server (when a
    sha256 is pinned, only if it matches; when the cache recorded another
    dataset or installation, it is downloaded again). Otherwise the dataset's
    files are listed, filename's is fetched through the access API, checked
    against the listed MD5 and, when given, the pinned sha256 (hex), and moved
    into the cache with a record of where it came from (see cached_record).
    retries: further tries after HTTP 5xx, a dropped connection or a bad body.
    allow_http: accept a plain-http base_url; else it is refused before any
    request and before the cache is looked at (see check_base_url).
    Raises DataverseError (one line); on failure no partial file is left in the cache.
    """
    check_base_url(base_url, allow_http)
    if not filename or Path(filename).name != filename or filename in (".", ".."):
        raise DataverseError(f"{filename!r} is not a plain file name (a release file of doi:{doi})")
    base_url = base_url.rstrip("/")
    cache_dir = Path(cache_dir)
    target = cache_dir / filename
    if _cache_hit(target, base_url, doi, sha256):
        log.info("using cached %s", target)
        return target.resolve()
    evict(cache_dir, filename)  # a stale copy must not pass for the new one

    files = _list(base_url, doi, timeout_s, retries, f" (for {filename})")
    entry = files.get(filename)
    if entry is None:
        names = ", ".join(sorted(files)) or "none"
        raise DataverseError(
            f"{filename} is not a file of doi:{doi} on {base_url} (data.edmond.doi); its files: {names}"
        )
    url = datafile_url(base_url, entry.id)
    if entry.md5 is None:
        log.warning("doi:%s lists no MD5 for %s: its download is not checked against the server", doi, filename)

    def fail(problem: str) -> DataverseError:
        return DataverseError(
            f"could not download {filename} of doi:{doi} from {url}: {problem}; "
            f"check data.edmond.base_url, {_ADVICE}"
        )

    started = time.monotonic()
    path = _with_retries(
        lambda: _fetch_once(url, entry, cache_dir, timeout_s), retries, fail, f"downloading {filename}"
    )
    seconds = time.monotonic() - started
    if sha256 is not None:
        actual = sha256_of(path)
        if actual != sha256.lower():  # the server's file is not the pinned one: no retry
            evict(cache_dir, filename)
            raise DataverseError(
                f"downloaded {filename} from {url} refused and removed from the cache: sha256 checksum mismatch, "
                f"pinned {sha256} (data.edmond.sha256.{filename}) but got {actual}"
            )
    else:
        log.warning(
            "no sha256 pinned for %s (data.edmond.sha256.%s): checked against the server's MD5 only",
            filename,
            filename,
        )
    megabytes = path.stat().st_size / 1e6
    log.info(
        "downloaded %s: %.1f MB in %.1f s (%.1f MB/s)",
        filename,
        megabytes,
        seconds,
        megabytes / max(seconds, 1e-6),
    )
    record = {
        "doi": doi,
        "base_url": base_url,
        "url": url,
        "file_id": entry.id,
        "md5": entry.md5,
        "size": entry.size,
        "sha256_pinned": sha256,
    }
    try:
        _write_record(cache_dir, filename, record)
    except OSError as error:
        evict(cache_dir, filename)
        raise DataverseError(f"cannot write to the cache {cache_dir} (data.edmond.cache_dir): {error}") from error
    return path
