"""What every dataset reader returns, and the registry that finds a reader by name.

A reader parses raw annotations into the four base tables (``schemas.tables``) entirely in
memory, raising ``schemas.InputError`` (naming file, line or key, and the problem) on bad
input; nothing is written until every file has parsed. ``pipeline.stages.ingest`` then writes.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import pyarrow as pa

STORE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]*")  # a store dataset name: one path component


@dataclass(frozen=True)
class IngestConfig:
    """Settings of one ingest run (saved in the manifest)."""

    dataset: str  # registry name: crosstask, coin, niv, fmb, ...
    raw: Path  # the downloaded release
    split: str = "pdpp"  # reader-specific: pdpp, official, random[:FRAC[:SEED]], a file, ...
    options: Mapping[str, Any] = field(default_factory=dict)  # reader-specific extras
    # the dataset's name in the store (default: ``dataset``), so that several curations of one
    # dataset sit side by side in one store: crosstask (PDPP's) beside crosstask-schema, ...
    name: str | None = None

    def __post_init__(self) -> None:
        if self.name is not None and not STORE_NAME.fullmatch(self.name):
            raise ValueError(
                f"name {self.name!r}: letters, digits, '_' and '-', starting with a letter"
            )

    @property
    def store_name(self) -> str:
        """Where the tables go: ``<store>/<store_name>/``."""
        return self.name or self.dataset

    def to_json(self) -> dict[str, Any]:
        named = {"name": self.name} if self.name else {}  # unnamed: the digest of before
        return {"dataset": self.dataset, "split": self.split, "options": dict(self.options)} | named


@dataclass(frozen=True)
class Ingested:
    """A parsed dataset: the base tables plus the files they came from."""

    tasks: pa.Table
    actions: pa.Table
    videos: pa.Table
    steps: pa.Table
    input_files: tuple[Path, ...]  # every file read (hashed into the manifest)
    notes: tuple[str, ...] = ()  # things a user should know (e.g. videos in no split)
    drop_rule: str = "none"  # windows drop rule, one of schemas.tables.DROP_RULES
    schema_rounding: str = "truncate"  # the schema setting's times -> frames (SCHEMA's loader)

    def tables(self) -> dict[str, pa.Table]:
        return {
            "tasks": self.tasks,
            "actions": self.actions,
            "videos": self.videos,
            "steps": self.steps,
        }


class Source(Protocol):
    """A dataset reader: ``read(config) -> Ingested``."""

    name: str

    def read(self, config: IngestConfig) -> Ingested: ...


_REGISTRY: dict[str, Callable[[], Source]] = {}


def register(name: str) -> Callable[[Callable[[], Source]], Callable[[], Source]]:
    """Class decorator: make a reader available to ``clad-data ingest NAME``."""

    def decorate(factory: Callable[[], Source]) -> Callable[[], Source]:
        _REGISTRY[name] = factory
        return factory

    return decorate


def get_source(name: str) -> Source:
    """The reader registered under ``name``; ``KeyError`` lists the known ones."""
    from pipeline import sources  # noqa: F401  (importing the package registers the readers)

    if name not in _REGISTRY:
        raise KeyError(f"unknown dataset {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]()


def known_sources() -> list[str]:
    from pipeline import sources  # noqa: F401

    return sorted(_REGISTRY)
