"""The writer lock: one writer per dataset, a refusal naming the holder, --wait, crash safety."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.store import StageRecord, Store, StoreLocked
from schemas import StoreError, layout

HOLD_AND_DIE = """
import os, signal, sys
from pipeline.store import Store
store = Store(sys.argv[1])
with store.writing("toy", "ingest"):
    print("held", flush=True)
    sys.stdin.readline()
    os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    first, second = Store(tmp_path / "s.zarr"), Store(tmp_path / "s.zarr")
    with first.writing("toy", "windows:pdpp_T3"), pytest.raises(StoreLocked) as caught:
        second.commit("toy", StageRecord("ingest", inputs={}, params={}))
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{first.path('toy')} [lock]:")
    assert f"pid {os.getpid()} on {socket.gethostname()}" in message
    assert "stage windows:pdpp_T3, since 20" in message and "--wait SECONDS" in message
    assert first.manifest("toy") == {}  # the refused writer wrote nothing
    second.commit("toy", StageRecord("ingest", inputs={}, params={}))  # free again
    assert "ingest" in first.manifest("toy")
    assert not (tmp_path / "s.zarr/toy" / f"{layout.WRITER_LOCK}.json").exists()


def test_wait_lets_the_second_writer_in_when_the_first_is_done(tmp_path):
    first, second = Store(tmp_path / "s.zarr"), Store(tmp_path / "s.zarr", wait=10)
    held = threading.Event()

    def hold() -> None:
        with first.writing("toy", "ingest"):
            held.set()
            time.sleep(0.5)
            first.commit("toy", StageRecord("ingest", inputs={}, params={}))

    thread = threading.Thread(target=hold)
    thread.start()
    held.wait(5)
    start = time.perf_counter()
    second.commit("toy", StageRecord("text:a", inputs={}, params={}))
    thread.join()
    assert time.perf_counter() - start >= 0.3  # it waited for the holder
    assert set(first.manifest("toy")) == {"ingest", "text:a"}  # neither entry was lost


def test_many_writers_at_once_lose_no_manifest_entry(tmp_path):
    def commit(i: int) -> None:
        Store(tmp_path / "s.zarr", wait=30).commit(
            "toy", StageRecord(f"text:e{i}", inputs={}, params={})
        )

    threads = [threading.Thread(target=commit, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert set(Store(tmp_path / "s.zarr").manifest("toy")) == {f"text:e{i}" for i in range(8)}


def test_the_lock_dies_with_its_process_and_its_leftovers_are_cleaned(tmp_path):
    root = tmp_path / "s.zarr"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD_AND_DIE, str(root)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(StoreLocked, match=rf"pid {proc.pid} on .* \(stage ingest, since "):
        Store(root).commit("toy", StageRecord("ingest", inputs={}, params={}))
    # what a writer killed mid-write leaves: a zarr temporary and a staging folder
    (root / "toy/features/c/0").mkdir(parents=True)
    (root / "toy/features/c/0/0.3f2a.partial").write_bytes(b"half a shard")
    (root / "toy/tables/.staging-dead").mkdir(parents=True)
    proc.stdin.write("\n")
    proc.stdin.flush()
    assert proc.wait(30) == -signal.SIGKILL
    store = Store(root)
    store.commit("toy", StageRecord("ingest", inputs={}, params={}))  # not blocked by the dead
    assert "ingest" in store.manifest("toy")
    assert not (root / "toy/features/c/0/0.3f2a.partial").exists()
    assert not (root / "toy/tables/.staging-dead").exists()


def test_reentrant_within_one_store(tmp_path):
    store = Store(tmp_path / "s.zarr")
    with store.writing("toy", "windows"), store.writing("toy", "materialise"):
        store.commit("toy", StageRecord("ingest", inputs={}, params={}))
    assert "ingest" in store.manifest("toy")


def test_a_store_that_is_a_file_is_refused_before_writing(tmp_path):
    path = tmp_path / "s.zarr"
    path.write_text("not a store")
    with pytest.raises(StoreError, match=r"s\.zarr \[--store\]: is a file, not a store directory"):
        Store(path).commit("toy", StageRecord("ingest", inputs={}, params={}))
    assert path.read_text() == "not a store"


def test_a_read_only_store_is_refused_before_writing(tmp_path, monkeypatch):
    store = Store(tmp_path / "s.zarr")
    store.commit("toy", StageRecord("ingest", inputs={}, params={}))
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(StoreError, match=r"toy \[--store\]: not writable"):
        store.commit("toy", StageRecord("text:a", inputs={}, params={}))
    assert set(store.manifest("toy")) == {"ingest"}


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through chmod 0555")
def test_a_chmod_read_only_store_is_refused(tmp_path):
    store = Store(tmp_path / "s.zarr")
    store.commit("toy", StageRecord("ingest", inputs={}, params={}))
    (tmp_path / "s.zarr/toy").chmod(0o555)
    try:
        with pytest.raises(StoreError, match="not writable"):
            store.commit("toy", StageRecord("text:a", inputs={}, params={}))
    finally:
        (tmp_path / "s.zarr/toy").chmod(0o755)


def test_a_remote_store_locks_a_local_file_keyed_by_its_url(tmp_path):
    url = "memory://lock-test/s.zarr"
    first, second = Store(url), Store(url)
    with first.writing("toy", "ingest"), pytest.raises(StoreLocked):
        second.commit("toy", StageRecord("ingest", inputs={}, params={}))
    assert not first.fs.exists(first.path("toy", layout.WRITER_LOCK))  # nothing in the store


@pytest.mark.slow
def test_concurrent_windows_writers_each_succeed_or_refuse_in_one_line(tmp_path):
    """Four trials of benchmarks/concurrent_writers.py (the done-when check runs 20)."""
    script = Path(__file__).parents[2] / "benchmarks" / "concurrent_writers.py"
    proc = subprocess.run(
        [sys.executable, str(script), "--trials", "4", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
    assert "4/4 trials passed" in proc.stdout and "refused" in proc.stdout
