"""Safe extraction of zip and tar(.gz/.bz2/.xz) archives.

An archive from the internet is untrusted input. Before anything is written, every member is
checked: its path must stay inside the target (no absolute paths, no ``..``, no drive letters:
zip-slip), it must be a regular file or a directory (no symlinks, hardlinks, devices or FIFOs),
and the sizes it declares must stay under ``max_bytes`` in all and under ``max_ratio`` times
the compressed size (zip bombs), and fit on the disk. While copying, the bytes actually
written are counted too, since a member can lie about its size. Extraction goes to a staging
folder inside the target, merged into the target only once the whole archive came out, so a
refused or interrupted archive leaves the target as it was.
"""

from __future__ import annotations

import shutil
import stat
import tarfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any

from schemas import CladDataError

STAGING_PREFIX = ".staging-"
CHUNK = 1 << 20
RATIO_MIN_BYTES = 1 << 20  # a member's own ratio is judged from this size up (tiny files vary)

Opener = Callable[["Member"], IO[bytes]]


class UnsafeArchiveError(CladDataError):
    """An archive holds something that must not be extracted."""


@dataclass(frozen=True)
class Limits:
    """Upper bounds for one archive."""

    max_bytes: int = 64 * 2**30  # uncompressed bytes in all (the largest release is a few GB)
    max_ratio: float = 200.0  # uncompressed / compressed; S3D float features barely compress


@dataclass(frozen=True)
class Member:
    """One archive entry, checked."""

    name: str  # relative POSIX path inside the archive
    is_dir: bool
    size: int  # declared uncompressed size
    packed: int | None  # compressed size (zip), None when the format has none (tar)
    ref: Any = field(compare=False, repr=False)  # the ZipInfo / TarInfo


def extract(archive: Path, kind: str, target: Path, key: str, limits: Limits = Limits()) -> int:
    """Extract ``archive`` (``zip`` or ``tar``) into ``target``; return the files written."""
    target.mkdir(parents=True, exist_ok=True)
    staging = target / f"{STAGING_PREFIX}{archive.name}"
    shutil.rmtree(staging, ignore_errors=True)
    opened = _open_zip(archive, key) if kind == "zip" else _open_tar(archive, key)
    try:
        with opened as (members, open_member):
            _check_sizes(members, archive, key, limits)
            _check_space(members, target, key)
            budget = [limits.max_bytes]
            for member in members:
                _write_member(member, open_member, staging, key, budget)
        _merge(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return sum(not m.is_dir for m in members)


def safe_name(name: str, key: str) -> str:
    """The member's path, or ``UnsafeArchiveError`` if it could land outside the target."""
    path = PurePosixPath(name.replace("\\", "/"))
    if path.is_absolute() or ".." in path.parts or (path.parts and ":" in path.parts[0]):
        raise UnsafeArchiveError(key, f"member {name!r} points outside the target (zip-slip)")
    parts = [p for p in path.parts if p not in ("", ".")]
    if not parts:
        raise UnsafeArchiveError(key, f"member {name!r} has an empty path")
    return "/".join(parts)


@contextmanager
def _open_zip(archive: Path, key: str) -> Iterator[tuple[list[Member], Opener]]:
    try:
        zf = zipfile.ZipFile(archive)
    except zipfile.BadZipFile:
        raise UnsafeArchiveError(key, f"{archive.name} is not a zip archive") from None
    with zf:
        members = []
        for info in zf.infolist():
            mode = info.external_attr >> 16  # unix mode bits, when the zip was made on unix
            if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
                raise UnsafeArchiveError(key, f"member {info.filename!r} is a {_kind(mode)}")
            name = safe_name(info.filename, key)
            members.append(Member(name, info.is_dir(), info.file_size, info.compress_size, info))
        yield members, lambda m: zf.open(m.ref)


@contextmanager
def _open_tar(archive: Path, key: str) -> Iterator[tuple[list[Member], Opener]]:
    try:
        tf = tarfile.open(archive, "r:*")  # noqa: SIM115 (closed by the with below)
    except tarfile.TarError:
        raise UnsafeArchiveError(key, f"{archive.name} is not a tar archive") from None
    with tf:
        members = []
        for info in tf.getmembers():
            if not (info.isreg() or info.isdir()):
                what = "symlink" if info.issym() else "hardlink" if info.islnk() else "device"
                what = "FIFO" if info.isfifo() else what
                raise UnsafeArchiveError(key, f"member {info.name!r} is a {what}")
            name = safe_name(info.name, key)
            members.append(Member(name, info.isdir(), info.size, None, info))
        yield members, lambda m: tf.extractfile(m.ref)


def _kind(mode: int) -> str:
    if stat.S_ISLNK(mode):
        return "symlink"
    if stat.S_ISFIFO(mode):
        return "FIFO"
    return "device or special file"


def _check_sizes(members: list[Member], archive: Path, key: str, limits: Limits) -> None:
    total = sum(m.size for m in members)
    if total > limits.max_bytes:
        raise UnsafeArchiveError(
            key, f"{archive.name} would extract {total} bytes, over the limit {limits.max_bytes}"
        )
    for m in members:
        ratio = m.size / max(m.packed or 0, 1)
        if m.packed is not None and m.size >= RATIO_MIN_BYTES and ratio > limits.max_ratio:
            raise UnsafeArchiveError(
                key, f"member {m.name!r} expands {ratio:.0f}x (limit {limits.max_ratio:g}x): "
                "a zip bomb?",
            )  # fmt: skip
    packed = max(archive.stat().st_size, 1)
    if total >= RATIO_MIN_BYTES and total > limits.max_ratio * packed:
        raise UnsafeArchiveError(
            key, f"{archive.name} expands {total / packed:.0f}x (limit {limits.max_ratio:g}x): "
            "an archive bomb?",
        )  # fmt: skip


def _check_space(members: list[Member], target: Path, key: str) -> None:
    needed = sum(m.size for m in members)
    free = shutil.disk_usage(target).free
    if needed > free:
        raise CladDataError(
            key, f"extracting needs {needed / 1e9:.2f} GB but {target} has {free / 1e9:.2f} GB "
            "free; free space or use --to on a larger disk",
        )  # fmt: skip


def _write_member(m: Member, open_member: Opener, staging: Path, key: str, budget: list) -> None:
    path = staging / m.name
    if m.is_dir:
        path.mkdir(parents=True, exist_ok=True)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    written = 0
    with open_member(m) as src, open(path, "wb") as out:
        while chunk := src.read(CHUNK):
            written += len(chunk)
            budget[0] -= len(chunk)
            if written > m.size or budget[0] < 0:
                raise UnsafeArchiveError(key, f"member {m.name!r} holds more than it declares")
            out.write(chunk)


def _merge(src: Path, dst: Path) -> None:
    """Move the staged tree into ``dst``: folders merge, files replace."""
    if not src.exists():
        return
    for entry in src.iterdir():
        target = dst / entry.name
        if entry.is_dir() and target.is_dir():
            _merge(entry, target)
            continue
        if target.is_dir():
            shutil.rmtree(target)
        entry.replace(target)
