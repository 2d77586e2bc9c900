"""Putting a freshly written directory in place of an old one, with no moment
at which the destination is missing (a reader, or a job killed half-way,
sees the old model or the new one, never none)."""

from __future__ import annotations

import ctypes
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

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
