"""A reference: a finished run's errors, exported as one file, so that a new
method is ranked against the baselines without training them again.

The benchmark's data are deterministic (the emulator is seeded; the real
release is fixed by its DOI and checksums), so the baselines' per-rollout
errors can be reused, but only on the same data and protocol. A reference
therefore carries what its errors rest on, and a run that uses one is
refused when any of it differs:

- the protocol's version (PROTOCOL_VERSION) and the digests of the config
  and code its data, splits, normalization and evaluation come from
  (DIGEST_NAMES, `digests`): compared at the start of a run, before any job
  (`check_config`);
- the sha256 of every data file of the run it was exported from (its
  manifest): compared with the new run's manifest by the aggregate job
  before it writes anything (`check_files`), which also catches code
  changes that move the data without touching the config.

The file is an npz (no pickles) that holds its header as JSON ("reference")
and each model's errors file arrays, grouped by dtype and length into
2-d arrays ("<model key>/<group>"), so that 240 models take under 2 MB.
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import json
import subprocess
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transdyn.core import formats, paths
from transdyn.core.config import ConfigError, train_blocks
from transdyn.core.files import json_default, write_atomically
from transdyn.core.grid import ModelKey, results_name, trained_method
from transdyn.core.revision import git_commit, git_reader
from transdyn.data.fingerprint import modules_of, recording_digest
from transdyn.data.recordings import sha256_of
from transdyn.evaluation.evaluate import load_errors
from transdyn.methods import inherit
from transdyn.tracking import provenance

#: the benchmark's protocol: which rollouts each split holds, what a window
#: and an error are (eq. (1) and (2)), how splits play their roles. Bump it when
#: any of these changes: a reference of another version is never read.
PROTOCOL_VERSION = 1
#: what a reference and a run must share, in the order they are compared, and what each covers
DIGEST_NAMES = {
    "data": "the recordings: the emulator's config and code, or the release's DOI and checksums, and the twin",
    "splits": "the block layout and how the splits are made",
    "normalization": "the benchmark grid: variants, datasets, training blocks, horizons, histories, averaging",
    "evaluation": "the evaluation stride, the metrics, the recursive horizons and the errors format",
}
_HEADER, _FORMAT = "reference", "format"


class ReferenceMismatch(ValueError):
    """A reference whose data, protocol or files are not the run's."""


def _digest(value) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _recordings(config: dict, read: Callable[[str], bytes] | None) -> dict:
    """What the _full recordings are a function of."""
    data = config["data"]
    if data["source"] == "emulator":
        return {"emulator": recording_digest(config, read)}
    if data["source"] == "edmond":
        return {"doi": data["edmond"]["doi"], "sha256": data["edmond"]["sha256"]}
    folder = Path(data["local_dir"])   # a local copy: its files' bytes
    return {path.name: sha256_of(path) for path in sorted(folder.glob("*.npz"))}


def digests(config: dict, read: Callable[[str], bytes] | None = None) -> dict[str, str]:
    """DIGEST_NAMES -> 12 hex digits of what they cover under this config.
    read(module name) -> its source bytes: the emulator's code (default this
    checkout's; fingerprint.recording_digest)."""
    data, bench, evaluation = config["data"], config["benchmark"], config["evaluation"]
    grid = {key: bench[key] for key in ("variants", "datasets", "horizons", "histories", "averaging")}
    return {
        "data": _digest({"source": data["source"], "datasets": data["datasets"], **_recordings(config, read),
                         "twin": {"from": data["twin"], **config["twin"]}}),
        "splits": _digest({"layout": config["layout"], "splits": data["splits"]}),
        "normalization": _digest({**grid, "train_blocks": train_blocks(config)}),
        "evaluation": _digest({"stride": evaluation["stride"], "metrics": evaluation["metrics"],
                               "recursive": evaluation.get("recursive", {}).get("horizons", []),
                               "errors_format": formats.version("errors")}),
    }


@dataclass(frozen=True)
class Reference:
    """An exported reference: its file and its header."""

    path: Path
    header: dict

    @functools.cached_property   # read once: the Snakefile asks holds() of every key at every start
    def keys(self) -> list[ModelKey]:
        return [ModelKey.parse(model["key"]) for model in self.header["models"]]

    @functools.cached_property
    def methods(self) -> frozenset[str]:
        """The methods whose models (and recursive rollouts) it holds."""
        return frozenset(trained_method(key.method) for key in self.keys)

    @property
    def commits(self) -> list[str]:
        """The commits its models were evaluated at."""
        return sorted({model["metadata"].get("git_commit", "unknown") for model in self.header["models"]})

    def holds(self, key: ModelKey) -> bool:
        """Whether the model of key (or the one-step model of a rollout's key) is the reference's."""
        return trained_method(key.method) in self.methods

    def entries(self) -> Iterator[tuple[str, dict, dict]]:
        """(name, {split: {name: array}}, metadata) of every model, as the errors files had them."""
        with np.load(self.path, allow_pickle=False) as data:
            for model in self.header["models"]:
                errors: dict[str, dict[str, np.ndarray]] = {}
                for group, names in model["groups"].items():
                    for name, row in zip(names, data[f"{model['key']}/{group}"]):
                        split, _, field = name.partition("/")
                        errors.setdefault(split, {})[field] = row
                yield f"{self.path}:{model['key']}", errors, model["metadata"]


def load(path) -> Reference:
    """The reference in path; one line naming it where it is none or of another format."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such reference (transdyn reference export results/<name> writes one)")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, EOFError, ValueError) as error:   # not an npz: numpy takes it for a pickle
        raise ValueError(f"{path}: not a reference ({error})") from None
    with data:
        if _HEADER not in data.files:
            raise ValueError(f"{path}: not a reference, no key {_HEADER!r}")
        formats.require_version(path, "reference", data[_FORMAT] if _FORMAT in data.files else None)
        header = json.loads(str(data[_HEADER]))
    return Reference(path, header)


def check_config(reference: Reference, config: dict, key: str = "reference") -> None:
    """Refuse (ConfigError naming config key `key`) a reference of another
    protocol version, results name or digest than the run's, the first
    difference named."""
    where = f"config key '{key}': {reference.path}"
    found = reference.header["protocol"]
    if found != PROTOCOL_VERSION:
        raise ConfigError(f"{where} is of protocol version {found}, this transdyn's is {PROTOCOL_VERSION}: "
                          "export it again from a run of this version")
    theirs, ours = reference.header["results_name"], results_name(config)
    if theirs != ours:
        raise ConfigError(f"{where} holds results of {theirs!r}, this run's are {ours!r}")
    mine = digests(config)
    for name, covers in DIGEST_NAMES.items():
        if reference.header["digests"][name] != mine[name]:
            raise ConfigError(f"{where}: its {name} digest {reference.header['digests'][name]} differs from this "
                              f"run's {mine[name]} ({covers}): rank against a reference of the same data and "
                              "protocol")


def _data_files(manifest: dict) -> dict[str, str]:
    """{path below the results tree: sha256} of a manifest's data files."""
    root = f"results/{manifest['results_name']}/"
    return {path.removeprefix(root): entry["sha256"] for path, entry in manifest["files"].items()}


def check_files(reference: Reference, manifest: dict) -> None:
    """Refuse (ReferenceMismatch, the first differing file named) a run whose
    data files are not byte for byte those the reference's run had."""
    mine = _data_files(manifest)
    for path, sha in sorted(reference.header["files"].items()):
        if mine.get(path) != sha:
            found = f"sha256 {mine[path][:12]}" if path in mine else "no such file"
            raise ReferenceMismatch(f"{reference.path}: data file {path} had sha256 {sha[:12]} in the reference's "
                                    f"run, this run's has {found}: its rows are not comparable with this run's")


def _record_summary(record: dict, metadata: dict) -> dict:
    """The model record a reference keeps: hyper-parameters digest, convergence verdict, fit seconds."""
    hyperparameters = {k.removeprefix("hp."): v for k, v in record["params"].items() if k.startswith("hp.")}
    convergence = metadata.get("convergence") or {}
    return {"hyperparameters_digest": _digest(hyperparameters), "converged": convergence.get("converged"),
            "fit_seconds": metadata.get("fit_seconds"), "validation_score": metadata.get("validation_score")}


def _check_trained_as_configured(key: ModelKey, record: dict, config: dict, path) -> None:
    """The config's hyper-parameters of key's method are those its model was trained with."""
    base = trained_method(key.method)
    for name, value in (config["methods"][base].get("hyperparameters") or {}).items():
        trained = record["params"].get(f"hp.{name}")
        if _digest(trained) != _digest(value):
            raise ConfigError(f"config key 'methods.{base}.hyperparameters.{name}': {value!r}, but {path} was "
                              f"trained with {trained!r}: export with the config the run was made with")


def _groups(errors: dict) -> tuple[dict[str, list[str]], dict[str, np.ndarray]]:
    """An errors file's arrays stacked by dtype and length: ({group: [split/name, ...]}, {group: 2-d array})."""
    names: dict[str, list[str]] = {}
    rows: dict[str, list[np.ndarray]] = {}
    for split in sorted(errors):
        for field in sorted(errors[split]):
            value = np.asarray(errors[split][field])
            group = f"{value.dtype.str.lstrip('<>=|')}x{value.size}"
            names.setdefault(group, []).append(f"{split}/{field}")
            rows.setdefault(group, []).append(value.ravel())
    return names, {group: np.stack(stack) for group, stack in rows.items()}


def _code_at(commits: set[str]) -> Callable[[str], bytes] | None:
    """A reader of transdyn.data's modules as they were where the run's models
    were evaluated (one commit this checkout's git knows), else None (this checkout's)."""
    if len(commits) != 1:
        return None
    read = git_reader(next(iter(commits)))
    try:
        read("src/transdyn/data/emulator.py")
    except (FileNotFoundError, OSError, subprocess.SubprocessError):
        return None
    return modules_of(read)


def export(run, out, config: dict, keys: list[ModelKey], read: Callable[[str], bytes] | None = None) -> Path:
    """Write the reference of the finished run in results tree `run`: the
    errors of every model and rollout of `keys` (the config's, plan.scored_keys),
    their records' summary, the config's hyper-parameters of their methods,
    the digests (read: the emulator's code, default as it was at the one
    commit the models were evaluated at, else this checkout's) and the sha256 of every data file in the run's manifest."""
    run = Path(run)
    manifest = provenance.load_manifest(run / paths.MANIFEST)
    config = {**config, "methods": inherit(config["methods"])}   # as the workflow trained them, however loaded
    models, arrays = [], {}
    for key in keys:
        errors_path = run / f"{paths.fill(paths.ERRORS, **key.wildcards)}.npz"
        record_path = errors_path.with_suffix(".record.json")
        missing = [str(p) for p in (errors_path, record_path) if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{run}: not a finished run of this config, missing {', '.join(missing)}")
        errors, metadata = load_errors(errors_path)
        record = json.loads(record_path.read_text())
        _check_trained_as_configured(key, record, config, errors_path)
        names, stacked = _groups(errors)
        arrays.update({f"{key.path}/{group}": value for group, value in stacked.items()})
        models.append({"key": key.path, "groups": names, "metadata": metadata,
                       "record": _record_summary(record, metadata)})
    held = sorted({trained_method(key.method) for key in keys})
    read = read or _code_at({model["metadata"].get("git_commit", "unknown") for model in models})
    header = {"protocol": PROTOCOL_VERSION, "results_name": results_name(config),
              "data_source": config["data"]["source"], "digests": digests(config, read),
              "files": _data_files(manifest), "run": str(run), "exported_at": datetime.date.today().isoformat(),
              "exported_by": git_commit(),
              "methods": {name: config["methods"][name].get("hyperparameters") or {} for name in held},
              "models": models}
    arrays[_HEADER] = np.array(json.dumps(header, sort_keys=True, default=json_default))
    arrays[_FORMAT] = np.array(formats.version("reference"))
    out = Path(out)

    def write(temp: Path) -> None:
        with open(temp, "wb") as handle:   # a file object stops numpy appending ".npz"
            np.savez_compressed(handle, **arrays)

    write_atomically({out: write})
    return out


def held_rows(reference: Reference) -> list[dict]:
    """Per method the reference holds: its models and rollouts, how many were
    shown converged, and the commits they were evaluated at (rows of report.html's table)."""
    rows: dict[str, dict] = {}
    for key, model in zip(reference.keys, reference.header["models"]):
        method = key.method
        row = rows.setdefault(method, {"method": method, "models": 0, "converged": 0, "evaluated_at": set()})
        row["models"] += 1
        row["converged"] += bool(model["record"]["converged"])
        row["evaluated_at"].add(model["metadata"].get("git_commit", "unknown"))
    return [{**row, "evaluated_at": ", ".join(sorted(row["evaluated_at"])), "reference": str(reference.path)}
            for row in rows.values()]


def note(reference: Reference, n_models: int) -> str:
    """One line for the report's header: which rows are the reference's, and from where."""
    others = "; the others were trained and evaluated in this run" if n_models > len(reference.keys) else ""
    return (f"{len(reference.keys)} of the {n_models} models and rollouts ranked here ("
            f"{', '.join(sorted(reference.methods))}) are read from the reference {reference.path}, exported "
            f"{reference.header['exported_at']} from {reference.header['run']} and evaluated at commit "
            f"{', '.join(reference.commits)}{others}")


def params(reference: Reference) -> dict:
    """The report run's params that name the reference."""
    return {"reference": str(reference.path), "reference.commits": ", ".join(reference.commits),
            "reference.methods": ", ".join(sorted(reference.methods)), "reference.models": len(reference.keys),
            **{f"reference.digest.{name}": value for name, value in reference.header["digests"].items()}}
