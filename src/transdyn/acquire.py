"""Where the recordings come from: the lab emulator, the Edmond release, or a local copy.

``data.source`` in the config picks one. Whatever the source, the output is a
``{dataset}_full.npz`` in the release format (transdyn.recordings) with a JSON
sidecar saying where it came from, and a failure never leaves a partial output.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path
from typing import Mapping

from transdyn import recordings
from transdyn.recordings import RecordingError, expected_rollouts, load_recording

SOURCES = ("emulator", "edmond", "local")
_CHUNK = 1 << 20  # bytes per read when copying and hashing


class AcquireError(RuntimeError):
    """A recording could not be obtained from its source (one-line message)."""


def _layout_limits(layout: Mapping) -> tuple[int, int]:
    """(required rollouts S, smallest T) a ``_full`` recording must have for this layout.

    T must exceed the discarded prefix so that at least one step remains.
    """
    return expected_rollouts(layout), int(layout["n_prefix"]) + 1


def _short_reason(error: Exception, timeout_s: float) -> str:
    """A readable reason for a requests failure, without urllib3's nested repr."""
    import requests  # pooch already depends on it; imported late like pooch does

    if isinstance(error, requests.exceptions.Timeout):
        return f"no answer within {timeout_s} s (data.edmond.timeout_s)"
    # urllib3 buries the OS reason, e.g. "[Errno 111] Connection refused", in its text.
    found = re.findall(r"\[Errno -?\d+\] [^'\")]+", str(error))
    if found:
        return found[-1].strip()
    return f"{type(error).__name__}: {error}"


def _advice() -> str:
    return "check data.edmond.urls or use data.source: local/emulator"


def _retrieve(dataset: str, url: str, sha256: str | None, cache_dir: Path, timeout_s: float) -> Path:
    """Download url into cache_dir/<dataset>_full.npz with pooch (cached); map its errors."""
    import pooch
    import requests

    downloader = pooch.HTTPDownloader(timeout=timeout_s, progressbar=False)
    try:
        return Path(
            pooch.retrieve(
                url,
                known_hash=f"sha256:{sha256}" if sha256 else None,
                fname=f"{dataset}_full.npz",
                path=cache_dir,
                downloader=downloader,
                progressbar=False,
            )
        )
    except requests.exceptions.HTTPError as error:
        status = getattr(error.response, "status_code", None)
        reason = getattr(error.response, "reason", "") or ""
        raise AcquireError(
            f"could not download {dataset} from {url}: HTTP {status} {reason}".rstrip()
            + f"; {_advice()}"
        ) from error
    except requests.exceptions.RequestException as error:
        raise AcquireError(
            f"could not download {dataset} from {url}: {_short_reason(error, timeout_s)}; {_advice()}"
        ) from error
    except ValueError as error:
        # pooch raises ValueError on a checksum mismatch, after deleting the download.
        raise AcquireError(
            f"download of {dataset} from {url} refused, checksum mismatch (data.edmond.sha256.{dataset}): "
            f"{error}"
        ) from error
    except OSError as error:
        raise AcquireError(f"could not store {dataset} in cache {cache_dir}: {error}") from error


def fetch_edmond(
    dataset: str,
    url: str | None,
    sha256: str | None,
    cache_dir: str | os.PathLike,
    timeout_s: float,
) -> Path:
    """Download ``<dataset>_full.npz`` from url into cache_dir (once) and check its format.

    sha256: the expected hex digest, or None when none is pinned (then any
    file is accepted, but it is still checked against the recording format).
    timeout_s: seconds to wait for the server to connect or send data.
    A file already in the cache is used without contacting the server (with a
    hash, only when it matches). Returns the cached file's path.
    Raises AcquireError for network, HTTP and checksum failures and for a file
    that breaks the recording contract; such a file is removed from the cache
    so that the next call downloads it again.
    """
    if not url:
        raise AcquireError(f"no URL for {dataset}: set data.edmond.urls.{dataset}")
    path = _retrieve(dataset, url, sha256, Path(cache_dir), timeout_s)
    try:
        load_recording(path)
    except RecordingError as error:
        path.unlink(missing_ok=True)
        raise AcquireError(
            f"downloaded {dataset} from {url} is not a valid recording and was removed "
            f"from the cache: {error}"
        ) from error
    return path


def _copy_hashing(src: Path, temp: Path) -> str:
    """Copy src to temp byte for byte; return the sha256 hex digest of what was copied."""
    digest = hashlib.sha256()
    with open(src, "rb") as source, open(temp, "wb") as target:
        while chunk := source.read(_CHUNK):
            digest.update(chunk)
            target.write(chunk)
    return digest.hexdigest()


def _install(src: Path, dest: Path, metadata: dict) -> Path:
    """Copy a checked recording to dest with a sidecar of metadata + its sha256.

    The file is copied unchanged (the release's own bytes, extra keys and all);
    neither dest nor its sidecar moves into place before both are complete.
    """
    facts = {}

    def copy(temp: Path) -> None:
        facts["sha256"] = _copy_hashing(src, temp)

    def describe(temp: Path) -> None:  # runs after copy: the dict keeps insertion order
        temp.write_text(recordings.metadata_text({**metadata, **facts}))

    recordings.write_atomically({dest: copy, recordings.metadata_path(dest): describe})
    return dest


def copy_local(
    local_dir: str | os.PathLike | None,
    dataset: str,
    dest: str | os.PathLike,
    layout: Mapping,
) -> Path:
    """Check ``<local_dir>/<dataset>_full.npz`` against the contract and layout, copy it to dest.

    layout: the config's ``layout`` (n_blocks, n_test, n_validation, n_training, n_prefix).
    Raises AcquireError when the directory or file is missing and
    RecordingError when the file breaks the contract; dest is then not written.
    """
    if local_dir is None:
        raise AcquireError("data.source is 'local' but data.local_dir is not set")
    folder = Path(local_dir)
    if not folder.is_dir():
        raise AcquireError(f"local recordings directory {folder} does not exist (data.local_dir)")
    src = folder / f"{dataset}_full.npz"
    if not src.is_file():
        raise AcquireError(f"{src} not found: data.local_dir must hold {dataset}_full.npz")
    n_rollouts, min_steps = _layout_limits(layout)
    load_recording(src, n_rollouts=n_rollouts, min_steps=min_steps)
    metadata = {"source": "local", "dataset": dataset, "local_dir": str(folder.resolve())}
    return _install(src, Path(dest), metadata)


def _acquire_edmond(data: Mapping, layout: Mapping, dataset: str, dest: Path) -> Path:
    """Fetch a dataset of the real release (cached), check it against layout, copy to dest."""
    edmond = data.get("edmond") or {}
    url = (edmond.get("urls") or {}).get(dataset)
    sha256 = (edmond.get("sha256") or {}).get(dataset)
    cache_dir = edmond.get("cache_dir", "results/cache/edmond")
    cached = fetch_edmond(dataset, url, sha256, cache_dir, edmond.get("timeout_s", 60))
    n_rollouts, min_steps = _layout_limits(layout)
    # A well-formed file of the wrong size stays cached: the layout may be what is wrong.
    load_recording(cached, n_rollouts=n_rollouts, min_steps=min_steps)
    metadata = {
        "source": "edmond",
        "dataset": dataset,
        "doi": edmond.get("doi"),
        "url": url,
        "sha256_pinned": sha256,
    }
    return _install(cached, dest, metadata)


def _acquire_emulator(config: Mapping, dataset: str, dest: Path) -> Path:
    """Record a dataset with the lab emulator and save it in the release format."""
    from transdyn import emulator  # heavy (robot model); only this source needs it

    arrays, metadata = emulator.record(dataset, config)
    n_rollouts, min_steps = _layout_limits(config["layout"])
    recordings.check_arrays(arrays, dest.name, n_rollouts=n_rollouts, min_steps=min_steps)
    return recordings.save_recording(dest, arrays, metadata)


def acquire(config: Mapping, dataset: str, dest: str | os.PathLike) -> Path:
    """Produce dest = ``<dataset>_full.npz`` from the source named by ``data.source``.

    config: the workflow config (``data`` and ``layout`` sections are used).
    Returns dest. On any failure dest is not written (an older dest is untouched).
    """
    dest = Path(dest)
    data = config["data"]
    source = data.get("source")
    if source == "emulator":
        return _acquire_emulator(config, dataset, dest)
    if source == "edmond":
        return _acquire_edmond(data, config["layout"], dataset, dest)
    if source == "local":
        return copy_local(data.get("local_dir"), dataset, dest, config["layout"])
    raise AcquireError(f"unknown data.source {source!r}: allowed values are {', '.join(SOURCES)}")
