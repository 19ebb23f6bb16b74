"""What the bytes of an artifact must look like, judged before they are kept, placed or locked.

Three checks on every artifact, downloaded or ``--from``: its ``Content-Type``, its
``Content-Encoding`` and its first bytes (the format's magic, never an HTML page).
Details: docs/reliability.md#fetching.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import PurePath

HEAD = 1024  # bytes sniffed at the start of a file
GENERIC = {
    "application/octet-stream", "binary/octet-stream", "application/binary",
    "application/download", "application/x-download", "application/force-download",
    "application/unknown",
}  # fmt: skip
HTML = {"text/html", "application/xhtml+xml"}
ARCHIVE_TYPES = {
    "zip": {"application/zip", "application/x-zip", "application/x-zip-compressed"},
    "tar": {
        "application/x-tar", "application/gzip", "application/x-gzip", "application/x-gtar",
        "application/x-compressed-tar", "application/x-bzip2", "application/x-xz",
    },
}  # fmt: skip
TAR_MAGIC = (b"\x1f\x8b", b"BZh", b"\xfd7zXZ\x00")  # gzip, bzip2, xz; plain tar: "ustar" at 257
ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
SUFFIX_MAGIC = {  # plain files whose first bytes are known
    ".npy": ((b"\x93NUMPY",), "a .npy array"),
    ".pth": ((*ZIP_MAGIC, b"\x80"), "a torch checkpoint"),
    ".pt": ((*ZIP_MAGIC, b"\x80"), "a torch checkpoint"),
    ".zip": (ZIP_MAGIC, "a zip archive"),
    ".gz": ((b"\x1f\x8b",), "a gzip file"),
}
TEXT_SUFFIXES = {".json", ".txt", ".csv", ".tsv"}
GZIP_SUFFIXES = (".gz", ".tgz")


@dataclass(frozen=True)
class Expected:
    """The artifact a download must deliver."""

    kind: str  # zip, tar or file (the registry's kinds)
    file: str  # its file name: a plain file's suffix says what it starts with
    max_bytes: int  # no download grows past this
    cap: str  # where max_bytes comes from, for messages ("the lock records", ...)

    @property
    def what(self) -> str:
        """``a zip archive``, ``a tar archive``, ``the file notes.json``."""
        return f"a {self.kind} archive" if self.kind != "file" else f"the file {self.file}"


def header_problem(expected: Expected, content_type: str, encoding: str) -> str | None:
    """Why a reply with these headers is not the artifact, or None."""
    ctype = content_type.split(";")[0].strip().lower()
    if ctype in HTML:
        return f"an HTML page (Content-Type {ctype}), not {expected.what}"
    if ctype and ctype not in GENERIC and _contradicts(expected, ctype):
        return f"Content-Type {ctype} is not {expected.what}"
    if not keeps_encoded(expected, encoding) and encoding.strip().lower() not in ("", "identity"):
        return (
            f"Content-Encoding {encoding.strip()} although identity was asked "
            "(a re-encoded copy cannot be checked against the artifact's size and sha256)"
        )
    return None


def keeps_encoded(expected: Expected, encoding: str) -> bool:
    """True when a gzip ``Content-Encoding`` is the file's own format: keep the bytes as sent."""
    gzip = encoding.strip().lower() in ("gzip", "x-gzip")
    return gzip and expected.file.lower().endswith(GZIP_SUFFIXES)


def _contradicts(expected: Expected, ctype: str) -> bool:
    if expected.kind in ARCHIVE_TYPES:
        return ctype not in ARCHIVE_TYPES[expected.kind]
    suffix = PurePath(expected.file).suffix.lower()
    if ctype.startswith("text/") or ctype == "application/json":
        return suffix not in TEXT_SUFFIXES
    archive = any(ctype in types for types in ARCHIVE_TYPES.values())
    return archive and suffix not in (".zip", ".gz", ".tgz", ".tar", ".bz2", ".xz")


def head_problem(expected: Expected, head: bytes) -> str | None:
    """Why a file starting with ``head`` is not the artifact, or None."""
    if looks_like_html(head):
        return f"an HTML page, not {expected.what}"
    if expected.kind == "zip" and not head.startswith(ZIP_MAGIC):
        return f"not a zip archive (starts with {head[:8]!r})"
    if expected.kind == "tar" and not (head.startswith(TAR_MAGIC) or head[257:262] == b"ustar"):
        return f"not a tar archive, plain or compressed (starts with {head[:8]!r})"
    suffix = PurePath(expected.file).suffix.lower()
    if expected.kind == "file" and suffix in SUFFIX_MAGIC:
        magic, name = SUFFIX_MAGIC[suffix]
        if head and not head.startswith(magic):
            return f"not {name} (starts with {head[:8]!r})"
    if expected.kind == "file" and suffix == ".json" and head:
        first = head.lstrip(b"\xef\xbb\xbf \t\r\n")[:1]
        if first and first not in b'{["':
            return f"not JSON (starts with {head[:8]!r})"
    return None


def looks_like_html(head: bytes) -> bool:
    """A document that opens like a web page (after a byte-order mark and blanks)."""
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n").lower()
    if text.startswith((b"<!doctype html", b"<html", b"<head", b"<body")):
        return True
    return text.startswith((b"<?xml", b"<!--")) and b"<html" in text
