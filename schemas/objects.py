"""What a store holds, listed without opening anything: regular files and directories only.

A FIFO opened for reading blocks until a writer comes, a device can be endless, and a link can
lead out of the store; no writer of a store makes any of them. So readers and ``clad-data
validate`` look at a local store's entries with ``lstat`` (which opens nothing) and refuse any
other kind before reading a byte. The store root and a dataset directory may themselves be
links (where a user keeps the data); inside them, nothing may be. Object stores (``s3://``, ...)
hold only objects: there is nothing to refuse there.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from typing import Any, Protocol

from schemas.errors import StoreError

METADATA = "zarr.json"  # a Zarr node's metadata document: not a chunk


class StoreFiles(Protocol):
    """What these functions need of a store (``schemas.reader.StoreReader`` has it)."""

    fs: Any  # the store's fsspec filesystem
    local: bool  # a local directory (the only kind that can hold a FIFO or a link)


def kind_of(mode: int) -> str | None:
    """What an entry of ``lstat`` mode ``mode`` is, when it is not a regular file or directory."""
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    if stat.S_ISLNK(mode):
        return "a link"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _describe(path: str, kind: str) -> str:
    if kind == "a link":
        target = os.readlink(path)
        return f"a link (to {target}): a store holds only regular files and directories"
    return f"{kind}, not a regular file: a store holds only regular files and directories"


def special_entries(top: str) -> Iterator[tuple[str, str]]:
    """(path, what is wrong) for every entry under the local directory ``top`` that is neither
    a regular file nor a directory; links are reported, never followed."""
    for folder, dirs, files in os.walk(top, followlinks=False):
        for name in sorted([*dirs, *files]):
            path = os.path.join(folder, name)
            try:
                kind = kind_of(os.lstat(path).st_mode)
            except FileNotFoundError:  # removed while we walked (a writer's temporary)
                continue
            if kind is not None:
                yield path, _describe(path, kind)


def require_regular(reader: StoreFiles, path: str, field: str | None = None) -> None:
    """``StoreError`` when the local ``path`` exists and is not a regular file (checked before
    it is opened: a FIFO there would block the reader)."""
    if not reader.local:
        return
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return  # the caller's own missing-file error says it better
    if stat.S_ISDIR(mode):
        raise StoreError(path, "a directory where a file belongs", field)
    kind = kind_of(mode)
    if kind is not None:
        raise StoreError(path, _describe(path, kind), field)


def stored_objects(reader: StoreFiles, path: str, field: str | None = None) -> dict[str, int]:
    """Relative name -> size of every object stored under the folder ``path`` (``zarr.json``
    documents left out); ``StoreError`` naming the first entry that is not a regular file."""
    if not reader.fs.exists(path):
        return {}
    if reader.local:
        for where, problem in special_entries(path):
            raise StoreError(where, problem, field)
    found = reader.fs.find(path, detail=True)
    return {
        name[len(path) :].lstrip("/"): int(info.get("size") or 0)
        for name, info in found.items()
        if name.rsplit("/", 1)[-1] != METADATA
    }
