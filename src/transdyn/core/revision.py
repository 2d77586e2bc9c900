"""The code revision a result was made with: reports, errors files and MLflow
runs name it; the repository's files as they are, or as they were at a commit
(the digests of what a published result rests on are taken there)."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from pathlib import Path

#: the checkout's root, for what only a checkout has (its git history); an installed package does not use it
REPO_ROOT = Path(__file__).resolve().parents[3]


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


def worktree_reader(path: str) -> bytes:
    """A repository file's bytes in this checkout (path relative to its root)."""
    return (REPO_ROOT / path).read_bytes()


def git_reader(commit: str) -> Callable[[str], bytes]:
    """A reader of repository files as they were at `commit` (git show)."""
    def read(path: str) -> bytes:
        done = subprocess.run(["git", "show", f"{commit}:{path}"], cwd=REPO_ROOT, capture_output=True, timeout=30)
        if done.returncode:
            raise FileNotFoundError(f"{path} at commit {commit}: {done.stderr.decode().strip()}")
        return done.stdout
    return read
