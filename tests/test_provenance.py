"""The provenance manifest over real data files, and `transdyn verify`."""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import subprocess
import sys
import zlib
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from transdyn.tracking import provenance

from transdyn.data import recordings
from transdyn.core.config import load_config
from transdyn.data.twin import write_twin
from transdyn.stages.data import normalize as write_normalization
from transdyn.data.splits import split_names, write_splits

LAYOUT = {"n_blocks": 2, "n_test": 1, "n_validation": 1, "n_training": 2,
          "n_steps_recorded": 40, "n_prefix": 5}
ROOT = Path("results/emulator")
DATA = ROOT / "data"
MANIFEST = ROOT / "manifest.json"
NORMALIZATION = [(1, 1, "avg"), (1, 1, "raw")]
TRANSDYN = Path(sys.executable).with_name("transdyn")


def _arrays(seed: int, n_rollouts: int = 8, n_steps: int = 40) -> dict:
    rng = np.random.default_rng(seed)
    return {key: 0.01 * rng.standard_normal((n_rollouts, n_steps, 3)) for key in recordings.CHANNELS}


def _emulator_metadata(config: dict, dataset: str) -> dict:
    """A sidecar shaped like emulator.record's (without recording for seconds)."""
    em = config["emulator"]
    return {"source": "emulator", "dataset": dataset, "seed": [em["seed"], zlib.crc32(dataset.encode())],
            "emulator": em, "safety": config["safety"], "controllers": config["controllers"][dataset],
            "layout": LAYOUT}


@pytest.fixture(scope="module")
def config() -> dict:
    config = copy.deepcopy(load_config())
    config["layout"] = dict(LAYOUT)
    return config


@pytest.fixture(scope="module")
def built(tmp_path_factory, config) -> tuple[Path, list[str]]:
    """A results tree made by the workflow's own functions, paths relative to its base."""
    base = tmp_path_factory.mktemp("workdir")
    paths = []
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(base)
        real = DATA / "real" / "Sines_full.npz"
        sim = DATA / "sim" / "Sines_full.npz"
        recordings.save_recording(real, _arrays(1), _emulator_metadata(config, "Sines"))
        write_twin(str(real), str(sim), config["twin"], config["emulator"]["dt"])
        paths += [str(real), str(sim)]
        for variant, full in (("real", real), ("sim", sim)):
            out_dir = DATA / variant / "splits"
            write_splits(str(full), out_dir, "Sines", LAYOUT)
            paths += [str(out_dir / f"Sines_{split}.npz") for split in split_names(LAYOUT)]
        norm = [str(DATA / "real" / "normalization" / f"Sines_b0_p{p}_h{h}_{avg}.npz") for p, h, avg in NORMALIZATION]
        write_normalization(str(DATA / "real" / "splits" / "Sines_training.npz"), norm, NORMALIZATION)
        paths += norm
    return base, paths


@pytest.fixture
def tree(built, tmp_path, monkeypatch, config) -> tuple[list[str], dict]:
    """A fresh copy of the tree with its manifest, as the working directory."""
    base, paths = built
    work = tmp_path / "work"
    shutil.copytree(base, work)
    monkeypatch.chdir(work)
    return paths, provenance.write_manifest(paths, MANIFEST, config)


def _split(variant: str = "real", split: str = "validation") -> str:
    return str(DATA / variant / "splits" / f"Sines_{split}.npz")


def test_entries_hash_size_kind_and_source(tree, config):
    paths, manifest = tree
    assert json.loads(MANIFEST.read_text()) == manifest
    assert manifest["results_name"] == "emulator" and manifest["data_source"] == "emulator"
    assert datetime.fromisoformat(manifest["created"]).tzinfo is not None
    assert sorted(manifest["files"]) == sorted(paths) and len(paths) == 2 + 2 * 4 + 2
    for path, entry in manifest["files"].items():
        content = Path(path).read_bytes()
        assert entry["path"] == path
        assert entry["sha256"] == hashlib.sha256(content).hexdigest()
        assert entry["size"] == len(content)
    files = manifest["files"]
    real, sim = str(DATA / "real" / "Sines_full.npz"), str(DATA / "sim" / "Sines_full.npz")
    assert files[real]["file_type"] == files[sim]["file_type"] == "recording"
    assert files[real]["source"] == {"type": "emulator", "seed": config["emulator"]["seed"]}
    assert files[real]["config_keys"] == ["data.source", "data.datasets", "layout", "emulator",
                                          "safety", "controllers"]
    assert files[sim]["source"] == {"type": "derived", "from": [real]}
    assert files[sim]["config_keys"] == ["twin", "emulator.dt", "data.twin"]
    for variant, full in (("real", real), ("sim", sim)):
        entry = files[_split(variant, "test_transfer_1")]
        assert entry["file_type"] == "split"
        assert entry["source"] == {"type": "derived", "from": [full]}
        assert entry["config_keys"] == ["layout", "data.splits"]
    norm = files[str(DATA / "real" / "normalization" / "Sines_b0_p1_h1_avg.npz")]
    assert norm["file_type"] == "normalization"
    assert norm["source"] == {"type": "derived", "from": [_split("real", "training")]}
    assert norm["config_keys"] == ["benchmark.horizons", "benchmark.histories", "benchmark.averaging"]


def test_config_digest_follows_only_the_keys_that_made_the_file(tree, config):
    _, manifest = tree
    real = str(DATA / "real" / "Sines_full.npz")
    sim, split = str(DATA / "sim" / "Sines_full.npz"), _split()
    norm = str(DATA / "real" / "normalization" / "Sines_b0_p1_h1_raw.npz")
    before = {path: manifest["files"][path]["config_digest"] for path in (real, sim, split, norm)}

    def digests(edit):
        changed = copy.deepcopy(config)
        edit(changed)
        return {path: provenance.describe(path, changed)["config_digest"] for path in before}

    def seed(c):
        c["emulator"]["seed"] += 1

    def prefix(c):
        c["layout"]["n_prefix"] += 1

    def friction(c):
        c["twin"]["viscous_friction"] = [0.02, 0.02, 0.02]

    def horizons(c):
        c["benchmark"]["horizons"] = [1, 10]

    def unrelated(c):
        c["report"]["n_bootstrap"] = 7
        c["methods"]["nn"]["hyperparameters"]["batch_size"] = 64

    changed = {path for path, d in digests(seed).items() if d != before[path]}
    assert changed == {real}
    changed = {path for path, d in digests(prefix).items() if d != before[path]}
    assert changed == {real, split}  # the emulator records the layout too
    changed = {path for path, d in digests(friction).items() if d != before[path]}
    assert changed == {sim}
    changed = {path for path, d in digests(horizons).items() if d != before[path]}
    assert changed == {norm}
    assert digests(unrelated) == before


def test_verify_ok_then_changed_then_missing(tree):
    paths, _ = tree
    results = provenance.verify(MANIFEST)
    assert [r["path"] for r in results] == sorted(paths)
    assert all(r["status"] == "ok" and r["actual"] == r["expected"] for r in results)

    target = Path(_split())
    content = bytearray(target.read_bytes())
    content[len(content) // 2] ^= 0xFF
    target.write_bytes(bytes(content))
    results = {r["path"]: r for r in provenance.verify(MANIFEST)}
    assert [p for p, r in results.items() if r["status"] != "ok"] == [str(target)]
    assert results[str(target)]["status"] == "changed"
    assert results[str(target)]["actual"] == hashlib.sha256(bytes(content)).hexdigest()

    target.unlink()
    results = {r["path"]: r for r in provenance.verify(MANIFEST)}
    assert [p for p, r in results.items() if r["status"] != "ok"] == [str(target)]
    assert results[str(target)] | {"path": None} == {
        "path": None, "status": "missing", "expected": results[str(target)]["expected"], "actual": None}


def test_verify_resolves_against_a_root(tree, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    results = provenance.verify(tmp_path / "work" / MANIFEST, root=tmp_path / "work")
    assert {r["status"] for r in results} == {"ok"}


def _cli(*args):
    return subprocess.run([str(TRANSDYN), "verify", *args], capture_output=True, text=True, timeout=60,
                          check=False)


def test_cli_verify(tree):
    paths, _ = tree
    done = _cli()  # the default: results/<name>/manifest.json of the default config
    assert done.returncode == 0, done.stderr
    assert f"{len(paths)} files ok" in done.stdout

    target = Path(_split("sim", "test_iid"))
    target.write_bytes(target.read_bytes() + b"\0")
    done = _cli(str(MANIFEST))
    assert done.returncode == 1
    lines = done.stdout.strip().splitlines()
    assert lines[0].startswith(f"changed: {target}")
    assert lines[-1] == f"1 of {len(paths)} files changed: {target}"

    done = _cli("nowhere/manifest.json")
    assert done.returncode == 1
    assert len(done.stderr.strip().splitlines()) == 1 and "nowhere/manifest.json" in done.stderr


def test_data_tags(tree):
    _, manifest = tree
    roles = {"training": _split(split="training"), "validation": _split(),
             "normalization": str(DATA / "real" / "normalization" / "Sines_b0_p1_h1_avg.npz")}
    tags = provenance.data_tags(manifest, roles)
    assert set(tags) == {f"data.{role}.{field}" for role in roles for field in ("path", "sha256")}
    for role, path in roles.items():
        assert tags[f"data.{role}.path"] == path
        assert tags[f"data.{role}.sha256"] == hashlib.sha256(Path(path).read_bytes()).hexdigest()
    assert provenance.data_tags(manifest, {"training": "./" + roles["training"]})["data.training.sha256"] \
        == tags["data.training.sha256"]
    with pytest.raises(KeyError, match="Sines_test_transfer_9.npz"):
        provenance.data_tags(manifest, {"test_transfer_9": _split(split="test_transfer_9")})


def test_input_hashes_table(tree):
    _, manifest = tree
    table = provenance.input_hashes_table(manifest)
    assert list(table.columns) == ["path", "file_type", "sha256", "size_mb", "source"]
    assert len(table) == len(manifest["files"])
    row = table.set_index("path").loc[str(DATA / "real" / "Sines_full.npz")]
    assert row["sha256"] == manifest["files"][str(DATA / "real" / "Sines_full.npz")]["sha256"][:12]
    assert row["source"] == "emulator seed 20200601" and row["file_type"] == "recording"


def _acquired(path: Path, metadata: dict) -> str:
    """A recording installed like acquire does: its sidecar holds its sha256."""
    recordings.save_recording(path, _arrays(2))
    recordings.metadata_path(path).write_text(recordings.metadata_text({**metadata, "sha256": provenance.sha256_file(path)}))
    return str(path)


def test_edmond_and_local_sources_and_unpinned_note(tmp_path, monkeypatch, config):
    monkeypatch.chdir(tmp_path)
    edmond = copy.deepcopy(config)
    edmond["data"]["source"] = "edmond"
    data = Path("results/edmond/data/real")
    origin = {"source": "edmond", "doi": "10.17617/3.ZT6K7P", "base_url": "https://edmond.mpg.de",
              "md5": "0" * 32}
    sines = _acquired(data / "Sines_full.npz", {**origin, "url": "https://e/api/access/datafile/11",
                                                  "file_id": 11, "sha256_pinned": None})
    gps = _acquired(data / "GPs_full.npz", {**origin, "url": "https://e/api/access/datafile/12",
                                              "file_id": 12, "sha256_pinned": "a" * 64})
    manifest = provenance.write_manifest([sines, gps], "results/edmond/manifest.json", edmond)
    assert manifest["results_name"] == "edmond" and manifest["data_source"] == "edmond"
    assert manifest["files"][sines]["source"] == {
        "type": "edmond", "file": "Sines_full.npz", "doi": "10.17617/3.ZT6K7P",
        "url": "https://e/api/access/datafile/11", "file_id": 11, "md5": "0" * 32, "sha256_pinned": None}
    keys = manifest["files"][sines]["config_keys"]
    assert keys[0] == "data.source" and all(k.startswith("data.edmond.") for k in keys[1:])
    note = provenance.unpinned_note(manifest)
    assert note is not None and "\n" not in note
    assert "Sines_full.npz" in note and "GPs_full.npz" not in note
    assert "MD5" in note and "data.edmond.sha256" in note
    assert provenance.unpinned_note({"files": {gps: manifest["files"][gps]}}) is None

    # the release's own twin and split files: acquired, not derived
    twin = provenance.describe(_acquired(Path("results/edmond/data/sim/Sines_full.npz"),
                                         {**origin, "sha256_pinned": None, "variant": "sim"}), edmond)
    assert twin["source"]["type"] == "edmond" and twin["source"]["file"] == "Sim_Sines_full.npz"
    assert "data.twin" in twin["config_keys"]
    split = provenance.describe(_acquired(Path("results/edmond/data/sim/splits/Sines_training.npz"),
                                          {**origin, "release_file": "Sim_Sines_training.npz",
                                           "sha256_pinned": None, "split": "training"}), edmond)
    assert split["file_type"] == "split" and split["source"]["file"] == "Sim_Sines_training.npz"
    assert "data.splits" in split["config_keys"]
    note = provenance.unpinned_note({"files": {e["path"]: e for e in (twin, split)}})
    assert "Sim_Sines_full.npz, Sim_Sines_training.npz" in note

    local = _acquired(Path("results/local/data/real/Sines_full.npz"),
                      {"source": "local", "dataset": "Sines", "local_dir": "/data/release"})
    entry = provenance.describe(local, config)
    assert entry["source"] == {"type": "local", "path": "/data/release/Sines_full.npz"}
    assert provenance.unpinned_note({"files": {local: entry}}) is None


def test_emulator_manifest_has_no_unpinned_note(tree):
    assert provenance.unpinned_note(tree[1]) is None


def test_refusals(tree, config):
    for path in ("results/emulator/data/real/notes.npz", "results/emulator/models/real/x.npz",
                 "results/emulator/data/real/Sines_full.meta.json"):
        with pytest.raises(ValueError, match="not a data file") as error:
            provenance.describe(path, config)
        assert str(error.value).startswith(path) and "\n" not in str(error.value)
    bare = DATA / "real" / "GPs_full.npz"
    recordings.save_recording(bare, _arrays(3))
    with pytest.raises(ValueError, match="no metadata sidecar"):
        provenance.describe(bare, config)
    with pytest.raises(FileNotFoundError, match="GPs_test_iid.npz"):
        provenance.describe(DATA / "real" / "splits" / "GPs_test_iid.npz", config)
    # an acquired file whose bytes no longer match the sha256 recorded at acquisition
    tampered = _acquired(DATA / "sim" / "GPs_full.npz", {"source": "local", "local_dir": "/data"})
    Path(tampered).write_bytes(Path(tampered).read_bytes() + b"\0")
    with pytest.raises(ValueError, match="differs"):
        provenance.describe(tampered, config)
