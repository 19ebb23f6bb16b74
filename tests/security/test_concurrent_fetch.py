"""Two ``clad-data fetch`` processes of one dataset: one downloads, the other refuses in one line
naming the holder, or waits (``--wait``) and then finds everything up to date."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_fetch import ARCHIVE, FEATURES

from pipeline.fetch.download import DownloadError, DownloadOptions
from pipeline.fetch.place import FetchLocked, FetchState
from pipeline.fetch.prepare import PrepareConfig, prepare_dataset
from security.servers import Hostile, Reply, one_artifact, wait_for

CLI = "from pipeline.cli import main; main()"
NO_RETRY = DownloadOptions(retries=0, backoff=0.0, timeout=5.0, progress=False)


def start(tmp_path: Path, registry: Path, *extra: str) -> subprocess.Popen:
    args = ["fetch", "toy", "--to", str(tmp_path / "raw"), "--registry", str(registry)]
    command = [sys.executable, "-c", CLI, *args, "--no-progress", "--retries", "0", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )


def finish(process: subprocess.Popen) -> tuple[int, list[str]]:
    out, _ = process.communicate(timeout=30)
    return process.returncode, out.strip().splitlines()


@pytest.fixture
def held():
    """A server whose toy.zip reply waits for ``gate``: the first fetch holds the lock till then."""
    gate = threading.Event()
    with Hostile() as server:
        server.replies["toy.zip"] = Reply(ARCHIVE, gate=gate)
        yield server, gate


def test_a_second_fetch_refuses_naming_the_holder_and_a_third_waits(tmp_path, held):
    server, gate = held
    registry = one_artifact(tmp_path, "zip", "toy.zip", server.url("toy.zip"))
    first = start(tmp_path, registry)
    wait_for(lambda: server.names() == ["toy.zip"])  # it holds the lock, its download is held
    code, lines = finish(start(tmp_path, registry))
    root = tmp_path / "raw" / "toy"
    assert code == 1 and len(lines) == 1, lines
    assert lines[0].startswith(
        f"Error: {root} [lock]: another fetch holds the lock: pid {first.pid} on "
    )
    assert "(stage fetch toy, since " in lines[0] and lines[0].endswith("; --wait SECONDS to wait")
    waiter = start(tmp_path, registry, "--wait", "30")
    time.sleep(0.5)
    assert waiter.poll() is None and server.names() == ["toy.zip"]  # waiting, not downloading
    gate.set()
    code, lines = finish(first)
    assert code == 0 and lines[-1].startswith(f"toy: ready in {root}"), lines
    code, lines = finish(waiter)
    assert code == 0 and lines[-2:] == [
        "toy/part: up to date",
        f"toy: up to date in {root} (lock: {tmp_path / 'raw' / 'clad-sources.lock'})",
    ]
    assert server.names() == ["toy.zip"]  # one download in all
    assert (root / "processed_data" / "a_v1.npy").read_bytes() == FEATURES


def test_a_killed_fetch_leaves_no_lock_behind(tmp_path, held):
    server, gate = held
    registry = one_artifact(tmp_path, "zip", "toy.zip", server.url("toy.zip"))
    first = start(tmp_path, registry)
    wait_for(lambda: server.names() == ["toy.zip"])
    first.send_signal(signal.SIGKILL)
    first.wait(10)
    gate.set()
    code, lines = finish(start(tmp_path, registry))
    assert code == 0 and lines[-1].startswith("toy: ready in "), lines


def test_prepare_refuses_while_a_fetch_of_its_dataset_runs(tmp_path):
    registry = one_artifact(tmp_path, "zip", "toy.zip", "http://127.0.0.1:9/toy.zip")
    config = PrepareConfig("toy", raw_dir=tmp_path / "raw", store=str(tmp_path / "s.zarr"),
                           registry=registry)  # fmt: skip
    holder = FetchState(tmp_path / "raw", "toy").writing(tmp_path / "raw" / "toy", 0.0)
    refused = pytest.raises(FetchLocked, match=r"another fetch holds the lock: pid \d+ on ")
    with holder, refused:
        prepare_dataset(config, say=lambda _: None)
    assert not (tmp_path / "s.zarr").exists()


def test_prepare_gives_its_fetch_the_same_wait(tmp_path):
    """``prepare --wait``: the fetch waits for a fetch of its dataset as long as the stages wait
    for a writer; the holder lets go in time, so the run goes on to the (unreachable) server."""
    registry = one_artifact(tmp_path, "zip", "toy.zip", "http://127.0.0.1:9/toy.zip")
    config = PrepareConfig("toy", raw_dir=tmp_path / "raw", store=str(tmp_path / "s.zarr"),
                           registry=registry, wait=30.0, download=NO_RETRY)  # fmt: skip
    assert config.fetch_config("toy").wait == 30.0
    taken, release = threading.Event(), threading.Event()

    def hold() -> None:  # a lock is let go by the thread that took it
        with FetchState(tmp_path / "raw", "toy").writing(tmp_path / "raw" / "toy", 0.0):
            taken.set()
            release.wait(10)

    holder = threading.Thread(target=hold)
    holder.start()
    taken.wait(10)
    threading.Timer(0.5, release.set).start()
    started = time.monotonic()
    with pytest.raises(DownloadError, match="every URL failed"):
        prepare_dataset(config, say=lambda _: None)
    holder.join(10)
    assert time.monotonic() - started < 20  # it waited for the holder, not the whole 30 s
