"""One writer per run directory: a training run, or an experiment's cell, holds its lock.

The lock is the store writers' (``schemas.lock``: ``flock``, which the kernel drops when the
process dies, ``kill -9`` included, so a crash never leaves a directory locked) on
``<dir>/.writer.lock``. ``clad-train`` takes it before it reads ``last.pt`` and holds it to its
last write, so two runs on one ``--out`` never interleave ``metrics.jsonl`` or share a
checkpoint's temporary file; a ``clad-exp`` cell holds its own directory's. A second writer waits
``wait`` seconds, then refuses with one line naming the holder (pid, host, what, since when).
"""

from __future__ import annotations

from pathlib import Path

from schemas import CladDataError
from schemas.lock import LockTimeout, WriterLock

LOCK_NAME = ".writer.lock"


class RunLocked(CladDataError):
    """Another process writes this directory."""


class DirectoryLock:
    """The writer lock of one run (or cell) directory; created with the directory."""

    def __init__(self, directory: Path, what: str):
        self.directory, self.what = Path(directory), what
        self._lock = WriterLock(self.directory / LOCK_NAME)

    def acquire(self, wait: float, field: str = "--out") -> DirectoryLock:
        """Take the lock, waiting up to ``wait`` seconds; ``RunLocked`` naming the holder."""
        try:
            self._lock.acquire(self.what, wait)
        except LockTimeout as exc:
            waited = f"after waiting {wait:g} s" if wait else "--wait SECONDS to wait"
            raise RunLocked(
                self.directory, f"another process writes here: {exc.holder}; {waited}", field
            ) from None
        except OSError as exc:  # a read-only or unusable directory
            raise CladDataError(
                self._lock.lock_file, f"cannot lock ({exc.strerror})", field
            ) from exc
        return self

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> DirectoryLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
