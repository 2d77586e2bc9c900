"""Where the recordings come from: the lab emulator, the Edmond release, or a local copy.

``data.source`` in the config picks one. Whatever the source, the output is a
``{dataset}_full.npz`` in the release format (transdyn.data.recordings) with a JSON
sidecar saying where it came from, and a failure never leaves a partial output.
``fetch_release_file`` gives any other file of the release (split files, the
twin's ``Sim_*`` files) by its release name, for the edmond and local sources.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Mapping

from transdyn.data import dataverse, recordings
from transdyn.core.files import write_atomically
from transdyn.core.layout import expected_rollouts
from transdyn.core.paths import declared_as_written
from transdyn.data.recordings import RecordingError, RecordingTooLarge, check_arrays, load_recording
from transdyn.data import emulator

SOURCES = ("emulator", "edmond", "local")
DEFAULT_BASE_URL = "https://edmond.mpg.de"
_CHUNK = 1 << 20  # bytes per read when copying and hashing


class AcquireError(RuntimeError):
    """A recording could not be obtained from its source (one-line message)."""


def _layout_limits(layout: Mapping) -> tuple[int, int]:
    """(required rollouts S, smallest T) a ``_full`` recording must have for this layout.

    T must exceed the discarded prefix so that at least one step remains.
    """
    return expected_rollouts(layout), int(layout["n_prefix"]) + 1


def _edmond_download(data: Mapping, filename: str) -> Path:
    """Download filename of the release (``data.edmond``) into its cache; map the errors."""
    edmond = data.get("edmond") or {}
    doi = edmond.get("doi")
    if not doi:
        raise AcquireError(f"data.source is 'edmond' but data.edmond.doi is not set (needed for {filename})")
    try:
        return dataverse.download(
            edmond.get("base_url", DEFAULT_BASE_URL),
            doi,
            filename,
            Path(edmond.get("cache_dir", "resources/cache/edmond")),
            sha256=(edmond.get("sha256") or {}).get(filename),
            timeout_s=edmond.get("timeout_s", 60),
            retries=edmond.get("retries", 3),
            allow_http=bool(edmond.get("allow_http", False)),
        )
    except dataverse.DataverseError as error:
        raise AcquireError(str(error)) from error


def fetch_release_file(data: Mapping, filename: str) -> Path:
    """A local path of the release file named filename (e.g. ``Sines_training.npz``).

    data: the config's ``data`` section. For source ``edmond`` the file is
    downloaded into ``data.edmond.cache_dir`` (once; see transdyn.data.dataverse.download),
    for ``local`` it is ``data.local_dir/filename``. The file's content is not checked
    here. Raises AcquireError when it cannot be had, and for source ``emulator``.
    """
    source = data.get("source")
    if source == "edmond":
        return _edmond_download(data, filename)
    if source == "local":
        local_dir = data.get("local_dir")
        if local_dir is None:
            raise AcquireError(f"data.source is 'local' but data.local_dir is not set (needed for {filename})")
        path = Path(local_dir) / filename
        if not path.is_file():
            raise AcquireError(f"{path} not found: data.local_dir must hold {filename}")
        return path
    if source == "emulator":
        raise AcquireError(
            f"release file {filename} asked for, but data.source is 'emulator' (no release): "
            "use data.source: edmond or local"
        )
    raise AcquireError(f"unknown data.source {source!r}: allowed values are {', '.join(SOURCES)}")


def release_origin(data: Mapping, filename: str, path: Path) -> dict:
    """Where the release file at path (from fetch_release_file) came from, for its sidecar:
    the Dataverse file (doi, base_url, url, file_id, md5, pinned sha256) or the local file."""
    if data.get("source") == "local":
        return {"file": filename, "local_dir": str(Path(data["local_dir"]).resolve()),
                "local_path": str(path.resolve())}
    edmond = data.get("edmond") or {}
    record = dataverse.cached_record(path.parent, filename) or {}
    return {
        "file": filename,
        "doi": edmond.get("doi"),
        "base_url": str(edmond.get("base_url", DEFAULT_BASE_URL)).rstrip("/"),
        "url": record.get("url"),
        "file_id": record.get("file_id"),
        "md5": record.get("md5"),
        "sha256_pinned": (edmond.get("sha256") or {}).get(filename),
    }


def _copy_hashing(src: Path, temp: Path) -> str:
    """Copy src to temp byte for byte; return the sha256 hex digest of what was copied."""
    digest = hashlib.sha256()
    with open(src, "rb") as source, open(temp, "wb") as target:
        while chunk := source.read(_CHUNK):
            digest.update(chunk)
            target.write(chunk)
    return digest.hexdigest()


def install(src: Path, dest: Path, metadata: dict) -> Path:
    """Copy a checked recording to dest with a sidecar of metadata + its sha256.

    The file is copied unchanged (the release's own bytes, extra keys and all);
    neither dest nor its sidecar moves into place before both are complete.
    """
    facts = {}

    def copy(temp: Path) -> None:
        facts["sha256"] = _copy_hashing(src, temp)

    def describe(temp: Path) -> None:  # runs after copy: the dict keeps insertion order
        temp.write_text(recordings.metadata_text({**metadata, **facts}))

    write_atomically({dest: copy, recordings.metadata_path(dest): describe})
    return dest


def copy_local(
    local_dir: str | os.PathLike | None,
    dataset: str,
    dest: str | os.PathLike,
    layout: Mapping,
    max_bytes: int | None = None,
) -> Path:
    """Check ``<local_dir>/<dataset>_full.npz`` against the contract and layout, copy it to dest.

    layout: the config's ``layout`` (n_blocks, n_test, n_validation, n_training, n_prefix).
    max_bytes: the config's ``data.max_bytes`` (None: recordings.DEFAULT_MAX_BYTES).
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
    load_recording(src, n_rollouts=n_rollouts, min_steps=min_steps, max_bytes=max_bytes)
    metadata = {"source": "local", "dataset": dataset, "local_dir": str(folder.resolve())}
    return install(src, Path(dest), metadata)


def _acquire_edmond(data: Mapping, layout: Mapping, dataset: str, dest: Path) -> Path:
    """Fetch a dataset of the real release (cached), check it against layout, copy to dest."""
    edmond = data.get("edmond") or {}
    filename = f"{dataset}_full.npz"
    cached = _edmond_download(data, filename)
    try:
        arrays = load_recording(cached, max_bytes=data.get("max_bytes"))
    except RecordingTooLarge:
        raise  # stays cached: data.max_bytes may be what is wrong (the message names it)
    except RecordingError as error:
        dataverse.evict(cached.parent, filename)
        raise AcquireError(
            f"downloaded {filename} (data.edmond.doi {edmond.get('doi')}) is not a valid recording "
            f"and was removed from the cache: {error}"
        ) from error
    n_rollouts, min_steps = _layout_limits(layout)
    # A well-formed file of the wrong size stays cached: the layout may be what is wrong.
    check_arrays(arrays, cached.name, n_rollouts=n_rollouts, min_steps=min_steps)
    del arrays
    metadata = {"source": "edmond", "dataset": dataset, **release_origin(data, filename, cached)}
    return install(cached, dest, metadata)


def _acquire_emulator(config: Mapping, dataset: str, dest: Path) -> Path:
    """Record a dataset with the lab emulator and save it in the release format."""
    arrays, metadata = emulator.record(dataset, config)
    n_rollouts, min_steps = _layout_limits(config["layout"])
    recordings.check_arrays(arrays, dest.name, n_rollouts=n_rollouts, min_steps=min_steps)
    return recordings.save_recording(dest, arrays, metadata)


def check_declared_sidecar(meta, path) -> None:
    """Refuse, before anything is written, a rule that declares the sidecar
    of the recording at path (output `meta`) anywhere but
    recordings.metadata_path(path); None: no rule declared one (a call
    without Snakemake). Here, not in recordings.py, whose source is part of
    the recordings' digest (data.fingerprint)."""
    if meta is not None:
        declared_as_written([meta], [recordings.metadata_path(path)], "meta")


def acquire_recording(config: Mapping, dataset: str, dest: str | os.PathLike, meta=None) -> Path:
    """Produce dest = ``<dataset>_full.npz`` from the source named by ``data.source``.

    config: the workflow config (``data`` and ``layout`` sections are used;
    ``data.max_bytes`` bounds the size of an edmond or local recording,
    ``data.edmond.allow_http`` must be true for a plain-http ``data.edmond.base_url``);
    meta: where the rule declares dest's sidecar, which must be
    recordings.metadata_path(dest) (written with dest, atomically).
    Returns dest. On any failure dest is not written (an older dest is untouched).
    """
    dest = Path(dest)
    check_declared_sidecar(meta, dest)
    data = config["data"]
    source = data.get("source")
    if source == "emulator":
        return _acquire_emulator(config, dataset, dest)
    if source == "edmond":
        return _acquire_edmond(data, config["layout"], dataset, dest)
    if source == "local":
        return copy_local(data.get("local_dir"), dataset, dest, config["layout"], max_bytes=data.get("max_bytes"))
    raise AcquireError(f"unknown data.source {source!r}: allowed values are {', '.join(SOURCES)}")
