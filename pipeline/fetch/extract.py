"""Safe extraction of zip and tar(.gz/.bz2/.xz) archives into a directory of their own.

An archive from the internet is untrusted input. Before anything is written, every member is
checked: its path must stay inside the target (no absolute paths, no ``..``, no drive letters:
zip-slip), it must be a regular file or a directory (no symlinks, hardlinks, devices or FIFOs),
and the sizes it declares must stay under ``max_bytes`` in all and under ``max_ratio`` times
the compressed size (zip bombs), and fit on the disk. While copying, the bytes actually
written are counted too, since a member can lie about its size. Extraction goes to a new
staging directory, removed again if anything is refused or fails; ``pipeline.fetch.place``
then decides whether, and moves, the staged tree into the dataset.
"""

from __future__ import annotations

import gzip
import lzma
import shutil
import stat
import tarfile
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any

from schemas import CladDataError

CHUNK = 1 << 20
DAMAGED = (  # what reading a corrupt member raises
    zipfile.BadZipFile, tarfile.TarError, zlib.error, EOFError, gzip.BadGzipFile,
    lzma.LZMAError, NotImplementedError,
)  # fmt: skip
RATIO_MIN_BYTES = 1 << 20  # a member's own ratio is judged from this size up (tiny files vary)

Opener = Callable[["Member"], IO[bytes] | None]  # None: a tar member without data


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


def extract(archive: Path, kind: str, dest: Path, key: str, limits: Limits = Limits()) -> int:
    """Extract ``archive`` (``zip`` or ``tar``) into ``dest``, a new directory; return the files.

    ``dest`` is removed first if it exists (a staging directory left by a killed run), and
    removed again when the archive is refused or extraction fails.
    """
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    opened = _open_zip(archive, key) if kind == "zip" else _open_tar(archive, key)
    try:
        with opened as (members, open_member):
            _check_tree(members, key)
            _check_sizes(members, archive, key, limits)
            _check_space(members, dest, key)
            budget = [limits.max_bytes]
            for member in members:
                _write_member(member, open_member, dest, key, budget)
    except DAMAGED as exc:
        shutil.rmtree(dest, ignore_errors=True)
        problem = f"{archive.name} is damaged ({type(exc).__name__}: {exc})"
        raise UnsafeArchiveError(key, " ".join(problem.split())) from None
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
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


def _check_tree(members: list[Member], key: str) -> None:
    """Every path is one thing: no file twice, no file that is also a folder of other members."""
    files: set[str] = set()
    folders = {m.name for m in members if m.is_dir}
    for m in members:
        folders.update("/".join(m.name.split("/")[:i]) for i in range(1, m.name.count("/") + 1))
    for m in members:
        if m.is_dir:
            continue
        if m.name in files:
            raise UnsafeArchiveError(key, f"member {m.name!r} appears twice")
        if m.name in folders:
            raise UnsafeArchiveError(key, f"member {m.name!r} is both a file and a folder")
        files.add(m.name)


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
    source = open_member(m)
    if source is None:
        raise UnsafeArchiveError(key, f"member {m.name!r} has no data to read")
    written = 0
    with source as src, open(path, "wb") as out:
        while chunk := src.read(CHUNK):
            written += len(chunk)
            budget[0] -= len(chunk)
            if written > m.size or budget[0] < 0:
                raise UnsafeArchiveError(key, f"member {m.name!r} holds more than it declares")
            out.write(chunk)
