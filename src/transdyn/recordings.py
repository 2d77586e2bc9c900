"""The release format of the recordings: load, check and save ``*_full.npz`` files.

A recording is an npz archive with five channels, each float64 of shape
(S, T, 3): S rollouts, T time steps at 1 kHz, 3 joints (FACTS.md, "Recordings").
Files from the real release, from a local directory and from the lab emulator
all pass through the same checks here, so everything downstream can rely on
the contract without checking again.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

CHANNELS = (
    "measured_angles",  # rad
    "measured_velocities",  # rad/s
    "measured_torques",  # Nm
    "constrained_torques",  # Nm, what the safety layer let through
    "desired_torques",  # Nm, what the controller asked for
)
_REFERENCE = CHANNELS[0]  # the key whose shape the others must match
_N_JOINTS = 3


class RecordingError(ValueError):
    """A file or an array set that breaks the recording contract.

    The message is one line: the file, the key (when one is to blame) and what
    is wrong, e.g. ``Sines_full.npz: key 'measured_torques': expected ...``.
    """


def _fail(name: str, problem: str, key: str | None = None) -> RecordingError:
    """Build the one-line error for file ``name`` (and ``key``, if any)."""
    where = f"{name}: key '{key}'" if key is not None else name
    return RecordingError(f"{where}: {problem}")


def _check_channel(name: str, key: str, array: np.ndarray, reference: tuple | None) -> None:
    """Check dtype, rank, joint count and agreement with the reference shape."""
    if not isinstance(array, np.ndarray):
        raise _fail(name, f"expected a numpy array, got {type(array).__name__}", key)
    if array.dtype != np.float64:
        raise _fail(name, f"expected dtype float64, got {array.dtype}", key)
    if reference is not None and array.shape != reference:
        raise _fail(
            name,
            f"expected shape (S, T, 3) = {reference} like '{_REFERENCE}', got {array.shape}",
            key,
        )
    if array.ndim != 3 or array.shape[-1] != _N_JOINTS:
        raise _fail(name, f"expected shape (S, T, 3), got {array.shape}", key)


def _check_finite(name: str, key: str, array: np.ndarray) -> None:
    """Refuse NaN and inf: they would silently poison every statistic downstream."""
    bad = ~np.isfinite(array)
    if not bad.any():
        return
    n_nan = int(np.isnan(array).sum())
    n_inf = int(bad.sum()) - n_nan
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    raise _fail(name, f"{n_nan} NaN and {n_inf} inf values, first at index (s, t, j) = {first}", key)


def check_arrays(
    arrays: Mapping[str, np.ndarray],
    name: str,
    n_rollouts: int | None = None,
    min_steps: int | None = None,
) -> None:
    """Check a channel mapping against the contract; raise RecordingError if broken.

    arrays: channel name -> array, each float64 (S, T, 3); extra keys are ignored.
    name: how the data are named in messages (usually the file name).
    n_rollouts: required S (n_blocks x block size), or None to accept any.
    min_steps: smallest acceptable T (steps per rollout), or None.
    """
    present = sorted(arrays)
    for key in CHANNELS:
        if key not in arrays:
            raise _fail(name, f"missing (keys present: {present})", key)
    reference = None
    for key in CHANNELS:
        array = arrays[key]
        _check_channel(name, key, array, reference)
        reference = array.shape if reference is None else reference
    for key in CHANNELS:
        _check_finite(name, key, arrays[key])
    n_s, n_t, _ = reference
    if n_rollouts is not None and n_s != n_rollouts:
        raise _fail(
            name,
            f"expected S = {n_rollouts} rollouts (layout: n_blocks x block size), got {n_s}",
            _REFERENCE,
        )
    if min_steps is not None and n_t < min_steps:
        raise _fail(
            name,
            f"T = {n_t} steps per rollout, need at least {min_steps} (layout: n_prefix + 1)",
            _REFERENCE,
        )


def _read_channel(npz, name: str, key: str) -> np.ndarray:
    """Read one member of an open npz, turning every read failure into RecordingError."""
    try:
        return npz[key]
    except ValueError as error:
        # With allow_pickle=False numpy refuses object arrays with a ValueError
        # that names allow_pickle; any other ValueError is a damaged header.
        if "allow_pickle" in str(error):
            raise _fail(name, "holds a pickled object array, refused", key) from error
        raise _fail(name, f"unreadable member ({error})", key) from error
    except (zipfile.BadZipFile, EOFError, zlib.error, OSError) as error:
        raise _fail(name, f"unreadable member, damaged or truncated archive ({error})", key) from error


def load_recording(
    path: str | os.PathLike,
    n_rollouts: int | None = None,
    min_steps: int | None = None,
) -> dict[str, np.ndarray]:
    """Load and check a release-format recording.

    path: an ``.npz`` archive with the five CHANNELS (extra keys ignored).
    n_rollouts: required S, e.g. expected_rollouts(layout); None accepts any.
    min_steps: smallest acceptable T, e.g. layout n_prefix + 1; None accepts any.
    Returns channel name -> float64 array (S, T, 3), all of the same shape.
    Raises RecordingError naming the file, the key and the problem.
    """
    path = Path(path)
    name = path.name
    if not path.is_file():
        raise _fail(name, f"no such file ({path})")
    # np.load would try to unpickle anything that is neither npy nor zip, and
    # a truncated zip lacks its central directory: check the container first.
    if not zipfile.is_zipfile(path):
        raise _fail(name, "not an npz (zip) archive, or a truncated one")
    try:
        npz = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, EOFError, zlib.error, OSError, ValueError) as error:
        raise _fail(name, f"unreadable npz archive ({error})") from error
    with npz:
        present = set(npz.files)
        missing = [key for key in CHANNELS if key not in present]
        if missing:
            raise _fail(name, f"missing (keys present: {sorted(present)})", missing[0])
        arrays = {key: _read_channel(npz, name, key) for key in CHANNELS}
    check_arrays(arrays, name, n_rollouts, min_steps)
    return arrays


def metadata_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of a recording: ``<dir>/<stem>.meta.json``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.meta.json")


def json_default(value):
    """Let numpy scalars and arrays (seeds, parameters) go into the sidecar."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"metadata value of type {type(value).__name__} is not JSON serializable")


def temp_beside(path: Path) -> Path:
    """Create an empty hidden temp file in path's directory (same file system, so
    os.replace is atomic) and return its path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(handle)
    os.chmod(temp, 0o644)  # mkstemp makes it owner-only; outputs are meant to be shared
    return Path(temp)


def write_atomically(writers: Mapping[Path, Callable[[Path], object]]) -> None:
    """Write every target through a temp file beside it, then move them all into place.

    writers: target path -> function writing the content to the given temp path.
    Nothing is moved until every temp file is complete, and on any failure the
    temp files are removed, so targets are either old, new, or absent, never partial.
    """
    temps: dict[Path, Path] = {}
    try:
        for target, write in writers.items():
            temps[target] = temp_beside(target)
            write(temps[target])
        for target, temp in temps.items():
            os.replace(temp, target)
    finally:
        for temp in temps.values():
            temp.unlink(missing_ok=True)  # no-op for those already moved


def metadata_text(metadata: Mapping) -> str:
    """Sorted, indented JSON so the same metadata always give the same bytes."""
    return json.dumps(dict(metadata), indent=2, sort_keys=True, default=json_default) + "\n"


def save_metadata(path: str | os.PathLike, metadata: Mapping) -> Path:
    """Write metadata as the JSON sidecar of recording ``path``, atomically; return its path."""
    target = metadata_path(path)
    text = metadata_text(metadata)
    write_atomically({target: lambda temp: temp.write_text(text)})
    return target


def load_metadata(path: str | os.PathLike) -> dict:
    """Read the recording's JSON sidecar; {} when there is none."""
    target = metadata_path(path)
    if not target.is_file():
        return {}
    try:
        return json.loads(target.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise _fail(target.name, f"unreadable metadata sidecar ({error})") from error


def save_recording(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping | None = None,
) -> Path:
    """Check and write a recording in the release format; return its path.

    arrays: the five CHANNELS, each float64 (S, T, 3); extra keys are dropped
    so that our files hold exactly the release's keys.
    metadata: written as ``<stem>.meta.json`` beside the npz when given; when
    not given, a sidecar left from an earlier file of that name is removed so
    it cannot describe data it does not belong to.
    The npz is written to a temp file and moved into place, so a crash never
    leaves a half-written recording; the archive is uncompressed and
    deterministic (same arrays, same bytes).
    """
    path = Path(path)
    check_arrays(arrays, path.name)
    channels = {key: arrays[key] for key in CHANNELS}

    def write_npz(temp: Path) -> None:
        with open(temp, "wb") as handle:  # a file object stops numpy appending ".npz"
            np.savez(handle, **channels)

    writers = {path: write_npz}
    sidecar = metadata_path(path)
    if metadata is not None:
        # Serialise before touching the disk: bad metadata must not leave an npz.
        text = metadata_text(metadata)
        # Both are complete before either moves, so a failure leaves neither.
        writers = {sidecar: lambda temp: temp.write_text(text), path: write_npz}
    write_atomically(writers)
    if metadata is None:
        sidecar.unlink(missing_ok=True)
    return path


def observations_actions(arrays: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Split a recording into what learners see and what they control (FACTS.md).

    Returns obs (S, T, 9) = [angles rad, velocities rad/s, measured torques Nm]
    and act (S, T, 3) = constrained torques Nm (a view, not a copy).
    """
    obs = np.concatenate(
        [arrays["measured_angles"], arrays["measured_velocities"], arrays["measured_torques"]],
        axis=-1,
    )
    return obs, arrays["constrained_torques"]


def expected_rollouts(layout: Mapping) -> int:
    """Rollouts S in a ``_full`` file: n_blocks x (n_test + n_validation + n_training)."""
    block = int(layout["n_test"]) + int(layout["n_validation"]) + int(layout["n_training"])
    return int(layout["n_blocks"]) * block
