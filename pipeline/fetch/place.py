"""The fetcher's own files for one dataset, and moving an unpacked artifact into place.

They live in ``<to>/.clad-fetch/``, beside the dataset's folder and never inside it, so nothing
an archive holds can write there. ``place`` checks the whole staged tree before moving anything:
no file lands on another artifact's files or on anything in the way. Details:
docs/data.md#real-datasets-fetch-and-prepare, docs/reliability.md#fetching.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from pipeline.fetch.extract import UnsafeArchiveError
from schemas import CladDataError
from schemas.lock import LockTimeout, WriterLock

STATE_DIR = ".clad-fetch"
RECORDS_VERSION = 1


class FetchLocked(CladDataError):
    """Another process is fetching the same dataset into the same directory."""


@dataclass(frozen=True)
class Done:
    """An artifact unpacked into the dataset folder."""

    sha256: str  # of the archive (or plain file) it was unpacked from
    files: tuple[str, ...]  # what it placed, POSIX paths relative to the dataset folder


class FetchState:
    """The writer lock, the done records and the staging folders of one dataset under ``to``."""

    def __init__(self, to: Path, dataset: str):
        self.root = Path(to) / STATE_DIR
        self.dataset = dataset
        self.records_path = self.root / f"{dataset}.json"
        self.lock = WriterLock(self.root / f"{dataset}.lock")

    @contextmanager
    def writing(self, where: Path, wait: float) -> Iterator[None]:
        """Hold the dataset's writer lock, waiting up to ``wait`` s; else one line naming who."""
        try:
            self.lock.acquire(f"fetch {self.dataset}", wait)
        except LockTimeout as exc:
            waited = f"after waiting {wait:g} s" if wait else "--wait SECONDS to wait"
            raise FetchLocked(
                where, f"another fetch holds the lock: {exc.holder}; {waited}", "lock"
            ) from None
        except OSError as exc:
            raise CladDataError(self.lock.lock_file, f"cannot lock ({exc.strerror})") from exc
        try:
            yield
        finally:
            self.lock.release()

    def staging(self, artifact: str) -> Path:
        return self.root / "staging" / self.dataset / artifact

    def records(self) -> dict[str, Done]:
        try:
            data = json.loads(self.records_path.read_text())
            return {
                name: Done(entry["sha256"], tuple(entry["files"]))
                for name, entry in data["artifacts"].items()
            }
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return {}  # none yet, or damaged: costs a re-verification, never trust

    def record(self, name: str, done: Done) -> None:
        records = {**self.records(), name: done}
        document = {
            "version": RECORDS_VERSION,
            "artifacts": {
                k: {"sha256": d.sha256, "files": list(d.files)} for k, d in records.items()
            },
        }
        self.root.mkdir(parents=True, exist_ok=True)
        staged = self.records_path.with_name(self.records_path.name + ".tmp")
        staged.write_text(json.dumps(document, sort_keys=True) + "\n")
        os.replace(staged, self.records_path)


def is_done(done: Done | None, expected: str | None, root: Path) -> bool:
    """Unpacked from the bytes vouched for, and every file it placed still there."""
    if done is None or (expected is not None and done.sha256 != expected):
        return False
    return all((root / name).is_file() for name in done.files)


def place(staged: Path, root: Path, key: str, others: Mapping[str, Done]) -> tuple[str, ...]:
    """Move the staged tree into ``root`` if no entry lands on anything not its own; its files.

    ``key``: this artifact, in messages; ``others``: the other artifacts' records, by key.
    Nothing moves unless every entry was checked.
    """
    if root.exists() and not root.is_dir():
        raise UnsafeArchiveError(key, f"{root} is a file, not the dataset's folder")
    files, folders = _tree(staged)
    _check_others(files, folders, others, key)
    for name in sorted(folders) + sorted(files):
        _check_disk(root, name, name in folders, key)
    root.mkdir(parents=True, exist_ok=True)
    _move(staged, root)
    return tuple(sorted(files))


def _tree(staged: Path) -> tuple[set[str], set[str]]:
    files: set[str] = set()
    folders: set[str] = set()
    for folder, dirs, names in os.walk(staged):
        rel = PurePosixPath(Path(folder).relative_to(staged).as_posix())
        folders.update(str(rel / d) for d in dirs)
        files.update(str(rel / n) for n in names)
    return {f.removeprefix("./") for f in files}, {f.removeprefix("./") for f in folders}


def _check_others(files: set[str], folders: set[str], others: Mapping[str, Done], key) -> None:
    claimed: dict[str, str] = {}  # path -> the artifact whose file it is, or under which it lies
    for name, done in others.items():
        for path in done.files:
            claimed[path] = name
            parts = path.split("/")
            for i in range(1, len(parts)):
                claimed.setdefault("/".join(parts[:i]) + "/", name)
    for path in sorted(folders):  # every parent of a staged file is a staged folder
        if path in claimed:
            raise UnsafeArchiveError(
                key, f"folder {path!r} would replace a file of {claimed[path]}"
            )
    for path in sorted(files):
        other = claimed.get(path) or claimed.get(path + "/")
        if other is not None:
            raise UnsafeArchiveError(key, f"member {path!r} would overwrite files of {other}")


def _check_disk(root: Path, name: str, is_folder: bool, key: str) -> None:
    """Nothing in the way on disk: no link or file on the path, no folder where a file goes."""
    path = root
    for part in name.split("/")[:-1]:
        path = path / part
        if path.is_symlink() or (path.exists() and not path.is_dir()):
            raise UnsafeArchiveError(key, f"{path} is in the way of member {name!r}")
    target = root / name
    if target.is_symlink() or (target.exists() and target.is_dir() != is_folder):
        what = "a link" if target.is_symlink() else "a folder" if target.is_dir() else "a file"
        raise UnsafeArchiveError(key, f"{target} is {what} in the way of member {name!r}")


def _move(src: Path, dst: Path) -> None:
    """Move ``src``'s entries into ``dst``: new names in one move, folders merged, files replaced."""
    for entry in src.iterdir():
        target = dst / entry.name
        if entry.is_dir() and target.is_dir():
            _move(entry, target)
        else:
            shutil.move(entry, target)
