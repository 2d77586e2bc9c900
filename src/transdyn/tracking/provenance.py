"""Provenance of the benchmark's data files: a manifest, and checking against it.

The workflow's data files live under a results root ``R`` (``results/<name>``):

- recordings     ``R/data/{variant}/{dataset}_full.npz`` (+ ``.meta.json`` sidecar)
- splits         ``R/data/{variant}/splits/{dataset}_{split}.npz`` (+ sidecar)
- normalization  ``R/data/{variant}/normalization/{dataset}_b{block}_p{p}_h{h}_{avg}.npz``

``write_manifest`` records, for each, its sha256 and size, where it came from
(the emulator and its seed; the Edmond release and the file's address and
checksums; a local file; or the files it was derived from) and a digest of the
config keys that produced it. ``verify`` re-hashes the files against the
manifest (``transdyn verify``); ``data_tags`` and ``input_hashes_table`` carry
the hashes into MLflow and the report.

Paths are kept as given: relative paths (as Snakemake passes them) are
relative to the workflow's working directory, and ``verify`` resolves them
against the current directory unless told another root.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path

from transdyn.data.recordings import load_metadata, sha256_of
from transdyn.core.files import json_default, write_json
from transdyn.core import paths
from transdyn.core.grid import results_name
from transdyn.data.splits import training_split
import pandas as pd


FILE_TYPES = ("recording", "split", "normalization")

#: each data file type's path template (the rules build the paths from the same ones)
_TEMPLATES = {"recording": paths.RECORDING, "split": paths.SPLIT, "normalization": paths.NORMALIZATION}

#: data.source values whose files are acquired (not derived by the workflow)
_ACQUIRED = ("emulator", "edmond", "local")

#: config keys behind each way a file can come about
_CONFIG_KEYS = {
    "emulator": ("data.source", "data.datasets", "layout", "emulator", "safety", "controllers"),
    # what addresses and checks the download; not cache_dir, timeout_s, retries
    "edmond": ("data.source", "data.edmond.doi", "data.edmond.base_url", "data.edmond.sha256"),
    "local": ("data.source", "data.local_dir"),
    "twin": ("twin", "emulator.dt", "data.twin"),
    "split": ("layout", "data.splits"),
    "normalization": ("benchmark.horizons", "benchmark.histories", "benchmark.averaging"),
}


#: hex sha256 of a file's bytes (the sidecars' own hash function)
sha256_file = sha256_of


def classify(path: str | os.PathLike) -> tuple[str, dict]:
    """(file_type, fields of the path pattern: variant, dataset, ...) of a data file.

    Raises ValueError naming a path that matches none of the data-file patterns."""
    for file_type, template in _TEMPLATES.items():
        fields = paths.parse(template, path)
        if fields is not None:
            return file_type, fields
    raise ValueError(
        f"{os.fspath(path)}: not a data file of the workflow (expected <root>/data/{{real,sim}}/"
        f"{{dataset}}_full.npz, .../splits/{{dataset}}_{{split}}.npz or "
        f".../normalization/{{dataset}}_b{{block}}_p{{p}}_h{{h}}_{{avg,raw}}.npz)"
    )


def _config_value(config: Mapping, dotted: str):
    value = config
    for part in dotted.split("."):
        if not isinstance(value, Mapping) or part not in value:
            raise KeyError(f"config key '{dotted}' missing (needed for the provenance manifest)")
        value = value[part]
    return value


def config_digest(config: Mapping, keys: Iterable[str]) -> str:
    """sha256 of the canonical JSON (sorted keys) of {dotted key: value} for keys."""
    values = {key: _config_value(config, key) for key in keys}
    text = json.dumps(values, sort_keys=True, separators=(",", ":"), default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()


def _emulator_seed(metadata: Mapping):
    seed = (metadata.get("emulator") or {}).get("seed")
    if seed is None:  # the per-dataset stream [emulator seed, crc32(dataset)]
        stream = metadata.get("seed")
        seed = stream[0] if isinstance(stream, list) and stream else stream
    return seed


def _release_file(metadata: Mapping, path: Path, variant: str) -> str:
    """The release's name of an acquired file (Sim_Sines_training.npz ...)."""
    name = metadata.get("release_file") or metadata.get("file")
    if name:
        return str(name)
    return ("Sim_" if variant == "sim" else "") + path.name


def _acquired_source(metadata: Mapping, path: Path, variant: str) -> dict:
    """The short source dict of a file taken from the emulator, Edmond or a local copy."""
    origin = metadata["source"]
    if origin == "emulator":
        return {"type": "emulator", "seed": _emulator_seed(metadata)}
    name = _release_file(metadata, path, variant)
    if origin == "edmond":
        return {"type": "edmond", "file": name,
                **{key: metadata.get(key) for key in ("doi", "url", "file_id", "md5", "sha256_pinned")}}
    original = metadata.get("local_path") or metadata.get("local_file")
    if not original:
        local_dir = metadata.get("local_dir")
        original = str(Path(local_dir) / name) if local_dir else None
    return {"type": "local", "path": original}


def _sidecar(path: Path) -> dict:
    metadata = load_metadata(path)
    if not metadata:
        raise ValueError(f"{path}: no metadata sidecar {path.stem}.meta.json, so its source is unknown")
    return metadata


def _source_and_keys(path: Path, file_type: str, fields: Mapping) -> tuple[dict, tuple[str, ...]]:
    if file_type == "normalization":
        training = path.parent.parent / "splits" / f"{fields['dataset']}_{training_split(int(fields['block']))}.npz"
        return {"type": "derived", "from": [str(training)]}, _CONFIG_KEYS["normalization"]
    metadata = _sidecar(path)
    origin = metadata.get("source")
    if origin in _ACQUIRED:
        source = _acquired_source(metadata, path, fields["variant"])
        keys = _CONFIG_KEYS[origin]
        if file_type == "split" and origin != "emulator":  # the release's own split files
            keys = keys + ("data.splits",)
        elif fields["variant"] == "sim" and origin != "emulator":  # the release's own twin
            keys = keys + ("data.twin",)
        return source, keys
    if file_type == "split":
        if not origin:
            raise ValueError(f"{path}: its sidecar names no source (the _full file it was cut from)")
        return {"type": "derived", "from": [str(origin)]}, _CONFIG_KEYS["split"]
    if fields["variant"] == "sim":
        real = metadata.get("recording")
        if not real:
            raise ValueError(f"{path}: its sidecar names no recording it replays (key 'recording')")
        return {"type": "derived", "from": [str(real)]}, _CONFIG_KEYS["twin"]
    raise ValueError(f"{path}: its sidecar gives source {origin!r}, expected one of {', '.join(_ACQUIRED)}")


def describe(path: str | os.PathLike, config: Mapping) -> dict:
    """The manifest entry of one data file.

    Returns {path, file_type, sha256, size, source, config_keys, config_digest}:
    source is {"type": "emulator", "seed"}, {"type": "edmond", "file", "doi",
    "url", "file_id", "md5", "sha256_pinned"}, {"type": "local", "path"} or
    {"type": "derived", "from": [input paths]}; config_keys are the dotted
    config keys that produced the file and config_digest the sha256 of their
    canonical JSON. Raises ValueError for a path that is no data file, a
    recording or split without a sidecar, or an acquired file whose bytes no
    longer match the sha256 its sidecar recorded; FileNotFoundError if absent.
    """
    file_type, fields = classify(path)
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"{os.fspath(path)}: no such file")
    source, keys = _source_and_keys(file, file_type, fields)
    sha256 = sha256_file(file)
    if file_type != "normalization":
        recorded = load_metadata(file).get("sha256")
        if recorded and recorded != sha256:
            raise ValueError(f"{os.fspath(path)}: sha256 {sha256[:12]}... differs from the "
                             f"{recorded[:12]}... its sidecar recorded when it was acquired")
    return {
        "path": os.fspath(path),
        "file_type": file_type,
        "sha256": sha256,
        "size": file.stat().st_size,
        "source": source,
        "config_keys": list(keys),
        "config_digest": config_digest(config, keys),
    }


def write_manifest(files: Iterable[str | os.PathLike], manifest: str | os.PathLike, config: Mapping) -> dict:
    """Describe every data file and write the manifest JSON to `manifest` atomically.

    Returns {"results_name", "data_source", "created" (ISO 8601, UTC), "files":
    {path as given: describe(path)}}, files sorted by path."""
    entries = [describe(path, config) for path in files]
    content = {
        "results_name": results_name(config),
        "data_source": config["data"]["source"],
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "files": {entry["path"]: entry for entry in sorted(entries, key=lambda e: e["path"])},
    }
    write_json(manifest, content)
    return content


def load_manifest(manifest_path: str | os.PathLike) -> dict:
    """Read a manifest; FileNotFoundError / ValueError (one line) naming it."""
    path = Path(manifest_path)
    if not path.is_file():
        raise FileNotFoundError(f"no manifest {path} (the workflow writes it with the data)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not a readable manifest ({error})") from None
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict):
        raise ValueError(f"{path}: not a manifest (no 'files' mapping)")  # noqa: TRY004 (bad content, one family)
    return manifest


def verify(manifest_path: str | os.PathLike, root: str | os.PathLike | None = None) -> list[dict]:
    """Re-hash every file of the manifest.

    root: the directory relative paths are resolved against (default: the
    current one, the workflow's working directory).
    Returns one {path, status: "ok" | "changed" | "missing", expected, actual}
    per file, in the manifest's order; actual is None for a missing file."""
    manifest = load_manifest(manifest_path)
    base = Path(root) if root is not None else Path()
    results = []
    for key, entry in manifest["files"].items():
        path = entry.get("path", key)
        file = base / path
        expected = entry.get("sha256")
        if not file.is_file():
            results.append({"path": path, "status": "missing", "expected": expected, "actual": None})
            continue
        actual = sha256_file(file)
        status = "ok" if actual == expected else "changed"
        results.append({"path": path, "status": status, "expected": expected, "actual": actual})
    return results


def source_summary(source: Mapping) -> str:
    """One short line for a source dict, e.g. 'emulator seed 20200601'."""
    file_type = source.get("type")
    if file_type == "emulator":
        return f"emulator seed {source.get('seed')}"
    if file_type == "edmond":
        pinned = ("sha256 pinned" if source.get("sha256_pinned")
                  else "MD5 only" if source.get("md5") else "no checksum")
        where = f"doi:{source.get('doi')}" + (f", file id {source['file_id']}" if source.get("file_id") else "")
        head = f"edmond {source['file']}" if source.get("file") else "edmond"
        return f"{head} ({where}; {pinned})"
    if file_type == "local":
        return f"local {source.get('path')}"
    if file_type == "derived":
        return "derived from " + ", ".join(str(p) for p in source.get("from", []))
    return str(file_type)


def input_hashes_table(manifest: Mapping):
    """pandas DataFrame of the manifest's files for the report: path, file_type,
    sha256 (first 12 hex digits), size_mb, source (one-line summary)."""
    rows = [{"path": entry["path"], "file_type": entry["file_type"], "sha256": entry["sha256"][:12],
             "size_mb": round(entry["size"] / 1e6, 3), "source": source_summary(entry["source"])}
            for entry in manifest["files"].values()]
    return pd.DataFrame(rows, columns=["path", "file_type", "sha256", "size_mb", "source"])


def _entry(manifest: Mapping, path: str | os.PathLike) -> dict:
    files = manifest["files"]
    text = os.fspath(path)
    if text in files:
        return files[text]
    wanted = os.path.normpath(text)
    for key, entry in files.items():
        if os.path.normpath(key) == wanted:
            return entry
    raise KeyError(f"{text}: not in the manifest")


def data_tags(manifest: Mapping, paths: Mapping[str, str | os.PathLike]) -> dict[str, str]:
    """MLflow tags naming the data of one run: for each role (training,
    validation, normalization, test_iid, ...) -> path, the tags
    ``data.<role>.path`` and ``data.<role>.sha256``. KeyError for a path
    the manifest does not hold."""
    tags = {}
    for role, path in paths.items():
        entry = _entry(manifest, path)
        tags[f"data.{role}.path"] = os.fspath(path)
        tags[f"data.{role}.sha256"] = entry["sha256"]
    return tags


def unpinned_note(manifest: Mapping) -> str | None:
    """One line naming the downloaded (Edmond) files that had no pinned
    sha256; None when every download was pinned or nothing was downloaded."""
    md5_only, unchecked = [], []
    for entry in manifest["files"].values():
        source = entry["source"]
        if source.get("type") != "edmond" or source.get("sha256_pinned"):
            continue
        name = source.get("file") or Path(entry["path"]).name
        target = md5_only if source.get("md5") else unchecked
        if name not in target:
            target.append(name)
    parts = []
    if md5_only:
        parts.append(f"no sha256 pinned for {', '.join(md5_only)}: checked against the server's MD5 only")
    if unchecked:
        parts.append(f"no sha256 pinned and no MD5 listed for {', '.join(unchecked)}: not checked at all")
    if not parts:
        return None
    return "; ".join(parts) + " (pin them in data.edmond.sha256)"
