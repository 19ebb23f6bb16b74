"""An exclusive writer lock that dies with its process, and a note of who holds it.

``WriterLock`` wraps a ``filelock.FileLock`` (``flock`` on POSIX: the kernel drops it when the
holding process exits, ``kill -9`` included, so a crash never leaves a store locked). Beside
the lock file, the holder writes ``<lock>.json`` (pid, host, stage, since when) so a refused
writer can say who is in the way; the note is only informative: the lock itself decides.
Its users decide where the lock lives: a store's dataset (``pipeline.store``), a fetch's
download directory (``pipeline.fetch.place``), a run directory (``clad.training.lock``); so it
is part of the contract both sides share.
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from pathlib import Path
from typing import Any

import filelock


class LockTimeout(Exception):
    """The lock was held by another writer for longer than the wait allowed."""

    def __init__(self, holder: str):
        self.holder = holder
        super().__init__(holder)


class WriterLock:
    """Reentrant within one thread; exclusive across processes and threads."""

    def __init__(self, lock_file: str | os.PathLike[str]):
        self.lock_file = Path(lock_file)
        self.holder_file = self.lock_file.with_name(f"{self.lock_file.name}.json")
        self._lock = filelock.FileLock(str(self.lock_file))

    @property
    def held(self) -> bool:
        """True when this thread holds the lock."""
        return self._lock.is_locked

    def acquire(self, stage: str, wait: float) -> bool:
        """Take the lock, waiting up to ``wait`` seconds; True on the outermost acquisition.

        Raises ``LockTimeout`` naming the holder, or ``OSError`` when the lock file cannot be
        created (a read-only directory).
        """
        outermost = not self._lock.is_locked
        if outermost:
            self.lock_file.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._lock.acquire(timeout=max(wait, 0.0))
        except filelock.Timeout:
            raise LockTimeout(self.describe_holder()) from None
        if outermost:
            self._write_holder(stage)
        return outermost

    def release(self) -> None:
        """Drop one level; the outermost release removes the holder note, then unlocks."""
        if self._lock.lock_counter == 1:
            self.holder_file.unlink(missing_ok=True)
        self._lock.release()

    def _write_holder(self, stage: str) -> None:  # stage: what the holder does, for the note
        note = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "stage": stage,
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        tmp = self.holder_file.with_name(f"{self.holder_file.name}.{uuid.uuid4().hex}.partial")
        tmp.write_text(json.dumps(note))
        os.replace(tmp, self.holder_file)

    def describe_holder(self) -> str:
        """``pid 12 on host (stage windows:pdpp_T3, since ...)``, or why it is not known."""
        note = _read_note(self.holder_file)
        if note is None:
            return "holder not recorded yet"
        return (
            f"pid {note.get('pid', '?')} on {note.get('host', '?')} "
            f"(stage {note.get('stage', '?')}, since {note.get('since', '?')})"
        )


def _read_note(path: Path) -> dict[str, Any] | None:
    for _ in range(3):  # the holder writes its note just after taking the lock
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            time.sleep(0.05)
    return None
