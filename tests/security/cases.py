"""What every hostile case shares: a copied template, a digest of its store, the one-line check."""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path

LENGTHS = [6, 5, 7]  # three toy videos; the case replaces t0_v001's file


def digest(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root``, by relative path."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def assert_refused(result, *fragments: str) -> str:
    """A non-zero exit with exactly one output line (no traceback) holding ``fragments``."""
    lines = result.output.strip().splitlines()
    assert result.exit_code != 0, result.output
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


@dataclass(frozen=True)
class Case:
    """One copied template: the store, the input a hostile file goes into, and a marker path."""

    store: Path
    inputs: Path
    marker: Path

    def digest(self) -> dict[str, str]:
        return digest(self.store)


def copy_template(template: Path, tmp_path: Path) -> Case:
    shutil.copytree(template, tmp_path / "case")
    return Case(tmp_path / "case" / "s.zarr", tmp_path / "case" / "in", tmp_path / "marker")
