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
from pathlib import Path

#: the config sections a recording and its splits read
SECTIONS = ("emulator", "safety", "controllers", "layout")
#: the modules that compute a recording and its splits (transdyn.data)
MODULES = ("emulator", "plant", "driver", "safety", "controllers", "robot", "tape", "recordings", "splits")


def recording_digest(config: dict) -> str | None:
    """sha256 (12 hex digits) of the emulator's config sections and code, or
    None where the data are not the emulator's (a release has its own checksums)."""
    if config["data"]["source"] != "emulator":
        return None
    digest = hashlib.sha256(json.dumps({key: config[key] for key in SECTIONS}, sort_keys=True).encode())
    here = Path(__file__).parent
    for name in MODULES:
        digest.update((here / f"{name}.py").read_bytes())
    return digest.hexdigest()[:12]
