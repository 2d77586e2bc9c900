"""Acquiring recordings: Edmond through a local Dataverse server (tests/dataverse_server.py),
local copies, release files by name, dispatch."""

from __future__ import annotations

import hashlib
import socket

import numpy as np
import pytest
from dataverse_server import FakeDataverse

from transdyn.data import acquire as acq
from transdyn.data import dataverse
from transdyn.data import recordings as rec

# 4 blocks x (1 test + 0 validation + 1 training) = 8 rollouts of 50 steps.
LAYOUT = {"n_blocks": 4, "n_test": 1, "n_validation": 0, "n_training": 1, "n_prefix": 10}


def write_release(path, n_rollouts=8, n_steps=50, seed=0):
    """Write a small release-format file (plain np.savez, like the release) and return its bytes."""
    rng = np.random.default_rng(seed)
    with open(path, "wb") as handle:
        np.savez(handle, **{key: rng.normal(size=(n_rollouts, n_steps, 3)) for key in rec.CHANNELS})
    return path.read_bytes()


DOI = "10.17617/3.ZT6K7P"
PROXY_VARIABLES = ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy")


@pytest.fixture
def server(tmp_path, monkeypatch):
    """A local Dataverse installation serving tmp_path/served as dataset DOI."""
    for name in PROXY_VARIABLES:
        monkeypatch.delenv(name, raising=False)  # 127.0.0.1 must be reached directly
    monkeypatch.setattr(dataverse, "BACKOFF_S", 0.01)
    root = tmp_path / "served"
    root.mkdir()
    with FakeDataverse(root, doi=DOI) as running:
        yield running


def edmond_data(server, tmp_path, sha256=None, retries=3, allow_http=True):
    """data.edmond of the local server, which is plain http: allowed unless allow_http=False."""
    return {
        "source": "edmond",
        "local_dir": None,
        "edmond": {
            "doi": DOI,
            "base_url": server.base_url,
            "sha256": sha256 or {},
            "cache_dir": str(tmp_path / "cache"),
            "timeout_s": 5,
            "retries": retries,
            "allow_http": allow_http,
        },
    }


def edmond_config(server, tmp_path, sha256=None):
    return {"data": edmond_data(server, tmp_path, sha256), "layout": LAYOUT}


def release_files(cache):
    """The cached release files (not the records beside them)."""
    return sorted(p.name for p in cache.iterdir() if p.suffix == ".npz") if cache.exists() else []


# --- fetch_release_file -----------------------------------------------------------------


def test_fetch_release_file_edmond_any_listed_file(server, tmp_path):
    names = ["Sines_full.npz", "Sines_training.npz", "Sines_test_transfer_1.npz", "Sim_Sines_full.npz",
             "Sim_Sines_training.npz"]
    served = {name: write_release(server.root / name, seed=seed) for seed, name in enumerate(names)}
    data = edmond_data(server, tmp_path)
    for name in ["Sines_test_transfer_1.npz", "Sim_Sines_training.npz"]:
        path = acq.fetch_release_file(data, name)
        assert path == (tmp_path / "cache" / name).resolve()
        assert path.read_bytes() == served[name]
    hits = len(server.hits)
    assert acq.fetch_release_file(data, "Sim_Sines_training.npz").read_bytes() == served["Sim_Sines_training.npz"]
    assert len(server.hits) == hits  # cached
    assert release_files(tmp_path / "cache") == ["Sim_Sines_training.npz", "Sines_test_transfer_1.npz"]


def test_fetch_release_file_edmond_failure_is_acquire_error(server, tmp_path):
    write_release(server.root / "Sines_full.npz")
    with pytest.raises(acq.AcquireError) as caught:
        acq.fetch_release_file(edmond_data(server, tmp_path), "Sines_validation.npz")
    message = str(caught.value)
    assert "Sines_validation.npz" in message and f"doi:{DOI}" in message and "its files: Sines_full.npz" in message
    assert isinstance(caught.value.__cause__, dataverse.DataverseError)


def test_fetch_release_file_edmond_pinned_sha256_by_file_name(server, tmp_path):
    write_release(server.root / "Sim_Sines_test_iid.npz")
    data = edmond_data(server, tmp_path, sha256={"Sim_Sines_test_iid.npz": "a" * 64})
    with pytest.raises(acq.AcquireError, match=r"data\.edmond\.sha256\.Sim_Sines_test_iid\.npz"):
        acq.fetch_release_file(data, "Sim_Sines_test_iid.npz")
    assert release_files(tmp_path / "cache") == []


def test_fetch_release_file_local(tmp_path):
    (tmp_path / "release").mkdir()
    write_release(tmp_path / "release" / "Sines_training.npz")
    data = {"source": "local", "local_dir": str(tmp_path / "release")}
    assert acq.fetch_release_file(data, "Sines_training.npz") == tmp_path / "release" / "Sines_training.npz"
    with pytest.raises(acq.AcquireError) as caught:
        acq.fetch_release_file(data, "Sim_Sines_training.npz")
    assert str(tmp_path / "release" / "Sim_Sines_training.npz") in str(caught.value)
    assert "data.local_dir" in str(caught.value)
    with pytest.raises(acq.AcquireError, match="data.local_dir is not set"):
        acq.fetch_release_file({"source": "local", "local_dir": None}, "Sines_training.npz")


def test_fetch_release_file_emulator_and_unknown_source():
    with pytest.raises(acq.AcquireError, match="data.source is 'emulator'"):
        acq.fetch_release_file({"source": "emulator"}, "Sines_training.npz")
    with pytest.raises(acq.AcquireError, match="unknown data.source 'ftp'"):
        acq.fetch_release_file({"source": "ftp"}, "Sines_training.npz")


# --- acquire(source=edmond) -------------------------------------------------------------


def test_acquire_edmond(server, tmp_path):
    data = write_release(server.root / "Sines_full.npz")
    write_release(server.root / "GPs_full.npz", seed=1)
    dest = tmp_path / "results" / "data" / "real" / "Sines_full.npz"
    assert acq.acquire_recording(edmond_config(server, tmp_path), "Sines", dest) == dest
    assert dest.read_bytes() == data
    assert server.access_hits() == [f"/api/access/datafile/{server.file_id('Sines_full.npz')}"]
    expected = {
        "source": "edmond",
        "dataset": "Sines",
        "file": "Sines_full.npz",
        "doi": DOI,
        "base_url": server.base_url,
        "url": server.datafile_url("Sines_full.npz"),
        "file_id": server.file_id("Sines_full.npz"),
        "md5": hashlib.md5(data).hexdigest(),
        "sha256_pinned": None,
        "sha256": hashlib.sha256(data).hexdigest(),
    }
    assert rec.load_metadata(dest) == expected
    assert sorted(p.name for p in dest.parent.iterdir()) == ["Sines_full.meta.json", "Sines_full.npz"]
    # Again from the cache, without the server: the sidecar still says where the file came from.
    server.close()
    again = tmp_path / "again" / "Sines_full.npz"
    acq.acquire_recording(edmond_config(server, tmp_path), "Sines", again)
    assert rec.load_metadata(again) == expected


def test_acquire_edmond_pinned(server, tmp_path):
    data = write_release(server.root / "GPs_full.npz")
    sha256 = hashlib.sha256(data).hexdigest()
    dest = tmp_path / "out" / "GPs_full.npz"
    acq.acquire_recording(edmond_config(server, tmp_path, sha256={"GPs_full.npz": sha256}), "GPs", dest)
    meta = rec.load_metadata(dest)
    assert meta["sha256_pinned"] == meta["sha256"] == sha256


def test_acquire_edmond_wrong_layout_writes_nothing(server, tmp_path):
    write_release(server.root / "Sines_full.npz", n_rollouts=6)
    out = tmp_path / "out"
    with pytest.raises(rec.RecordingError, match="expected S = 8 rollouts"):
        acq.acquire_recording(edmond_config(server, tmp_path), "Sines", out / "Sines_full.npz")
    assert not out.exists() or list(out.iterdir()) == []
    # A well-formed file stays cached: the layout in the config may be what is wrong.
    assert release_files(tmp_path / "cache") == ["Sines_full.npz"]


def test_acquire_edmond_invalid_recording_is_removed_from_cache(server, tmp_path):
    write_release(server.root / "Sines_full.npz")
    arrays = dict(np.load(server.root / "Sines_full.npz"))
    arrays["measured_torques"][0, 0, 0] = np.nan
    with open(server.root / "Sines_full.npz", "wb") as handle:
        np.savez(handle, **arrays)
    out = tmp_path / "out"
    with pytest.raises(acq.AcquireError) as caught:
        acq.acquire_recording(edmond_config(server, tmp_path), "Sines", out / "Sines_full.npz")
    message = str(caught.value)
    assert "'measured_torques': 1 NaN" in message and "removed from the cache" in message
    assert list((tmp_path / "cache").iterdir()) == []  # neither the file nor its record
    assert not out.exists()


@pytest.mark.parametrize("fault", ["sha256", "missing", "503", "unreachable"])
def test_acquire_edmond_download_failure_writes_nothing(server, tmp_path, fault):
    write_release(server.root / "Sines_full.npz")
    config = edmond_config(server, tmp_path)
    expected = {
        "sha256": "data.edmond.sha256.Sines_full.npz",
        "missing": "HTTP 404 Not Found",
        "503": "HTTP 503",
        "unreachable": "connection refused",
    }[fault]
    if fault == "sha256":
        config["data"]["edmond"]["sha256"] = {"Sines_full.npz": "f" * 64}
    elif fault == "missing":
        server.missing("Sines_full.npz")
    elif fault == "503":
        server.fail("Sines_full.npz", 503, times=None)
        config["data"]["edmond"]["retries"] = 1
    else:
        config["data"]["edmond"]["base_url"] = f"http://127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    with pytest.raises(acq.AcquireError) as caught:
        acq.acquire_recording(config, "Sines", out / "Sines_full.npz")
    assert expected in str(caught.value) and "Sines_full.npz" in str(caught.value)
    assert "\n" not in str(caught.value)
    assert not out.exists() or list(out.iterdir()) == []
    cache = tmp_path / "cache"
    assert not cache.exists() or list(cache.iterdir()) == []


def test_acquire_edmond_plain_http_refused_before_any_request(server, tmp_path):
    write_release(server.root / "Sines_full.npz")
    for allow_http in (False, None):  # false, and absent (the default: refused)
        data = edmond_data(server, tmp_path, allow_http=allow_http)
        if allow_http is None:
            del data["edmond"]["allow_http"]
        out = tmp_path / "out"
        with pytest.raises(acq.AcquireError) as caught:
            acq.acquire_recording({"data": data, "layout": LAYOUT}, "Sines", out / "Sines_full.npz")
        message = str(caught.value)
        assert "data.edmond.base_url" in message and "data.edmond.allow_http" in message
        assert server.base_url in message and "\n" not in message
        with pytest.raises(acq.AcquireError, match=r"data\.edmond\.allow_http"):
            acq.fetch_release_file(data, "Sines_training.npz")
        assert server.hits == []  # no request reached the server
        assert not out.exists() and not (tmp_path / "cache").exists()


def test_acquire_edmond_without_doi(tmp_path):
    config = {"data": {"source": "edmond", "edmond": {"cache_dir": str(tmp_path / "c")}}, "layout": LAYOUT}
    with pytest.raises(acq.AcquireError, match=r"data\.edmond\.doi is not set"):
        acq.acquire_recording(config, "Sines", tmp_path / "out" / "Sines_full.npz")
    assert not (tmp_path / "out").exists()


def free_port():
    """A port on 127.0.0.1 where, right after this returns, nothing listens."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


# --- copy_local and dispatch ------------------------------------------------------------


def test_copy_local(tmp_path):
    source = tmp_path / "release"
    source.mkdir()
    data = write_release(source / "GPs_full.npz")
    dest = tmp_path / "out" / "GPs_full.npz"
    assert acq.copy_local(source, "GPs", dest, LAYOUT) == dest
    assert dest.read_bytes() == data
    meta = rec.load_metadata(dest)
    assert meta == {
        "source": "local",
        "dataset": "GPs",
        "local_dir": str(source.resolve()),
        "sha256": hashlib.sha256(data).hexdigest(),
    }


def test_acquire_local(tmp_path):
    source = tmp_path / "release"
    source.mkdir()
    data = write_release(source / "Sines_full.npz")
    config = {"data": {"source": "local", "local_dir": str(source)}, "layout": LAYOUT}
    dest = acq.acquire_recording(config, "Sines", tmp_path / "out" / "Sines_full.npz")
    assert dest.read_bytes() == data


def test_copy_local_missing_dir(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(acq.AcquireError) as caught:
        acq.copy_local(missing, "Sines", tmp_path / "out" / "Sines_full.npz", LAYOUT)
    assert str(missing) in str(caught.value) and "data.local_dir" in str(caught.value)
    assert not (tmp_path / "out").exists()


def test_copy_local_missing_file(tmp_path):
    (tmp_path / "release").mkdir()
    with pytest.raises(acq.AcquireError) as caught:
        acq.copy_local(tmp_path / "release", "Sines", tmp_path / "out" / "Sines_full.npz", LAYOUT)
    assert str(tmp_path / "release" / "Sines_full.npz") in str(caught.value)
    assert "data.local_dir" in str(caught.value)


def test_copy_local_unset_dir(tmp_path):
    with pytest.raises(acq.AcquireError, match="data.local_dir is not set"):
        acq.copy_local(None, "Sines", tmp_path / "Sines_full.npz", LAYOUT)


def test_acquire_unknown_source(tmp_path):
    config = {"data": {"source": "ftp"}, "layout": LAYOUT}
    with pytest.raises(acq.AcquireError) as caught:
        acq.acquire_recording(config, "Sines", tmp_path / "Sines_full.npz")
    message = str(caught.value)
    assert "data.source" in message and "'ftp'" in message
    assert "emulator, edmond, local" in message
    assert list(tmp_path.iterdir()) == []


def test_a_sidecar_declared_elsewhere_than_the_recordings_is_refused_before_any_write(tmp_path):
    """acquire writes dest and its sidecar together; a rule declaring the
    sidecar under another name is refused, with nothing written."""
    dest = tmp_path / "out" / "Sines_full.npz"
    with pytest.raises(ValueError, match=r"output meta: the rule declares .*Sines.json'\], but the stage writes "
                                         r".*Sines_full.meta.json"):
        acq.acquire_recording({}, "Sines", dest, meta=tmp_path / "out" / "Sines.json")
    assert not (tmp_path / "out").exists()
