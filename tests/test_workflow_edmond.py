"""The real-release path end to end: `snakemake --configfile real.yaml` against
a Dataverse installation on 127.0.0.1 (tests/dataverse_server.py) serving a
small synthetic release (emulated recordings saved as the release saves
them: plain np.savez, the split files cut by the release's own rule, the
twin's files prefixed Sim_)."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from dataverse_server import FakeDataverse

from transdyn.data import emulator, twin
from transdyn.core.config import load_config
from transdyn.data.recordings import CHANNELS, load_recording
from transdyn.data.splits import SPLITS

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = str(Path(sys.executable).with_name("snakemake"))
CLI = str(Path(sys.executable).with_name("transdyn"))
SMOKE = REPO / "workflow" / "config" / "smoke.yaml"
REAL = REPO / "workflow" / "config" / "real.yaml"

pytestmark = pytest.mark.workflow


def reference_splits(arrays: dict, layout: dict) -> dict[str, dict]:
    """The release's extraction rule, written out plainly (not transdyn.data.splits):
    drop the prefix; in block 0 the first n_test rollouts are test_iid, the next
    n_validation validation, the rest training; block k's first n_test are
    test_transfer_k."""
    n_test, n_val = layout["n_test"], layout["n_validation"]
    size = n_test + n_val + layout["n_training"]
    cut = {key: value[:, layout["n_prefix"]:, :] for key, value in arrays.items()}
    out = {"test_iid": {k: v[:n_test] for k, v in cut.items()},
           "validation": {k: v[n_test:n_test + n_val] for k, v in cut.items()},
           "training": {k: v[n_test + n_val:size] for k, v in cut.items()}}
    for block in (1, 2, 3):
        out[f"test_transfer_{block}"] = {k: v[block * size:block * size + n_test] for k, v in cut.items()}
    return out


def _savez(path: Path, arrays: dict) -> None:
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    """A directory holding the release's 21 files, at the smoke layout."""
    root = tmp_path_factory.mktemp("release")
    config = load_config(SMOKE)
    for dataset in ("Sines", "GPs"):
        arrays, _ = emulator.record(dataset, copy.deepcopy(config))
        named = {dataset: arrays}
        if dataset == "Sines":
            sim, _ = twin.make_twin(arrays, config["twin"]["viscous_friction"], config["emulator"]["dt"])
            named["Sim_Sines"] = sim
        for name, channels in named.items():
            _savez(root / f"{name}_full.npz", channels)
            for split, part in reference_splits(channels, config["layout"]).items():
                _savez(root / f"{name}_{split}.npz", part)
    return root


def _run(*args, cwd: Path, check=True) -> subprocess.CompletedProcess:
    proc = subprocess.run([SNAKEMAKE, "-s", str(REPO / "Snakefile"), "--directory", str(cwd), *args],
                          capture_output=True, text=True, timeout=1500)
    if check and proc.returncode != 0:
        raise AssertionError(f"snakemake {' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


#: the methods the run trains: two of the paper's (the report ranks those,
#: at least two labels), each on one cell. What is tested here is the data's
#: path (the download, the published splits and twin, the tracking and the
#: report of the release's results), which every method shares.
METHODS = ("linear-sgd", "sysid-cad")


def _one_cell() -> dict:
    """The overlay that trains METHODS on one cell (real and sim, p = 1,
    h = 1, raw), on both datasets and both of the smoke rotation's blocks."""
    others = [name for name in load_config(SMOKE)["methods"] if name not in METHODS]
    return {"benchmark": {"horizons": [1], "histories": [1], "averaging": [False]},
            "methods": {name: {"variants": []} for name in others}}


def _overlay(path: Path, server: FakeDataverse, cache: Path, **data) -> Path:
    """Point real.yaml at the local server, on one cell of the grid."""
    content = {"data": {"edmond": {"base_url": server.base_url, "allow_http": True, "doi": server.doi,
                                   "cache_dir": str(cache),
                                   "retries": 1}, **data},
               **_one_cell()}
    path.write_text(yaml.safe_dump(content))
    return path


@pytest.fixture(scope="module")
def server(release):
    """One server for the module: its URL is part of the data's config, so a
    new port would (rightly) make Snakemake fetch everything again."""
    with FakeDataverse(release) as running:
        yield running


@pytest.fixture(scope="module")
def edmond_run(server, tmp_path_factory):
    """real.yaml end to end against the server, one transient 503 included."""
    workdir = tmp_path_factory.mktemp("edmond")
    server.fail("Sines_training.npz", 503, times=1)   # retried, then served
    overlay = _overlay(workdir / "local.yaml", server, workdir / "cache")
    proc = _run("-j2", "--configfile", str(SMOKE), str(REAL), str(overlay), cwd=workdir)
    return workdir, proc, list(server.hits)


def test_release_files_are_downloaded_once_and_used_as_published(edmond_run, release):
    workdir, _, hits = edmond_run
    data = workdir / "results/edmond/data"
    assert not (workdir / "results/emulator").exists()
    for split in SPLITS:
        for variant, name in (("real", "Sines"), ("real", "GPs"), ("sim", "Sines")):
            prefix = "Sim_" if variant == "sim" else ""
            ours = (data / variant / "splits" / f"{name}_{split}.npz").read_bytes()
            assert ours == (release / f"{prefix}{name}_{split}.npz").read_bytes(), (variant, name, split)
    assert (data / "sim/Sines_full.npz").read_bytes() == (release / "Sim_Sines_full.npz").read_bytes()
    # the release has no GPs twin: simulated from the real recording
    meta = json.loads((data / "sim/GPs_full.meta.json").read_text())
    assert meta["variant"] == "sim" and meta["replayed"] == "measured_torques"
    # 21 files accessed (plus one 503), each through Dataverse's redirect
    accesses = [h for h in hits if h.startswith("/api/access/datafile/")]
    assert len(accesses) == 22 and sum(h.startswith("/storage/") for h in hits) == 21


def test_derived_splits_equal_the_release_files(edmond_run, server, release, tmp_path):
    """data.splits: derive cuts exactly what the release published."""
    workdir, _, _ = edmond_run
    before = len(server.hits)
    overlay = _overlay(tmp_path / "derive.yaml", server, workdir / "cache", splits="derive", name="derived")
    _run("data", "-j2", "--configfile", str(SMOKE), str(REAL), str(overlay), cwd=workdir)
    assert len(server.hits) == before   # every file came from the cache
    for name in ("Sines", "GPs"):
        for split in SPLITS:
            derived = load_recording(workdir / f"results/derived/data/real/splits/{name}_{split}.npz")
            published = np.load(release / f"{name}_{split}.npz")
            for key in CHANNELS:
                np.testing.assert_array_equal(derived[key], published[key])


def test_edmond_results_are_tracked_and_reported_apart(edmond_run):
    from mlflow.tracking import MlflowClient

    workdir, _, _ = edmond_run
    manifest = json.loads((workdir / "results/edmond/manifest.json").read_text())
    client = MlflowClient(f"sqlite:///{workdir}/results/mlflow/mlflow.db")
    assert client.get_experiment_by_name("transdyn-emulator-Sines") is None
    experiment = client.get_experiment_by_name("transdyn-edmond-Sines")
    runs = [r for r in client.search_runs([experiment.experiment_id], max_results=1000)
            if r.data.tags.get("transdyn.run_type") == "model"]
    assert runs and all(r.data.tags["data_source"] == "edmond" for r in runs)
    # each method on one cell: real and sim, blocks 0 and 3
    assert sorted(r.data.tags["transdyn.key"] for r in runs) == sorted(
        f"{variant}/Sines/b{block}/{method}/p1_h1_raw" for variant in ("real", "sim") for block in (0, 3)
        for method in METHODS)
    from transdyn.data.splits import training_split

    for run in runs:   # block 0 on the release's published split, a rotation block on its cut of _full
        variant, block = run.data.params["variant"], int(run.data.params["train_block"])
        training = f"results/edmond/data/{variant}/splits/Sines_{training_split(block)}.npz"
        assert run.data.tags["data.training.sha256"] == manifest["files"][training]["sha256"]
    html = (workdir / "results/edmond/report.html").read_text()
    assert "real robot" in html and "lab emulator" not in html.split("<h2")[0]
    assert "no sha256 pinned" in html
    assert manifest["files"]["results/edmond/data/real/Sines_full.npz"]["sha256"][:12] in html


def test_rerun_is_cached_and_verify_detects_a_changed_split(edmond_run, server):
    workdir, _, _ = edmond_run
    overlay = _overlay(workdir / "local.yaml", server, workdir / "cache")
    out = _run("-n", "--configfile", str(SMOKE), str(REAL), str(overlay), cwd=workdir).stdout
    assert "Nothing to be done" in out
    manifest = workdir / "results/edmond/manifest.json"
    ok = subprocess.run([CLI, "verify", str(manifest)], cwd=workdir, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    target = workdir / "results/edmond/data/real/splits/Sines_test_iid.npz"
    content = bytearray(target.read_bytes())
    content[len(content) // 2] ^= 0xFF   # one byte of the data, flipped
    target.write_bytes(bytes(content))
    bad = subprocess.run([CLI, "verify", str(manifest)], cwd=workdir, capture_output=True, text=True)
    assert bad.returncode == 1 and "Sines_test_iid.npz" in bad.stdout + bad.stderr
