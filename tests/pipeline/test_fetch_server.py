"""A loopback HTTP server for the fetch tests (Range requests, cut-offs, 404, slow replies),
and the tests that it behaves like a real file server."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import requests


class Loopback:
    """Serves ``files`` (name -> bytes) on 127.0.0.1; records every request's Range header."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.requests: list[tuple[str, str | None]] = []  # (name, Range header)
        self.cut_once: set[str] = set()  # next reply of these stops half-way, then they serve
        self.ignore_range: set[str] = set()  # answer 200 with the whole file
        self.slow: dict[str, float] = {}  # seconds before any byte
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), _handler(self))
        self.server.daemon_threads = True
        self.server.handle_error = lambda *_: None  # a client that hung up (timeouts) is expected
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)

    def __enter__(self) -> Loopback:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def url(self, name: str) -> str:
        return f"{self.base}/{name}"

    def names(self) -> list[str]:
        return [name for name, _ in self.requests]


def _handler(state: Loopback):
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args) -> None:  # keep the test output clean
            pass

        def do_GET(self) -> None:
            name = self.path.lstrip("/")
            state.requests.append((name, self.headers.get("Range")))
            if name in state.slow:
                time.sleep(state.slow[name])
            if name not in state.files:
                self.send_error(404, "Not Found")
                return
            data = state.files[name]
            start = self._range_start(name)
            if start is not None and start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            body = data[start or 0 :]
            self.send_response(206 if start is not None else 200)
            if start is not None:
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Accept-Ranges", "bytes")
            self.end_headers()
            if name in state.cut_once:
                state.cut_once.discard(name)
                self.wfile.write(body[: len(body) // 2])
                self.wfile.flush()
                self.close_connection = True
                return
            self.wfile.write(body)

        def _range_start(self, name: str) -> int | None:
            header = self.headers.get("Range")
            if not header or name in state.ignore_range:
                return None
            return int(header.removeprefix("bytes=").split("-")[0])

    return Handler


def write_registry(path: Path, datasets: dict) -> Path:
    """A registry file in the packaged format."""
    path.write_text(json.dumps({"version": 1, "datasets": datasets}))
    return path


@pytest.fixture
def server():
    with Loopback() as running:
        yield running


def test_server_serves_ranges_and_404(server):
    server.files["a.bin"] = bytes(range(256)) * 4
    whole = requests.get(server.url("a.bin"), timeout=5)
    assert whole.status_code == 200 and whole.content == server.files["a.bin"]
    tail = requests.get(server.url("a.bin"), headers={"Range": "bytes=1000-"}, timeout=5)
    assert tail.status_code == 206 and tail.content == server.files["a.bin"][1000:]
    assert tail.headers["Content-Range"] == "bytes 1000-1023/1024"
    past = requests.get(server.url("a.bin"), headers={"Range": "bytes=1024-"}, timeout=5)
    assert past.status_code == 416 and past.headers["Content-Range"] == "bytes */1024"
    assert requests.get(server.url("nope"), timeout=5).status_code == 404
    assert server.requests[1] == ("a.bin", "bytes=1000-")


def test_server_cut_once_stops_half_way(server):
    server.files["a.bin"] = b"x" * 10_000
    server.cut_once.add("a.bin")
    with pytest.raises(requests.RequestException):
        requests.get(server.url("a.bin"), timeout=5).raise_for_status()
    assert requests.get(server.url("a.bin"), timeout=5).content == server.files["a.bin"]
