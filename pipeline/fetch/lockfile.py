"""``clad-sources.lock``: the size and sha256 of every artifact, like a package lock.

The first successful download (or ``--from`` file) of an artifact records it; every later one, on
any machine that uses the same lock, must match. Sorted JSON without timestamps; a record re-reads
the lock under a short ``filelock``. Details: docs/data.md#real-datasets-fetch-and-prepare.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from schemas import CladDataError, InputError

LOCK_NAME = "clad-sources.lock"
LOCK_VERSION = 1


class ChecksumError(CladDataError):
    """A file's size or sha256 differs from the one recorded for its artifact."""


@dataclass(frozen=True)
class LockEntry:
    """What the first verified copy of an artifact was."""

    file: str
    size: int
    sha256: str
    url: str  # where that first copy came from ("file:<name>" for --from)


class LockFile:
    """The lock at ``path``: read on open, rewritten atomically on every ``record``."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.entries: dict[str, LockEntry] = self._read() if self.path.exists() else {}

    def _read(self) -> dict[str, LockEntry]:
        try:
            data = json.loads(self.path.read_text())
            artifacts = data["artifacts"]
            return {key: LockEntry(**entry) for key, entry in artifacts.items()}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            problem = f"not a clad-sources lock ({type(exc).__name__}: {exc})"
            raise InputError(self.path, f"{problem}; fix or delete it", "--lock") from None

    def get(self, key: str) -> LockEntry | None:
        return self.entries.get(key)

    def record(self, key: str, entry: LockEntry) -> None:
        """Add the first verified copy of artifact ``key`` and rewrite the lock."""
        import filelock

        self.path.parent.mkdir(parents=True, exist_ok=True)
        with filelock.FileLock(str(self.path.with_name(f".{self.path.name}.flock"))):
            current = self._read() if self.path.exists() else {}
            seen = current.get(key)
            if seen is not None and seen.sha256 != entry.sha256:
                raise ChecksumError(
                    key,
                    f"{entry.file} has sha256 {entry.sha256}, but {self.path} now records "
                    f"{seen.sha256} (another fetch recorded it meanwhile): re-run to verify",
                    "sha256",
                )
            self.entries = {**current, key: seen or entry}
            document = {
                "version": LOCK_VERSION,
                "note": "sizes and sha256 of the artifacts clad-data fetch verified; commit and share",
                "artifacts": {k: vars(e) for k, e in sorted(self.entries.items())},
            }
            staged = self.path.with_name(self.path.name + ".tmp")
            staged.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
            os.replace(staged, self.path)


def check_digest(
    key: str, path: Path, expected: tuple[int | None, str] | None, actual: str, where: str
):
    """Raise ``ChecksumError`` naming both hashes when size or sha256 differ from ``expected``."""
    if expected is None:
        return
    size, sha256 = expected
    actual_size = path.stat().st_size
    if actual != sha256 or (size is not None and actual_size != size):
        raise ChecksumError(
            key,
            f"{path.name} has sha256 {actual} ({actual_size} bytes), but {where} records "
            f"{sha256} ({size} bytes): a changed or corrupted file; if upstream really "
            "changed, remove its entry from the lock",
            "sha256",
        )
