"""A loopback server that misbehaves on purpose, and what the hostile fetch cases share.

``Hostile`` answers each path with a ``Reply``: a body with headers of its choosing, an endless
body, a drip of one byte at a time, or a reply held until the test lets it go. Everything the
server writes stops when the test ends (``stop``), so no thread outlives its case.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from test_fetch_server import write_registry


@dataclass
class Reply:
    """How the server answers one path."""

    body: bytes = b""
    headers: dict[str, str] = field(default_factory=dict)
    length: bool = True  # send Content-Length (False: the body ends when the connection does)
    endless: bool = False  # repeat ``body`` until the client hangs up
    drip: float = 0.0  # seconds between single bytes (0: all at once)
    gate: threading.Event | None = None  # wait for it before the body


class Hostile:
    """Serves ``replies`` (path -> Reply) on 127.0.0.1; records each request's headers."""

    def __init__(self) -> None:
        self.replies: dict[str, Reply] = {}
        self.requests: list[tuple[str, dict[str, str]]] = []
        self.stop = threading.Event()
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), _handler(self))
        self.server.daemon_threads = True
        self.server.handle_error = lambda *_: None  # clients hang up on purpose here
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)

    def __enter__(self) -> Hostile:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for reply in self.replies.values():
            if reply.gate is not None:
                reply.gate.set()
        self.server.shutdown()
        self.server.server_close()

    def url(self, name: str) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}/{name}"

    def names(self) -> list[str]:
        return [name for name, _ in self.requests]


def _handler(state: Hostile):
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args) -> None:
            pass

        def do_GET(self) -> None:
            name = self.path.lstrip("/")
            state.requests.append((name, dict(self.headers)))
            reply = state.replies.get(name)
            if reply is None:
                self.send_error(404, "Not Found")
                return
            if reply.gate is not None:
                reply.gate.wait(30)
            self.send_response(200)
            for key, value in reply.headers.items():
                self.send_header(key, value)
            if reply.length and not reply.endless:
                self.send_header("Content-Length", str(len(reply.body)))
            self.send_header("Connection", "close")
            self.end_headers()
            self._body(reply)

        def _body(self, reply: Reply) -> None:
            if reply.drip:
                for i in range(len(reply.body)):
                    if state.stop.wait(reply.drip):
                        return
                    self.wfile.write(reply.body[i : i + 1])
                    self.wfile.flush()
                return
            self.wfile.write(reply.body)
            while reply.endless and not state.stop.is_set():
                self.wfile.write(reply.body)

    return Handler


def one_artifact(tmp_path: Path, kind: str, file: str, url: str, size: int | None = None) -> Path:
    """A registry with one dataset ``toy`` of one artifact ``part`` at ``url``."""
    artifact = {"name": "part", "file": file, "kind": kind, "urls": [url]}
    if size is not None:
        artifact["size"] = size
    toy = {"raw_marker": "tasks.txt", "features_dir": "processed_data", "artifacts": [artifact]}
    return write_registry(tmp_path / "registry.json", {"toy": toy})


def write_lock(path: Path, key: str, file: str, data: bytes) -> Path:
    """A clad-sources.lock recording ``data`` as artifact ``key``."""
    entry = {"file": file, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    document = {"version": 1, "artifacts": {key: {**entry, "url": "file:" + file}}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document))
    return path


def bytes_under(root: Path) -> int:
    """Every byte in the files under ``root``."""
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def refusal(result) -> str:
    """The error line of a refused command: non-zero exit, no traceback, the last line."""
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output, result.output
    last = result.output.strip().splitlines()[-1]
    assert last.startswith("Error: "), result.output
    return last


def wait_for(condition, timeout: float = 10.0) -> None:
    """Poll ``condition`` until true (a server-side event seen from the test)."""
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "timed out waiting"
        time.sleep(0.02)
