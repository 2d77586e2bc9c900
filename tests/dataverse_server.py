"""A small Dataverse installation on 127.0.0.1 for tests: one dataset, served from a directory.

It speaks the part of the Dataverse native API that transdyn.data.dataverse uses:

* ``GET /api/datasets/:persistentId/?persistentId=doi:<doi>`` answers the dataset's
  latest version with its file list (ids, sizes, MD5s computed from the files);
  an unknown DOI answers 404 with ``{"status": "ERROR", "message": ...}``.
* ``GET /api/access/datafile/<id>`` answers 303 to ``/storage/<token>``, like an
  installation that keeps its files in an object store, and that URL serves the bytes.

Faults can be set per file (``fail``, ``truncate``, ``corrupt``, ``missing``) and on
the listing (``fail_listing``, ``garble_listing``). Every request's path goes to
``hits``. Usable from a test (``with FakeDataverse(root) as server: ...``) and by a
subprocess (e.g. snakemake) while the server runs in a thread of the test process:
hand it ``server.base_url`` and ``server.doi``. Only the standard library is used.

Import it from a test module as ``from dataverse_server import FakeDataverse``
(pytest puts tests/ on sys.path, since tests/ is not a package).
"""

from __future__ import annotations

import hashlib
import http.server
import json
import re
import sys
import threading
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

DEFAULT_DOI = "10.17617/3.ZT6K7P"
FIRST_ID = 101  # file ids are assigned from here, in sorted order of first sight
_DATAFILE = re.compile(r"^/api/access/datafile/(\d+)$")
_STORAGE = re.compile(r"^/storage/([0-9a-f]+)$")


def _md5(path: Path) -> str:
    digest = hashlib.md5()
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


class _Fault:
    """A fault that applies to the next ``times`` requests (None: to every request)."""

    def __init__(self, times: int | None, **details):
        self.left = times
        self.details = details

    def take(self) -> bool:
        """True (and one fewer left) if this request is to fail."""
        if self.left is None:
            return True
        if self.left <= 0:
            return False
        self.left -= 1
        return True


class FakeDataverse:
    """Serve the files of ``root`` as the dataset ``doi`` on http://127.0.0.1:<free port>.

    root: directory whose regular files (not sub-directories, not dot files) are the
    dataset's files; it is read on every request, so files may be added after start.
    doi: the dataset's DOI without the ``doi:`` prefix.
    port: 0 picks a free port.
    """

    def __init__(self, root, doi: str = DEFAULT_DOI, port: int = 0):
        self.root = Path(root)
        self.doi = doi
        self.hits: list[str] = []
        self._lock = threading.Lock()
        self._ids: dict[str, int] = {}
        self._faults: dict[tuple[str, str], _Fault] = {}  # (kind, filename or "") -> fault
        self._missing: set[str] = set()
        handler = type("Handler", (_Handler,), {"dataverse": self})
        self.httpd = _Server(("127.0.0.1", port), handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.base_url = f"http://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self._thread.start()

    # --- faults -------------------------------------------------------------------------

    def fail(self, filename: str, status: int, times: int | None = 1) -> None:
        """Answer the next ``times`` accesses of filename with HTTP ``status`` (None: always)."""
        self._set(("fail", filename), _Fault(times, status=status))

    def truncate(self, filename: str, n_bytes: int, times: int | None = 1) -> None:
        """Send the real Content-Length but only the first n_bytes, then close (next ``times``)."""
        self._set(("truncate", filename), _Fault(times, n_bytes=n_bytes))

    def corrupt(self, filename: str, times: int | None = 1) -> None:
        """Send the full length with one byte flipped (next ``times`` downloads)."""
        self._set(("corrupt", filename), _Fault(times))

    def missing(self, filename: str) -> None:
        """Keep filename in the listing but answer 404 when it is accessed."""
        with self._lock:
            self._missing.add(filename)

    def fail_listing(self, status: int, times: int | None = 1) -> None:
        """Answer the next ``times`` dataset listings with HTTP ``status``."""
        self._set(("fail_listing", ""), _Fault(times, status=status))

    def garble_listing(self, times: int | None = 1) -> None:
        """Answer the next ``times`` dataset listings with 200 and an HTML page, not JSON."""
        self._set(("garble_listing", ""), _Fault(times))

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()
            self._missing.clear()

    def _set(self, key: tuple[str, str], fault: _Fault) -> None:
        with self._lock:
            self._faults[key] = fault

    def _take(self, kind: str, filename: str = "") -> dict | None:
        """The fault's details if this request is to fail that way, else None."""
        with self._lock:
            fault = self._faults.get((kind, filename))
            return fault.details if fault is not None and fault.take() else None

    # --- the dataset ----------------------------------------------------------------------

    def files(self) -> dict[str, dict]:
        """filename -> {"id", "size", "md5", "token"} for the files now in root."""
        names = sorted(p.name for p in self.root.iterdir() if p.is_file() and not p.name.startswith("."))
        with self._lock:
            for name in names:
                if name not in self._ids:
                    self._ids[name] = FIRST_ID + len(self._ids)
            ids = dict(self._ids)
        out = {}
        for name in names:
            path = self.root / name
            token = hashlib.sha256(f"{self.doi}/{name}".encode()).hexdigest()[:24]
            out[name] = {"id": ids[name], "size": path.stat().st_size, "md5": _md5(path), "token": token}
        return out

    def file_id(self, filename: str) -> int:
        return self.files()[filename]["id"]

    def datafile_url(self, filename: str) -> str:
        """The access URL the client is expected to fetch for filename."""
        return f"{self.base_url}/api/access/datafile/{self.file_id(filename)}"

    def access_hits(self, filename: str | None = None) -> list[str]:
        """The requested paths that were file accesses (of filename, when given)."""
        if filename is None:
            return [hit for hit in self.hits if hit.startswith("/api/access/datafile/")]
        wanted = f"/api/access/datafile/{self.file_id(filename)}"
        return [hit for hit in self.hits if hit == wanted]

    def listing(self) -> dict:
        """The JSON the dataset call answers (a trimmed Dataverse dataset version)."""
        entries = []
        for name, facts in self.files().items():
            entries.append(
                {
                    "label": name,
                    "restricted": False,
                    "version": 1,
                    "datasetVersionId": 1,
                    "dataFile": {
                        "id": facts["id"],
                        "persistentId": "",
                        "filename": name,
                        "contentType": "application/octet-stream",
                        "filesize": facts["size"],
                        "storageIdentifier": f"s3://edmond:{facts['token']}",
                        "rootDataFileId": -1,
                        "md5": facts["md5"],
                        "checksum": {"type": "MD5", "value": facts["md5"]},
                    },
                }
            )
        return {
            "status": "OK",
            "data": {
                "id": 1,
                "identifier": self.doi.split("/", 1)[-1],
                "persistentUrl": f"https://doi.org/{self.doi}",
                "protocol": "doi",
                "authority": self.doi.split("/", 1)[0],
                "latestVersion": {
                    "id": 1,
                    "versionNumber": 1,
                    "versionMinorNumber": 0,
                    "versionState": "RELEASED",
                    "files": entries,
                },
            },
        }

    # --- life cycle -----------------------------------------------------------------------

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> FakeDataverse:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Server(http.server.ThreadingHTTPServer):
    def handle_error(self, request, client_address):
        # A client that drops a kept-alive connection (or a truncated download) is normal here.
        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


class _Handler(http.server.BaseHTTPRequestHandler):
    dataverse: FakeDataverse  # set on the subclass each server makes
    protocol_version = "HTTP/1.1"  # keep-alive, like a real installation

    def log_message(self, format, *args):  # keep test output clean
        pass

    def do_GET(self):  # noqa: N802 (the stdlib's name)
        server = self.dataverse
        with server._lock:
            server.hits.append(self.path)
        url = urlsplit(self.path)
        if url.path in ("/api/datasets/:persistentId", "/api/datasets/:persistentId/"):
            self._dataset(parse_qs(url.query).get("persistentId", [""])[0])
        elif match := _DATAFILE.match(url.path):
            self._access(int(match.group(1)))
        elif match := _STORAGE.match(url.path):
            self._storage(match.group(1))
        else:
            self._json(404, {"status": "ERROR", "message": f"no endpoint {url.path}"})

    def _dataset(self, persistent_id: str) -> None:
        server = self.dataverse
        if fault := server._take("fail_listing"):
            self._json(fault["status"], {"status": "ERROR", "message": "injected fault"})
            return
        if server._take("garble_listing") is not None:
            self._send(200, b"<html><body>Maintenance</body></html>", "text/html")
            return
        if persistent_id != f"doi:{server.doi}":
            message = f"Dataset with Persistent ID {persistent_id} not found."
            self._json(404, {"status": "ERROR", "message": message})
            return
        self._json(200, server.listing())

    def _by(self, key: str, value) -> str | None:
        for name, facts in self.dataverse.files().items():
            if facts[key] == value:
                return name
        return None

    def _access(self, file_id: int) -> None:
        server = self.dataverse
        name = self._by("id", file_id)
        if name is None or name in server._missing:
            self._json(404, {"status": "ERROR", "message": f"File with ID {file_id} not found."})
            return
        if fault := server._take("fail", name):
            self._json(fault["status"], {"status": "ERROR", "message": "injected fault"})
            return
        token = server.files()[name]["token"]
        self.send_response(303)
        self.send_header("Location", f"{server.base_url}/storage/{token}")
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _storage(self, token: str) -> None:
        server = self.dataverse
        name = self._by("token", token)
        if name is None:
            self._send(404, b"no such object", "text/plain")
            return
        body = (server.root / name).read_bytes()
        truncated = server._take("truncate", name)
        if server._take("corrupt", name) is not None and body:
            body = bytes([body[0] ^ 0xFF]) + body[1:]
        self.send_response(200)
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Disposition", f'attachment; filename="{name}"')
        self.send_header("Content-Length", str(len(body)))
        if truncated is not None:
            self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(body[: truncated["n_bytes"]])
            self.wfile.flush()
            self.close_connection = True
            return
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, payload: dict) -> None:
        self._send(status, json.dumps(payload).encode(), "application/json")

    def _send(self, status: int, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)
