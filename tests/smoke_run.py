"""Running the workflow from the tests: the snakemake command of this venv,
the smoke config, and the one smoke run that test_workflow.py and
test_browser.py share (the `smoke_data` fixture in conftest.py; the
suite's costliest step, so it runs once per session)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = str(Path(sys.executable).with_name("snakemake"))
SMOKE = REPO / "workflow" / "config" / "smoke.yaml"


def snakemake(*args, cwd=REPO, check=True) -> subprocess.CompletedProcess:
    cmd = [SNAKEMAKE, "-s", str(REPO / "Snakefile"), *args]
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=1200)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


#: the smoke run's terminal output, under its workdir
SNAKEMAKE_LOG = "snakemake-output.log"

#: wall seconds of each whole smoke DAG this session ran (the suite's summary prints them)
SMOKE_SECONDS: list[float] = []


#: as many jobs as the machine has cores: more only makes the jobs' threads contend
JOBS = os.cpu_count() or 1


def run_smoke(workdir: Path) -> Path:
    """The whole smoke DAG in workdir, JOBS jobs at a time."""
    start = time.perf_counter()
    proc = snakemake(f"-j{JOBS}", "--configfile", str(SMOKE), "--directory", str(workdir))
    SMOKE_SECONDS.append(time.perf_counter() - start)
    # what the user's terminal shows (the jobs' stderr among it), for the quiet-log test
    (workdir / SNAKEMAKE_LOG).write_text(proc.stdout + proc.stderr, encoding="utf-8")
    return workdir
