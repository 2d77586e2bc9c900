"""Shared fixtures: small real (emulated) and twin recordings, and one whole
smoke workflow run, each made once per session."""

from __future__ import annotations

import copy
import os
import time
from pathlib import Path

import pytest
from hypothesis import settings

from smoke_run import JOBS, SMOKE_SECONDS, run_smoke

from transdyn.data import emulator, recordings, splits, twin
from transdyn.core.config import load_config

# CI draws the same examples every run (a failure there is reproducible); locally they vary
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
if os.environ.get("CI", "").lower() == "true":
    settings.load_profile("ci")

SMALL_LAYOUT = dict(n_blocks=4, n_test=2, n_validation=1, n_training=3, n_steps_recorded=2200, n_prefix=200)


@pytest.fixture(scope="session")
def default_config() -> dict:
    return load_config()


@pytest.fixture(scope="session")
def small_config(default_config) -> dict:
    """The default config with a tiny layout (6 rollouts per block, T = 2000)."""
    config = copy.deepcopy(default_config)
    config["layout"] = dict(SMALL_LAYOUT)
    return config


@pytest.fixture(scope="session")
def small_recordings(small_config) -> dict:
    """{"real": arrays, "sim": arrays} for Sines (five channels, (24, 2200, 3))."""
    real, _ = emulator.record("Sines", small_config)
    sim, _ = twin.make_twin(real, small_config["twin"]["viscous_friction"], small_config["emulator"]["dt"])
    return {"real": real, "sim": sim}


@pytest.fixture(scope="session")
def small_splits(small_recordings, small_config) -> dict:
    """{variant: {split: (observations (S,T,9), actions (S,T,3))}}."""
    out = {}
    for variant, arrays in small_recordings.items():
        parts = splits.split_recording(arrays, small_config["layout"])
        out[variant] = {name: recordings.observations_actions(part) for name, part in parts.items()}
    return out


@pytest.fixture(scope="session")
def smoke_data(tmp_path_factory) -> Path:
    """The workdir of one whole smoke run (results/, .snakemake/), shared by
    test_workflow.py, test_browser.py and others: the suite's costliest step."""
    return run_smoke(tmp_path_factory.mktemp("smoke"))


_SESSION_START = time.perf_counter()


def pytest_terminal_summary(terminalreporter):
    """The suite's wall time beside the smoke DAG's own, so that two machines can be compared
    (the suite's target: 10 minutes on a machine that runs the smoke DAG in about 4.5 min)."""
    suite = time.perf_counter() - _SESSION_START
    smoke = ", ".join(f"{s:.0f} s" for s in SMOKE_SECONDS) or "not run"
    terminalreporter.write_line(f"transdyn: tests took {suite:.0f} s ({suite / 60:.1f} min); "
                                f"the whole smoke DAG (-j{JOBS}): {smoke}; CPUs: {os.cpu_count()}")
