"""The release format of the recordings: load, check and save ``*_full.npz`` files.

A recording is an npz archive with five channels, each float64 of shape
(S, T, 3): S rollouts, T time steps at 1 kHz, 3 joints (docs/protocol.md, "Recordings").
Files from the real release, from a local directory and from the lab emulator
all pass through the same checks here, so everything downstream can rely on
the contract without checking again.

A file is judged by its zip directory and its members' ``.npy`` headers before
any array is read (see load_recording), so a hostile or broken file (a zip
bomb, a forged header declaring terabytes, a pickled object array) is refused
with a one-line RecordingError without allocating its arrays.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
import zlib
from pathlib import Path
from typing import Mapping

import numpy as np

from transdyn.core.files import json_text, write_atomically

CHANNELS = (
    "measured_angles",  # rad
    "measured_velocities",  # rad/s
    "measured_torques",  # Nm
    "constrained_torques",  # Nm, what the safety layer let through
    "desired_torques",  # Nm, what the controller asked for
)
_REFERENCE = CHANNELS[0]  # the key whose shape the others must match
_N_JOINTS = 3

#: largest recording load_recording accepts by default: bytes of array data
#: summed over the five channels (config ``data.max_bytes``; the release's
#: largest file holds ~1 GB)
DEFAULT_MAX_BYTES = 4_000_000_000
_MAX_HEADER_SIZE = 10_000  # characters of a .npy header dict (numpy's own limit)
_CHUNK = 1 << 20  # bytes per read when hashing


class RecordingError(ValueError):
    """A file or an array set that breaks the recording contract.

    The message is one line: the file, the key (when one is to blame) and what
    is wrong, e.g. ``Sines_full.npz: key 'measured_torques': expected ...``.
    """


class RecordingTooLarge(RecordingError):
    """A file whose arrays (or a zip member) exceed the size bound ``data.max_bytes``.

    A subclass so that callers can tell "too big for this config" (the file may
    be fine) from "broken" (see acquire: a too-large download stays cached).
    """


def _fail(name: str, problem: str, key: str | None = None, error: type = RecordingError) -> RecordingError:
    """Build the one-line error for file ``name`` (and ``key``, if any)."""
    where = f"{name}: key '{key}'" if key is not None else name
    return error(f"{where}: {problem}")


def _first_line(error: BaseException) -> str:
    """An exception's message cut to its first line (numpy's can span several)."""
    lines = str(error).strip().splitlines()
    return lines[0][:300] if lines else type(error).__name__


def _check_dtype(name: str, key: str, dtype: np.dtype, native: bool) -> None:
    """float64 only; with native=False (a file's header) either byte order is accepted."""
    if dtype.hasobject:
        raise _fail(name, "holds a pickled object array, refused", key)
    if native:
        ok = dtype == np.float64
    else:
        ok = dtype.kind == "f" and dtype.itemsize == 8 and dtype.fields is None and dtype.subdtype is None
    if not ok:
        raise _fail(name, f"expected dtype float64, got {dtype}", key)


def _check_shape(name: str, key: str, shape: tuple, reference: tuple | None) -> None:
    """Check rank, joint count, agreement with the reference shape, and S, T >= 1."""
    if reference is not None and shape != reference:
        raise _fail(
            name,
            f"expected shape (S, T, 3) = {reference} like '{_REFERENCE}', got {shape}",
            key,
        )
    if len(shape) != 3 or shape[-1] != _N_JOINTS:
        raise _fail(name, f"expected shape (S, T, 3), got {shape}", key)
    if shape[0] == 0:
        raise _fail(name, f"no rollouts: expected shape (S, T, 3) with S >= 1, got {shape}", key)
    if shape[1] == 0:
        raise _fail(name, f"no time steps: expected shape (S, T, 3) with T >= 1, got {shape}", key)


def _check_layout(name: str, shape: tuple, n_rollouts: int | None, min_steps: int | None) -> None:
    """The reference shape (S, T, 3) against the required S and the smallest T."""
    n_s, n_t, _ = shape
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

    arrays: channel name -> array, each native float64 (S, T, 3) with S, T >= 1;
    extra keys are ignored.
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
        if not isinstance(array, np.ndarray):
            raise _fail(name, f"expected a numpy array, got {type(array).__name__}", key)
        _check_dtype(name, key, array.dtype, native=True)
        _check_shape(name, key, array.shape, reference)
        reference = array.shape if reference is None else reference
    for key in CHANNELS:
        _check_finite(name, key, arrays[key])
    _check_layout(name, reference, n_rollouts, min_steps)


_UNREADABLE = (zipfile.BadZipFile, EOFError, zlib.error, OSError, NotImplementedError, RuntimeError)


def _member_name(archive: zipfile.ZipFile, key: str) -> str | None:
    """The zip member holding channel key (``key.npy``, or ``key`` as np.load allows)."""
    names = set(archive.namelist())
    for candidate in (f"{key}.npy", key):
        if candidate in names:
            return candidate
    return None


def _read_header(archive: zipfile.ZipFile, info: zipfile.ZipInfo, name: str, key: str):
    """(shape, fortran_order, dtype, header bytes) of a member's .npy header; no data read."""
    try:
        with archive.open(info) as handle:
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                shape, fortran_order, dtype = np.lib.format.read_array_header_1_0(handle, _MAX_HEADER_SIZE)
            elif version == (2, 0):
                shape, fortran_order, dtype = np.lib.format.read_array_header_2_0(handle, _MAX_HEADER_SIZE)
            else:
                raise _fail(name, f"unsupported .npy format version {version[0]}.{version[1]} (need 1.0 or 2.0)", key)
            return shape, fortran_order, dtype, handle.tell()
    except RecordingError:
        raise
    except ValueError as error:  # no npy magic, an unparsable or oversized header
        raise _fail(name, f"unreadable member ({_first_line(error)})", key) from error
    except _UNREADABLE as error:
        raise _fail(name, f"unreadable member, damaged or truncated archive ({_first_line(error)})", key) from error


def _read_data(archive: zipfile.ZipFile, info: zipfile.ZipInfo, name: str, key: str) -> np.ndarray:
    """A member's array as native, C-ordered float64 (its header was checked before)."""
    try:
        with archive.open(info) as handle:
            array = np.lib.format.read_array(handle, allow_pickle=False, max_header_size=_MAX_HEADER_SIZE)
    except ValueError as error:
        raise _fail(name, f"unreadable member ({_first_line(error)})", key) from error
    except _UNREADABLE as error:
        raise _fail(name, f"unreadable member, damaged or truncated archive ({_first_line(error)})", key) from error
    # '>f8' and Fortran order are accepted: same values, native C layout (a copy
    # only where needed).
    return np.ascontiguousarray(array, dtype=np.float64)


def _headers(archive: zipfile.ZipFile, name: str, max_bytes: int) -> dict[str, tuple]:
    """key -> (ZipInfo, shape, dtype) of the five channels, checked against the zip
    directory and max_bytes before any array data is read."""
    members = {}
    for key in CHANNELS:
        member = _member_name(archive, key)
        if member is None:
            present = sorted(n[:-4] if n.endswith(".npy") else n for n in archive.namelist())
            raise _fail(name, f"missing (keys present: {present})", key)
        info = archive.getinfo(member)
        if info.file_size > max_bytes:  # a zip bomb declares it: refused before decompressing
            raise _fail(
                name,
                f"member declares {info.file_size} bytes uncompressed ({info.compress_size} compressed), "
                f"more than data.max_bytes = {max_bytes}; refused unread",
                key,
                RecordingTooLarge,
            )
        members[key] = (info, *_read_header(archive, info, name, key))
        _check_dtype(name, key, members[key][3], native=False)  # before sizes: a pickle has none
    sizes = {}
    for key, (info, shape, _, dtype, _) in members.items():
        if any(d < 0 for d in shape):
            raise _fail(name, f"invalid shape {shape} in the .npy header", key)
        sizes[key] = math.prod(shape) * dtype.itemsize
    total = sum(sizes.values())
    if total > max_bytes:
        raise _fail(
            name,
            f"arrays of {total} bytes ({total / 1e9:.3g} GB, from the member headers) exceed "
            f"data.max_bytes = {max_bytes}; refused unread",
            error=RecordingTooLarge,
        )
    for key, (info, shape, _, dtype, offset) in members.items():
        if info.file_size != offset + sizes[key]:
            raise _fail(
                name,
                f"member holds {info.file_size} bytes but its header declares {dtype} {shape} "
                f"({offset + sizes[key]} bytes with the header): truncated or forged",
                key,
            )
    return {key: (info, shape, dtype) for key, (info, shape, _, dtype, _) in members.items()}


def load_recording(
    path: str | os.PathLike,
    n_rollouts: int | None = None,
    min_steps: int | None = None,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
) -> dict[str, np.ndarray]:
    """Load and check a release-format recording.

    path: an ``.npz`` archive with the five CHANNELS. Other members (the
    release's ``index``, notes, junk) are ignored: never opened or read.
    n_rollouts: required S, e.g. blocks.expected_rollouts(layout); None accepts any.
    min_steps: smallest acceptable T, e.g. layout n_prefix + 1; None accepts any.
    max_bytes: largest total of the five arrays' data in bytes (config
    ``data.max_bytes``); None means DEFAULT_MAX_BYTES.
    Returns channel name -> native, C-contiguous float64 array (S, T, 3), all of
    the same shape.

    Before any data is read, each channel's zip entry and ``.npy`` header are
    checked: a member declaring more than max_bytes uncompressed (zip bomb), a
    header declaring more than max_bytes in all (RecordingTooLarge for both), a
    dtype other than float64 (object arrays: "pickled object array, refused";
    int, float32, complex ...: named), a shape other than (S, T, 3) with S, T >= 1
    or not fitting n_rollouts / min_steps, and a member whose size differs from
    what its header declares (truncated or forged) are refused. Big-endian
    float64 (``>f8``) and Fortran-ordered arrays are accepted and returned
    converted to native byte order and C order, with identical values.
    Raises RecordingError naming the file, the key and the problem.
    """
    path = Path(path)
    name = path.name
    max_bytes = DEFAULT_MAX_BYTES if max_bytes is None else int(max_bytes)
    if not path.is_file():
        raise _fail(name, f"no such file ({path})")
    # A truncated zip lacks its central directory: check the container first.
    if not zipfile.is_zipfile(path):
        raise _fail(name, "not an npz (zip) archive, or a truncated one")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, EOFError, zlib.error, OSError, ValueError) as error:
        raise _fail(name, f"unreadable npz archive ({_first_line(error)})") from error
    with archive:
        headers = _headers(archive, name, max_bytes)
        reference = None
        for key, (_, shape, _) in headers.items():
            _check_shape(name, key, shape, reference)
            reference = shape if reference is None else reference
        _check_layout(name, reference, n_rollouts, min_steps)
        arrays = {key: _read_data(archive, info, name, key) for key, (info, _, _) in headers.items()}
    check_arrays(arrays, name, n_rollouts, min_steps)
    return arrays


def metadata_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of a recording: ``<dir>/<stem>.meta.json``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.meta.json")


def metadata_text(metadata: Mapping) -> str:
    """Sorted, indented JSON so the same metadata always give the same bytes."""
    return json_text(dict(metadata), indent=2, sort_keys=True)


def load_metadata(path: str | os.PathLike) -> dict:
    """Read the recording's JSON sidecar; {} when there is none."""
    target = metadata_path(path)
    if not target.is_file():
        return {}
    try:
        return json.loads(target.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise _fail(target.name, f"unreadable metadata sidecar ({error})") from error


def sha256_of(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def save_recording(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping | None = None,
) -> Path:
    """Check and write a recording in the release format; return its path.

    arrays: the five CHANNELS, each float64 (S, T, 3); extra keys are dropped
    so that our files hold exactly the release's keys.
    metadata: written as ``<stem>.meta.json`` beside the npz when given, with
    the written npz's sha256 added under ``sha256`` (overriding any given);
    when not given, no sidecar is written and one left from an earlier file of
    that name is removed so it cannot describe data it does not belong to.
    The npz and the sidecar are written to temp files and both moved into
    place only when both are complete, so a crash never leaves a half-written
    recording or a sidecar hashing other bytes; the archive is uncompressed and
    deterministic (same arrays, same bytes).
    """
    path = Path(path)
    check_arrays(arrays, path.name)
    channels = {key: arrays[key] for key in CHANNELS}
    facts: dict[str, str] = {}

    def write_npz(temp: Path) -> None:
        with open(temp, "wb") as handle:  # a file object stops numpy appending ".npz"
            np.savez(handle, **channels)
        facts["sha256"] = sha256_of(temp)

    writers = {path: write_npz}
    sidecar = metadata_path(path)
    if metadata is not None:
        # Serialise before touching the disk: bad metadata must not leave an npz.
        metadata_text(metadata)
        # The npz is written (and hashed) first; neither moves before both are complete.
        writers[sidecar] = lambda temp: temp.write_text(metadata_text({**metadata, **facts}))
    write_atomically(writers)
    if metadata is None:
        sidecar.unlink(missing_ok=True)
    return path


def observations_actions(arrays: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Split a recording into what learners see and what they control (docs/protocol.md, "Model inputs (eq. 1)").

    Returns obs (S, T, 9) = [angles rad, velocities rad/s, measured torques Nm]
    and act (S, T, 3) = constrained torques Nm (a view, not a copy).
    """
    obs = np.concatenate(
        [arrays["measured_angles"], arrays["measured_velocities"], arrays["measured_torques"]],
        axis=-1,
    )
    return obs, arrays["constrained_torques"]
