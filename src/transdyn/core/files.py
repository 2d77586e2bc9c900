"""Writing files so that a reader, or a job killed half-way, sees the old
content or the new, never a partial file: temp files beside their target, moved
into place in one step; whole directories swapped in one step; JSON encoding
of numpy values. Every module that writes an output goes through here."""

from __future__ import annotations

import ctypes
import glob
import json
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

log = logging.getLogger(__name__)


# ---- JSON ------------------------------------------------------------------------

def json_default(value):
    """Let numpy scalars and arrays (seeds, parameters) go into the sidecar."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"metadata value of type {type(value).__name__} is not JSON serializable")


def json_text(content, indent: int | None = 2, sort_keys: bool = False) -> str:
    """JSON of content (numpy values allowed) ending in a newline."""
    return json.dumps(content, indent=indent, sort_keys=sort_keys, default=json_default) + "\n"


def write_json(path, content, indent: int | None = 2, sort_keys: bool = False) -> Path:
    """content as JSON at path, written atomically."""
    path = Path(path)
    text = json_text(content, indent, sort_keys)
    write_atomically({path: lambda temp: temp.write_text(text)})
    return path


# ---- files -----------------------------------------------------------------------

def temp_beside(path: Path) -> Path:
    """Create an empty hidden temp file in path's directory (same file system, so
    os.replace is atomic) and return its path.

    Temp files of this path that a killed writer left behind are removed
    first: one job writes a given output at a time, so they are stale, and
    left in place they would be swept up with the folder (the report's run
    uploads the whole tables/ folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        stale.unlink(missing_ok=True)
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


# ---- directories -----------------------------------------------------------------

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2  # renameat2 flag: swap two existing paths in one step (Linux >= 3.15)


def _exchange(a: Path, b: Path) -> bool:
    """Swap a and b atomically with renameat2(RENAME_EXCHANGE); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):   # glibc < 2.28 has no wrapper
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    errno = ctypes.get_errno()
    log.debug("renameat2(RENAME_EXCHANGE) failed: %s", os.strerror(errno))
    return False


def make_temp_dir(directory: Path) -> Path:
    """An empty hidden directory beside directory (same file system), for
    its new content; stale ones of a killed earlier writer are removed first."""
    directory.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(directory)
    return Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.tmp-"))


def remove_stale_temps(directory: Path) -> list[Path]:
    """Remove the temp directories a killed writer of directory left beside it.

    One job writes one directory at a time (Snakemake never runs two jobs
    for the same output), so any temp left for this name is stale."""
    stale = sorted(directory.parent.glob(f".{directory.name}.tmp-*"))
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
        log.info("removed %s, left by an interrupted write", path)
    return stale


def replace_directory(new: Path, directory: Path) -> None:
    """Move the complete directory new to directory, replacing any old one.

    With no old directory a rename does it atomically. Otherwise the two are
    exchanged in one step (Linux renameat2) and the old content, now at new,
    is deleted; where that is unsupported the old directory is first renamed
    aside, leaving a moment without it."""
    if not directory.exists():
        os.replace(new, directory)
        return
    if _exchange(new, directory):
        shutil.rmtree(new, ignore_errors=True)
        return
    aside = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.tmp-old-"))
    os.replace(directory, aside / "old")
    os.replace(new, directory)
    shutil.rmtree(aside, ignore_errors=True)


def write_csv(df, path, index: bool = False) -> Path:
    """A table (a pandas DataFrame) as CSV, written atomically."""
    path = Path(path)
    write_atomically({path: lambda temp: df.to_csv(temp, index=index)})
    return path
