"""The code revision a result was made with: reports, errors files and MLflow runs name it."""

from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit(short: bool = True) -> str:
    """Hash (short, else the full 40 digits) of the checkout this library runs
    from, or "unknown" (no git, not a repository, e.g. an installed wheel)."""
    try:
        done = subprocess.run(["git", "rev-parse", *(["--short"] if short else []), "HEAD"],
                              cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = done.stdout.strip()
    return commit if done.returncode == 0 and commit else "unknown"
