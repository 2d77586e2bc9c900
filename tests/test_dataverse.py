"""transdyn.data.dataverse against a real local HTTP server that speaks the Dataverse native API."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from dataverse_server import FakeDataverse

from transdyn.data import dataverse as dv
from transdyn.data import recordings as rec

DOI = "10.17617/3.ZT6K7P"
NAME = "Sines_full.npz"
PROXY_VARIABLES = ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy")


def write_release(path, n_rollouts=8, n_steps=50, seed=0) -> bytes:
    """A small file in the release format (np.savez of the five channels); returns its bytes."""
    rng = np.random.default_rng(seed)
    with open(path, "wb") as handle:
        np.savez(handle, **{key: rng.normal(size=(n_rollouts, n_steps, 3)) for key in rec.CHANNELS})
    return path.read_bytes()


@pytest.fixture(autouse=True)
def quick(monkeypatch):
    """No proxy between us and 127.0.0.1, and short waits between tries."""
    for name in PROXY_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(dv, "BACKOFF_S", 0.01)


@pytest.fixture
def server(tmp_path):
    root = tmp_path / "served"
    root.mkdir()
    with FakeDataverse(root, doi=DOI) as running:
        yield running


@pytest.fixture
def release(server):
    """The served dataset: three release files; returns name -> bytes."""
    return {
        NAME: write_release(server.root / NAME, seed=0),
        "Sines_training.npz": write_release(server.root / "Sines_training.npz", n_rollouts=4, seed=1),
        "Sim_Sines_full.npz": write_release(server.root / "Sim_Sines_full.npz", seed=2),
    }


def get(server, cache, name=NAME, **kwargs):
    """download from the local server, which is plain http (allowed here)."""
    kwargs.setdefault("timeout_s", 5)
    kwargs.setdefault("allow_http", True)
    return dv.download(server.base_url, DOI, name, cache, **kwargs)


def clean(cache) -> bool:
    """Nothing at all (no partial file, no temp file, no record) in the cache."""
    return not cache.exists() or list(cache.iterdir()) == []


def storage_hits(server):
    return [hit for hit in server.hits if hit.startswith("/storage/")]


# --- listing --------------------------------------------------------------------------------


def test_list_files(server, release):
    files = dv.list_files(server.base_url, DOI, timeout_s=5, retries=0, allow_http=True)
    assert sorted(files) == sorted(release)
    for name, data in release.items():
        entry = files[name]
        assert entry == dv.ReleaseFile(name, server.file_id(name), len(data), hashlib.md5(data).hexdigest())
    with pytest.raises(dataclasses.FrozenInstanceError):
        files[NAME].id = 0
    assert server.hits == [f"/api/datasets/:persistentId/?persistentId=doi:{DOI}"]


def test_listing_accepts_checksum_or_md5():
    def payload(datafile):
        return {"status": "OK", "data": {"latestVersion": {"files": [{"label": "a.npz", "dataFile": datafile}]}}}

    both = dv._parse_files(payload({"id": 7, "filename": "a.npz", "filesize": 3, "md5": "ab"}), "u")
    checksum = dv._parse_files(
        payload({"id": 7, "filename": "a.npz", "filesize": 3, "checksum": {"type": "MD5", "value": "ab"}}), "u"
    )
    assert both == checksum == {"a.npz": dv.ReleaseFile("a.npz", 7, 3, "ab")}
    sha1_only = dv._parse_files(
        payload({"id": 7, "filename": "a.npz", "filesize": 3, "checksum": {"type": "SHA-1", "value": "cd"}}), "u"
    )
    assert sha1_only["a.npz"].md5 is None


def test_unknown_doi(server, release, tmp_path):
    with pytest.raises(dv.DataverseError) as caught:
        dv.download(server.base_url, "10.1234/NOPE", NAME, tmp_path / "cache", timeout_s=5, allow_http=True)
    message = str(caught.value)
    assert f"DOI not found on {server.base_url}" in message
    assert "doi:10.1234/NOPE" in message and NAME in message and "data.edmond.doi" in message
    assert "\n" not in message
    assert len(server.hits) == 1  # a 404 is not retried
    assert clean(tmp_path / "cache")


def test_listing_5xx_is_retried(server, release, tmp_path):
    server.fail_listing(502, times=2)
    path = get(server, tmp_path / "cache", retries=2)
    assert path.read_bytes() == release[NAME]
    assert server.hits.count(f"/api/datasets/:persistentId/?persistentId=doi:{DOI}") == 3


def test_listing_invalid_json(server, release, tmp_path):
    server.garble_listing(times=None)
    with pytest.raises(dv.DataverseError) as caught:
        get(server, tmp_path / "cache")
    message = str(caught.value)
    assert "invalid JSON" in message and "data.edmond.base_url" in message
    assert dv.dataset_url(server.base_url, DOI) in message
    assert len(server.hits) == 1
    assert clean(tmp_path / "cache")


# --- downloading ----------------------------------------------------------------------------


def test_download_follows_redirect_and_checks_md5(server, release, tmp_path, caplog):
    cache = tmp_path / "cache"
    with caplog.at_level(logging.INFO, logger="transdyn.data.dataverse"):
        path = get(server, cache)
    assert path == (cache / NAME).resolve()
    assert path.read_bytes() == release[NAME]
    file_id = server.file_id(NAME)
    assert server.hits[1:3] == [f"/api/access/datafile/{file_id}", f"/storage/{server.files()[NAME]['token']}"]
    assert len(server.hits) == 3
    record = dv.cached_record(cache, NAME)
    assert record == {
        "doi": DOI,
        "base_url": server.base_url,
        "url": server.datafile_url(NAME),
        "file_id": file_id,
        "md5": hashlib.md5(release[NAME]).hexdigest(),
        "size": len(release[NAME]),
        "sha256_pinned": None,
    }
    assert sorted(p.name for p in cache.iterdir()) == [NAME, NAME + ".dataverse.json"]
    messages = [r.getMessage() for r in caplog.records]
    warning = f"no sha256 pinned for {NAME} (data.edmond.sha256.{NAME}): checked against the server's MD5 only"
    assert warning in messages
    assert any(m.startswith(f"downloaded {NAME}: ") and m.endswith("MB/s)") for m in messages)


def test_download_any_listed_file(server, release, tmp_path):
    for name in ("Sines_training.npz", "Sim_Sines_full.npz"):
        assert get(server, tmp_path / "cache", name).read_bytes() == release[name]


@pytest.mark.parametrize("pinned", [False, True])
def test_cache_hit_makes_no_request(server, release, tmp_path, pinned):
    sha256 = hashlib.sha256(release[NAME]).hexdigest() if pinned else None
    cache = tmp_path / "cache"
    first = get(server, cache, sha256=sha256)
    hits = list(server.hits)
    server.close()  # a cache hit must not need the server at all
    assert get(server, cache, sha256=sha256) == first
    assert server.hits == hits


def test_stale_cached_file_is_replaced(server, release, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / NAME).write_bytes(b"an older release")
    path = get(server, cache, sha256=hashlib.sha256(release[NAME]).hexdigest())
    assert path.read_bytes() == release[NAME]
    assert len(server.access_hits(NAME)) == 1


def test_cache_from_another_installation_is_not_used(server, release, tmp_path, caplog):
    cache = tmp_path / "cache"
    get(server, cache)
    with FakeDataverse(server.root, doi=DOI) as other:
        path = dv.download(other.base_url, DOI, NAME, cache, timeout_s=5, allow_http=True)
        assert len(other.access_hits(NAME)) == 1
    assert dv.cached_record(cache, NAME)["base_url"] == other.base_url
    assert path.read_bytes() == release[NAME]


def test_pinned_sha256_match(server, release, tmp_path, caplog):
    sha256 = hashlib.sha256(release[NAME]).hexdigest()
    with caplog.at_level(logging.WARNING, logger="transdyn.data.dataverse"):
        path = get(server, tmp_path / "cache", sha256=sha256)
    assert path.read_bytes() == release[NAME]
    assert dv.cached_record(tmp_path / "cache", NAME)["sha256_pinned"] == sha256
    assert not [r for r in caplog.records if "no sha256 pinned" in r.getMessage()]


def test_pinned_sha256_mismatch_is_not_retried(server, release, tmp_path):
    cache = tmp_path / "cache"
    with pytest.raises(dv.DataverseError) as caught:
        get(server, cache, sha256="0" * 64, retries=3)
    message = str(caught.value)
    assert "sha256 checksum mismatch" in message and f"data.edmond.sha256.{NAME}" in message
    assert server.datafile_url(NAME) in message and "\n" not in message
    assert hashlib.sha256(release[NAME]).hexdigest() in message
    assert len(server.access_hits(NAME)) == 1
    assert clean(cache)


def test_file_missing_on_access_is_404(server, release, tmp_path):
    server.missing(NAME)
    cache = tmp_path / "cache"
    with pytest.raises(dv.DataverseError) as caught:
        get(server, cache, retries=3)
    message = str(caught.value)
    assert "HTTP 404 Not Found" in message and NAME in message
    assert server.datafile_url(NAME) in message and "\n" not in message
    assert len(server.access_hits(NAME)) == 1  # a 4xx is not retried
    assert clean(cache)


def test_file_not_in_dataset_lists_the_available_names(server, release, tmp_path):
    with pytest.raises(dv.DataverseError) as caught:
        get(server, tmp_path / "cache", "GPs_full.npz")
    message = str(caught.value)
    assert "GPs_full.npz" in message and f"doi:{DOI}" in message and server.base_url in message
    assert "its files: Sim_Sines_full.npz, Sines_full.npz, Sines_training.npz" in message
    assert server.access_hits() == []
    assert clean(tmp_path / "cache")


def test_5xx_twice_then_success(server, release, tmp_path, caplog):
    server.fail(NAME, 503, times=2)
    with caplog.at_level(logging.INFO, logger="transdyn.data.dataverse"):
        path = get(server, tmp_path / "cache", retries=3)
    assert path.read_bytes() == release[NAME]
    assert len(server.access_hits(NAME)) == 3
    assert len(storage_hits(server)) == 1
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "try" in r.getMessage()]
    assert len(warnings) == 2 and "HTTP 503 Service Unavailable" in warnings[0]
    assert any("succeeded on try 3 of 4" in r.getMessage() for r in caplog.records)


def test_5xx_beyond_the_retries_fails(server, release, tmp_path):
    server.fail(NAME, 503, times=2)
    cache = tmp_path / "cache"
    with pytest.raises(dv.DataverseError) as caught:
        get(server, cache, retries=1)
    message = str(caught.value)
    assert "HTTP 503 Service Unavailable" in message and NAME in message
    assert "after 2 tries" in message and "data.edmond.retries = 1" in message
    assert server.datafile_url(NAME) in message and "\n" not in message
    assert len(server.access_hits(NAME)) == 2
    assert clean(cache)


def test_truncated_body_once_is_retried(server, release, tmp_path):
    server.truncate(NAME, 100, times=1)
    path = get(server, tmp_path / "cache", retries=3)
    assert path.read_bytes() == release[NAME]
    assert len(storage_hits(server)) == 2


def test_truncated_body_persisting_fails_and_leaves_nothing(server, release, tmp_path):
    server.truncate(NAME, len(release[NAME]) // 2, times=None)
    cache = tmp_path / "cache"
    with pytest.raises(dv.DataverseError) as caught:
        get(server, cache, retries=2)
    message = str(caught.value)
    assert "body truncated" in message and "more expected" in message and "after 3 tries" in message
    assert NAME in message and "\n" not in message
    assert len(storage_hits(server)) == 3
    assert clean(cache)


def test_corrupted_body_once_is_retried(server, release, tmp_path):
    server.corrupt(NAME, times=1)
    path = get(server, tmp_path / "cache", retries=1)
    assert path.read_bytes() == release[NAME]
    assert len(storage_hits(server)) == 2


def test_corrupted_body_persisting_fails_on_md5(server, release, tmp_path):
    server.corrupt(NAME, times=None)
    cache = tmp_path / "cache"
    with pytest.raises(dv.DataverseError) as caught:
        get(server, cache, retries=2)
    message = str(caught.value)
    assert "MD5 checksum mismatch" in message and hashlib.md5(release[NAME]).hexdigest() in message
    assert "after 3 tries" in message and "\n" not in message
    assert len(storage_hits(server)) == 3
    assert clean(cache)


def free_port():
    """A port on 127.0.0.1 where, right after this returns, nothing listens."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_unreachable_port_fails_fast(tmp_path, monkeypatch):
    monkeypatch.setattr(dv, "BACKOFF_S", 5.0)  # a retry would show in the time taken
    base_url = f"http://127.0.0.1:{free_port()}"
    started = time.monotonic()
    with pytest.raises(dv.DataverseError) as caught:
        dv.download(base_url, DOI, NAME, tmp_path / "cache", timeout_s=5, retries=3, allow_http=True)
    assert time.monotonic() - started < 2
    message = str(caught.value)
    assert "connection refused" in message and dv.dataset_url(base_url, DOI) in message
    assert "data.edmond.base_url" in message and NAME in message and "\n" not in message
    assert clean(tmp_path / "cache")


def test_timeout_names_the_setting(tmp_path):
    # A socket that listens but never answers: the connection opens, no reply comes.
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(1)
        base_url = f"http://127.0.0.1:{silent.getsockname()[1]}"
        with pytest.raises(dv.DataverseError) as caught:
            dv.download(base_url, DOI, NAME, tmp_path / "cache", timeout_s=0.3, retries=3,
                        allow_http=True)
    message = str(caught.value)
    assert "no answer within 0.3 s (data.edmond.timeout_s)" in message and NAME in message


def test_backoff_doubles_and_is_bounded(monkeypatch):
    monkeypatch.setattr(dv, "BACKOFF_S", 0.5)
    waits, waited = [], 0.0
    for index in range(20):
        waits.append(dv._backoff(index, waited))
        waited += waits[-1]
    assert waits[:4] == [0.5, 1.0, 2.0, 4.0]
    assert max(waits) <= dv.MAX_BACKOFF_S
    assert waited <= dv.MAX_TOTAL_WAIT_S


@pytest.mark.parametrize("name", ["../Sines_full.npz", "sub/Sines_full.npz", ""])
def test_file_name_must_be_plain(server, release, tmp_path, name):
    with pytest.raises(dv.DataverseError, match="not a plain file name"):
        get(server, tmp_path / "cache", name)
    assert server.hits == []


def test_no_progress_bar_off_a_terminal(monkeypatch):
    class Piped:
        def isatty(self):
            return False

    monkeypatch.setattr(dv.sys, "stderr", Piped())
    assert dv._progressbar() is False


def test_server_serves_another_process(server, release, tmp_path):
    """A subprocess (like snakemake's jobs) downloads while the server runs in this process."""
    code = (
        "import sys; from transdyn.data import dataverse as dv; "
        "print(dv.download(sys.argv[1], sys.argv[2], 'Sim_Sines_full.npz', sys.argv[3], timeout_s=5, allow_http=True))"
    )
    args = [sys.executable, "-c", code, server.base_url, DOI, str(tmp_path / "cache")]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True)
    assert proc.stdout.strip() == str((tmp_path / "cache" / "Sim_Sines_full.npz").resolve())
    assert (tmp_path / "cache" / "Sim_Sines_full.npz").read_bytes() == release["Sim_Sines_full.npz"]
    assert "no sha256 pinned for Sim_Sines_full.npz" in proc.stderr
    assert server.access_hits() == [f"/api/access/datafile/{server.file_id('Sim_Sines_full.npz')}"]


# --- plain http -----------------------------------------------------------------------------


def test_plain_http_is_refused_before_any_request(server, release, tmp_path):
    assert server.base_url.startswith("http://")
    for call in (lambda: dv.download(server.base_url, DOI, NAME, tmp_path / "cache", timeout_s=5),
                 lambda: dv.list_files(server.base_url, DOI, timeout_s=5)):
        with pytest.raises(dv.DataverseError) as caught:
            call()
        message = str(caught.value)
        assert "data.edmond.base_url" in message and "data.edmond.allow_http" in message
        assert server.base_url in message and "plain http" in message and "\n" not in message
    assert server.hits == []
    assert clean(tmp_path / "cache")


def test_plain_http_refused_even_with_the_file_cached(server, release, tmp_path):
    """The config asks for http: refused whatever the cache holds (no silent use)."""
    cache = tmp_path / "cache"
    get(server, cache)
    hits = list(server.hits)
    with pytest.raises(dv.DataverseError, match="data.edmond.allow_http"):
        dv.download(server.base_url, DOI, NAME, cache, timeout_s=5)
    assert server.hits == hits


@pytest.mark.parametrize("base_url", ["ftp://edmond.mpg.de", "edmond.mpg.de", "file:///tmp/x"])
def test_a_base_url_that_is_not_https_is_refused(base_url, tmp_path):
    with pytest.raises(dv.DataverseError, match=r"data\.edmond\.base_url .* not an https:// URL"):
        dv.download(base_url, DOI, NAME, tmp_path / "cache", allow_http=True)


def test_https_and_allowed_http_pass_the_check():
    dv.check_base_url("https://edmond.mpg.de")
    dv.check_base_url("HTTPS://edmond.mpg.de/")
    dv.check_base_url("http://127.0.0.1:8000", allow_http=True)
