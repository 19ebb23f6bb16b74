"""The digest of an input file that a manifest records, spelled with the algorithm that made it.

``features import`` hashes every feature file whole (1.7 GB for CrossTask) only to tell later
whether a file changed. sha256 ran at 1.7-1.9 GB/s a core, the import's largest cost (1.6x a raw
copy of the files by itself); xxh3_128 runs at ~30 GB/s and 128 bits keep an accidental
collision out of reach for any corpus. It is not a cryptographic hash, and need not be one here:
a forged collision could only make a changed file look unchanged, so that the store keeps the
bytes it imported (and checked) before; it never brings unchecked bytes in. A digest is spelled
``xxh3_128:<32 hex digits>``; a bare 64-digit hex string is the sha256 that manifests recorded
before, which a staleness check must recompute as sha256 to compare like with like
(``kind_of``). Details: docs/benchmarks.md#import-speed.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from typing import Any, Literal, Protocol

import xxhash

Kind = Literal["xxh3_128", "sha256"]
CURRENT: Kind = "xxh3_128"  # what a new import records
_SPELLED: dict[Kind, re.Pattern[str]] = {
    "xxh3_128": re.compile(r"xxh3_128:[0-9a-f]{32}"),
    "sha256": re.compile(r"[0-9a-f]{64}"),
}


class Hasher(Protocol):
    """What ``hashlib`` and ``xxhash`` hashers share."""

    def update(self, data: Any, /) -> None: ...  # any buffer

    def hexdigest(self) -> str: ...


def hasher(kind: Kind = CURRENT) -> Hasher:
    """A new hasher of ``kind``; ``spell`` its result."""
    return xxhash.xxh3_128() if kind == "xxh3_128" else hashlib.sha256()


def spell(kind: Kind, hexdigest: str) -> str:
    """A digest as the manifest records it: sha256 bare (as before), any other kind prefixed."""
    return hexdigest if kind == "sha256" else f"{kind}:{hexdigest}"


def of_bytes(data: bytes, kind: Kind = CURRENT) -> str:
    """The spelled digest of ``data``."""
    h = hasher(kind)
    h.update(data)
    return spell(kind, h.hexdigest())


def kind_of(digest: str) -> Kind | None:
    """The algorithm that made a recorded ``digest``; None when it is spelled as neither."""
    for kind, pattern in _SPELLED.items():
        if pattern.fullmatch(digest):
            return kind
    return None


def recorded_kind(inputs: object) -> Kind:
    """The algorithm that made every digest of a record's ``inputs`` (a manifest's JSON, so
    checked); the current one when there are none or they are of no one known kind (such a
    record can never be current, as it should not)."""
    if not isinstance(inputs, Mapping) or not inputs:
        return CURRENT
    kinds = {kind_of(d) if isinstance(d, str) else None for d in inputs.values()}
    found = kinds.pop() if len(kinds) == 1 else None
    return found or CURRENT
