"""What the emulator's recordings depend on, as one digest.

The emulator is seeded, so its data are a function of the config sections it
reads and of its code: two runs whose digests agree recorded the same bytes.
A measurement made on emulated data (a convergence check, a results page)
carries the digest, so that it is never taken for a measurement on other
data. Light on purpose (no numpy, no Pinocchio): the Snakefile reads it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

#: the config sections a recording and its splits read
SECTIONS = ("emulator", "safety", "controllers", "layout")
#: the modules that compute a recording and its splits (transdyn.data)
MODULES = ("emulator", "plant", "driver", "safety", "controllers", "robot", "tape", "recordings", "splits")


def _module_bytes(name: str) -> bytes:
    return (Path(__file__).parent / f"{name}.py").read_bytes()


def modules_of(read_file: Callable[[str], bytes]) -> Callable[[str], bytes]:
    """A reader of MODULES' sources (by module name) from a reader of
    repository files (by path), e.g. core.revision.git_reader(commit)."""
    return lambda name: read_file(f"src/transdyn/data/{name}.py")


def _hashed(digest, read: Callable[[str], bytes] | None) -> str:
    """digest updated with the MODULES' sources in order, as 12 hex digits."""
    for name in MODULES:
        digest.update((read or _module_bytes)(name))
    return digest.hexdigest()[:12]


def emulator_code_digest(read: Callable[[str], bytes] | None = None) -> str:
    """sha256 (12 hex digits) of the emulator's code (MODULES in order).
    read(module name) -> its source bytes; default: this package's files
    (another, e.g., reads them at a git commit)."""
    return _hashed(hashlib.sha256(), read)


def recording_digest(config: dict, read: Callable[[str], bytes] | None = None) -> str | None:
    """sha256 (12 hex digits) of the emulator's config sections and code, or
    None where the data are not the emulator's (a release has its own
    checksums). read: as emulator_code_digest's."""
    if config["data"]["source"] != "emulator":
        return None
    return _hashed(hashlib.sha256(json.dumps({key: config[key] for key in SECTIONS}, sort_keys=True).encode()), read)
