"""Acquiring recordings: the Edmond path against a real local HTTP server, local copies, dispatch."""

from __future__ import annotations

import functools
import hashlib
import http.server
import socket
import threading

import numpy as np
import pytest

from transdyn import acquire as acq
from transdyn import recordings as rec

# 4 blocks x (1 test + 0 validation + 1 training) = 8 rollouts of 50 steps.
LAYOUT = {"n_blocks": 4, "n_test": 1, "n_validation": 0, "n_training": 1, "n_prefix": 10}


def write_release(path, n_rollouts=8, n_steps=50, seed=0):
    """Write a small release-format file (plain np.savez, like the release) and return its bytes."""
    rng = np.random.default_rng(seed)
    with open(path, "wb") as handle:
        np.savez(handle, **{key: rng.normal(size=(n_rollouts, n_steps, 3)) for key in rec.CHANNELS})
    return path.read_bytes()


class CountingHandler(http.server.SimpleHTTPRequestHandler):
    """Serves a directory, records every requested path, answers /status/<code> with that code."""

    def do_GET(self):  # noqa: N802 (the stdlib's name)
        self.server.hits.append(self.path)
        if self.path.startswith("/status/"):
            self.send_error(int(self.path.split("/")[2]))
            return
        super().do_GET()

    def log_message(self, format, *args):  # keep pytest output clean
        pass


class Server:
    """A running local HTTP server: its served directory, base url and request log."""

    def __init__(self, root):
        self.root = root
        handler = functools.partial(CountingHandler, directory=str(root))
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.httpd.hits = []
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    @property
    def hits(self):
        return self.httpd.hits

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=5)


@pytest.fixture
def server(tmp_path, monkeypatch):
    for name in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy"):
        monkeypatch.delenv(name, raising=False)  # 127.0.0.1 must be reached directly
    root = tmp_path / "served"
    root.mkdir()
    running = Server(root)
    yield running
    running.close()


def free_port():
    """A port on 127.0.0.1 where, right after this returns, nothing listens."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def fetch(url, cache, sha256=None, timeout_s=5):
    return acq.fetch_edmond("Sines", url, sha256, cache, timeout_s)


# --- fetch_edmond ------------------------------------------------------------------------


def test_fetch_downloads_and_checks(server, tmp_path):
    data = write_release(server.root / "Sines_full.npz")
    cache = tmp_path / "cache"
    path = fetch(f"{server.url}/Sines_full.npz", cache)
    assert path == (cache / "Sines_full.npz").resolve()
    assert path.read_bytes() == data
    assert server.hits == ["/Sines_full.npz"]


@pytest.mark.parametrize("pinned", [False, True])
def test_fetch_uses_cache(server, tmp_path, pinned):
    data = write_release(server.root / "Sines_full.npz")
    sha256 = hashlib.sha256(data).hexdigest() if pinned else None
    cache = tmp_path / "cache"
    first = fetch(f"{server.url}/Sines_full.npz", cache, sha256)
    second = fetch(f"{server.url}/Sines_full.npz", cache, sha256)
    assert first == second
    assert len(server.hits) == 1  # the second call did not contact the server


def test_fetch_refuses_checksum_mismatch(server, tmp_path):
    write_release(server.root / "Sines_full.npz")
    cache = tmp_path / "cache"
    with pytest.raises(acq.AcquireError) as caught:
        fetch(f"{server.url}/Sines_full.npz", cache, sha256="0" * 64)
    message = str(caught.value)
    assert "checksum mismatch" in message and "data.edmond.sha256.Sines" in message
    assert not (cache / "Sines_full.npz").exists()


def test_fetch_refuses_truncated_download_and_clears_cache(server, tmp_path):
    data = write_release(server.root / "Sines_full.npz")
    (server.root / "Sines_full.npz").write_bytes(data[: len(data) // 2])
    cache = tmp_path / "cache"
    url = f"{server.url}/Sines_full.npz"
    with pytest.raises(acq.AcquireError) as caught:
        fetch(url, cache)
    message = str(caught.value)
    assert f"downloaded Sines from {url} is not a valid recording" in message
    assert "removed from the cache" in message and "truncated" in message
    assert list(cache.iterdir()) == []
    # Once the server has a good file, the next call downloads it again.
    (server.root / "Sines_full.npz").write_bytes(data)
    assert fetch(url, cache).read_bytes() == data
    assert len(server.hits) == 2


def test_fetch_refuses_corrupted_content(server, tmp_path):
    write_release(server.root / "Sines_full.npz", n_steps=50)
    arrays = dict(np.load(server.root / "Sines_full.npz"))
    arrays["measured_torques"][0, 0, 0] = np.nan
    with open(server.root / "Sines_full.npz", "wb") as handle:
        np.savez(handle, **arrays)
    cache = tmp_path / "cache"
    with pytest.raises(acq.AcquireError, match="'measured_torques': 1 NaN"):
        fetch(f"{server.url}/Sines_full.npz", cache)
    assert list(cache.iterdir()) == []


@pytest.mark.parametrize("status", [404, 500])
def test_fetch_http_error_names_status(server, tmp_path, status):
    url = f"{server.url}/status/{status}"
    cache = tmp_path / "cache"
    with pytest.raises(acq.AcquireError) as caught:
        fetch(url, cache)
    message = str(caught.value)
    assert f"could not download Sines from {url}: HTTP {status}" in message
    assert "data.edmond.urls" in message
    assert not cache.exists() or list(cache.iterdir()) == []


def test_fetch_missing_file_is_404(server, tmp_path):
    with pytest.raises(acq.AcquireError, match="HTTP 404"):
        fetch(f"{server.url}/GPs_full.npz", tmp_path / "cache")


def test_fetch_unreachable_host(tmp_path, monkeypatch):
    monkeypatch.delenv("HTTP_PROXY", raising=False)
    monkeypatch.delenv("http_proxy", raising=False)
    url = f"http://127.0.0.1:{free_port()}/Sines_full.npz"
    with pytest.raises(acq.AcquireError) as caught:
        fetch(url, tmp_path / "cache")
    message = str(caught.value)
    assert f"could not download Sines from {url}: " in message
    assert "refused" in message.lower()
    assert "use data.source: local/emulator" in message
    assert "\n" not in message


def test_fetch_timeout(tmp_path, monkeypatch):
    monkeypatch.delenv("HTTP_PROXY", raising=False)
    monkeypatch.delenv("http_proxy", raising=False)
    # A socket that listens but never answers: the connection opens, no reply comes.
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(1)
        url = f"http://127.0.0.1:{silent.getsockname()[1]}/Sines_full.npz"
        with pytest.raises(acq.AcquireError) as caught:
            fetch(url, tmp_path / "cache", timeout_s=0.5)
    assert "no answer within 0.5 s (data.edmond.timeout_s)" in str(caught.value)


def test_fetch_without_url(tmp_path):
    with pytest.raises(acq.AcquireError, match=r"set data\.edmond\.urls\.Sines"):
        fetch(None, tmp_path / "cache")


# --- acquire(source=edmond) -------------------------------------------------------------


def edmond_config(server, tmp_path, sha256=None):
    return {
        "data": {
            "source": "edmond",
            "edmond": {
                "doi": "10.17617/3.ZT6K7P",
                "urls": {"Sines": f"{server.url}/Sines_full.npz"},
                "sha256": {"Sines": sha256},
                "cache_dir": str(tmp_path / "cache"),
                "timeout_s": 5,
            },
        },
        "layout": LAYOUT,
    }


def test_acquire_edmond(server, tmp_path):
    data = write_release(server.root / "Sines_full.npz")
    dest = tmp_path / "results" / "data" / "real" / "Sines_full.npz"
    assert acq.acquire(edmond_config(server, tmp_path), "Sines", dest) == dest
    assert dest.read_bytes() == data
    meta = rec.load_metadata(dest)
    assert meta["source"] == "edmond"
    assert meta["url"] == f"{server.url}/Sines_full.npz"
    assert meta["sha256"] == hashlib.sha256(data).hexdigest()
    assert meta["sha256_pinned"] is None
    assert sorted(p.name for p in dest.parent.iterdir()) == ["Sines_full.meta.json", "Sines_full.npz"]


def test_acquire_edmond_wrong_layout_writes_nothing(server, tmp_path):
    write_release(server.root / "Sines_full.npz", n_rollouts=6)
    out = tmp_path / "out"
    with pytest.raises(rec.RecordingError, match="expected S = 8 rollouts"):
        acq.acquire(edmond_config(server, tmp_path), "Sines", out / "Sines_full.npz")
    assert not out.exists() or list(out.iterdir()) == []
    # A well-formed file stays cached: the layout in the config may be what is wrong.
    assert (tmp_path / "cache" / "Sines_full.npz").exists()


def test_acquire_edmond_download_failure_writes_nothing(server, tmp_path):
    write_release(server.root / "Sines_full.npz")
    out = tmp_path / "out"
    with pytest.raises(acq.AcquireError, match="checksum mismatch"):
        acq.acquire(edmond_config(server, tmp_path, sha256="f" * 64), "Sines", out / "Sines_full.npz")
    assert not out.exists() or list(out.iterdir()) == []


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
    dest = acq.acquire(config, "Sines", tmp_path / "out" / "Sines_full.npz")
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
        acq.acquire(config, "Sines", tmp_path / "Sines_full.npz")
    message = str(caught.value)
    assert "data.source" in message and "'ftp'" in message
    assert "emulator, edmond, local" in message
    assert list(tmp_path.iterdir()) == []
