"""SCHEMA's released state-description files, read and checked (nothing in them runs).

The descriptors JSON, the embedded descriptions (a plain float array [R, 6, D]; pickles are
refused) and a row index such as CrossTask's ``crosstask_idices.json``. Names are compared
through ``match_key``; every failure is one ``InputError`` naming the file and the key. Details:
docs/planners/schema.md#what-it-reads, docs/data.md#state-descriptions-for-schema.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sources._parse import expect, read_json
from schemas import InputError

STATES_PER_KIND = 3  # descriptions per "before" / "after"
PREFIXES = ("before ", "after ")  # how SCHEMA prefixes the texts it embeds
INDEX_KEY = "action_idx"

Key = tuple[str, str]  # (match_key(task), match_key(step))


@dataclass(frozen=True)
class Descriptor:
    """One step's descriptions, as the file spells them."""

    task: str
    step: str
    description: str
    before: tuple[str, ...]  # 3
    after: tuple[str, ...]  # 3

    def prompts(self) -> list[str]:
        """The 6 texts SCHEMA embeds: "before <b>" x 3, then "after <a>" x 3."""
        return [PREFIXES[0] + b for b in self.before] + [PREFIXES[1] + a for a in self.after]


def match_key(name: str) -> str:
    """``"Assemble Desktop P C"`` -> ``"assembledesktoppc"``: how names are compared."""
    return re.sub(r"[^0-9a-z]", "", name.lower())


def read_descriptors(path: Path) -> dict[Key, Descriptor]:
    """The descriptors JSON, keyed by (task, step) match keys."""
    data = expect(read_json(path), dict, path, "")
    found: dict[Key, Descriptor] = {}
    for task, steps in data.items():
        expect(steps, dict, path, task)
        for step, entry in steps.items():
            where = f"{task}.{step}"
            key = (match_key(task), match_key(step))
            if key in found:
                raise InputError(
                    path, f"same names as {found[key].task}.{found[key].step}", f"key {where!r}"
                )
            found[key] = _descriptor(path, task, step, entry, where)
    if not found:
        raise InputError(path, "no task has a step", "")
    return found


def _descriptor(path: Path, task: str, step: str, entry: Any, where: str) -> Descriptor:
    entry = expect(entry, dict, path, where)
    description = expect(entry.get("description"), str, path, f"{where}.description")
    lists = []
    for kind in ("before", "after"):
        field = f"{where}.{kind}"
        texts = expect(entry.get(kind), list, path, field)
        if len(texts) != STATES_PER_KIND:
            message = f"{len(texts)} descriptions, expected {STATES_PER_KIND}"
            raise InputError(path, message, f"key {field!r}")
        lists.append(tuple(expect(t, str, path, f"{field}[{i}]") for i, t in enumerate(texts)))
    return Descriptor(task, step, description, *lists)


def read_row_index(path: Path, rows: int) -> dict[Key, int]:
    """``action_idx`` of the index file: (task, step) match keys -> 0-based row of a features
    file with ``rows`` rows; each row named exactly once."""
    data = expect(read_json(path), dict, path, "")
    index = expect(data.get(INDEX_KEY), dict, path, INDEX_KEY)
    found: dict[Key, int] = {}
    for name, row in index.items():
        where = f"{INDEX_KEY}.{name}"
        task, sep, step = name.partition("_")
        if not sep:
            raise InputError(path, "expected '<Task name>_<step name>'", f"key {where!r}")
        row = expect(row, int, path, where)
        if not 1 <= row <= rows:
            raise InputError(
                path, f"row {row} outside 1..{rows} (the features' rows)", f"key {where!r}"
            )
        found[(match_key(task), match_key(step))] = row - 1
    if sorted(found.values()) != list(range(rows)):
        raise InputError(
            path, f"{len(found)} entries for {rows} feature rows: each row once", INDEX_KEY
        )
    return found


def read_state_features(path: Path) -> np.ndarray:
    """The embedded descriptions as float32 [R, 6, D], all finite."""
    from pipeline.files.safe_load import load_object

    if not path.is_file():
        raise InputError(path, "file not found", "features")
    data = load_object(path, unpickle_ok=False)  # plain arrays only, sizes checked
    if isinstance(data, dict):
        raise InputError(path, f"an .npz ({', '.join(data)}); expected one .npy array", "features")
    rows = 2 * STATES_PER_KIND
    if data.ndim != 3 or data.shape[1] != rows or not np.issubdtype(data.dtype, np.floating):
        raise InputError(
            path, f"expected float [A, {rows}, D], got {data.dtype} {list(data.shape)}", "features"
        )
    if data.shape[0] == 0 or data.shape[2] == 0:
        raise InputError(path, f"empty array {list(data.shape)}", "features")
    if not np.isfinite(data).all():
        bad = int(np.argwhere(~np.isfinite(data))[0][0])
        raise InputError(path, f"non-finite values (first in row {bad})", "features")
    return data.astype(np.float32)
