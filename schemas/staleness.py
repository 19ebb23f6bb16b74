"""Judging staleness from a dataset's manifest (read by ``schemas.reader``).

Each committed stage records the digests of the ``upstream`` stages it was built from. A stage is
stale when one of them is no longer the committed digest of that stage (the rule ``clad-data
validate`` applies); a stage built from a stale one is stale with it. Pure: the stage records in,
the broken links out, so readers such as ``clad-train`` judge without importing ``pipeline``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

Stages = Mapping[str, Mapping[str, Any]]  # stage name -> its record


@dataclass(frozen=True)
class StaleLink:
    """``stage`` was built from ``upstream`` at ``built_from``; it is now ``current``."""

    stage: str
    upstream: str
    built_from: str
    current: str | None  # None: the upstream stage is no longer committed

    @property
    def field(self) -> str:
        return f"stages.{self.stage}.upstream.{self.upstream}"

    def __str__(self) -> str:
        now = f"now {self.current[:12]}" if self.current else "no longer committed"
        return f"stage {self.stage!r} was built from {self.upstream} {self.built_from[:12]}, {now}"


def stale_links(stages: Stages, stage: str) -> list[StaleLink]:
    """Every broken upstream link of ``stage`` and of the stages it was built from, in order."""
    links: list[StaleLink] = []
    seen: set[str] = set()
    todo = [stage]
    while todo:
        name = todo.pop(0)
        if name in seen or name not in stages:
            continue
        seen.add(name)
        for upstream, digest in sorted(stages[name].get("upstream", {}).items()):
            current = stages.get(upstream, {}).get("digest")
            if current != digest:
                links.append(StaleLink(name, upstream, str(digest), current))
            todo.append(upstream)
    return links
