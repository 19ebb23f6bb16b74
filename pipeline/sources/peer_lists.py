"""The peers' own split lists and index files, read where ``clad-data fetch`` puts them.

SCHEMA (``WenliangGuo/SCHEMA``) trains and tests on lists of its own, not PDPP's: for CrossTask
PlaTe's ``dataset/crosstask/cross_task_data_{False,True}.json`` (train / test; 2,200 / 340
videos), for COIN ``dataset/coin/coin_{train,valid}.json``, for NIV
``dataset/niv/niv_{train,valid}.json``; and it numbers CrossTask's 133 task-steps in the order of
``data/crosstask_idices.json`` (``action_idx``: "<task name>_<step name>" -> 1-based id). The
source registry's ``schema`` entry holds them at a pinned commit: ``clad-data fetch schema
--to DIR`` puts them in ``DIR/schema/``, beside the datasets' folders. A reader looks for each
in ``--raw``, its parent, and the ``schema`` folder beside either (``beside``), so the usual
layout needs no option and a hand-made one can keep the files next to the annotations.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pipeline.sources import _parse
from schemas import InputError

PLATE_LISTS = {"train": "cross_task_data_False.json", "test": "cross_task_data_True.json"}
SCHEMA_INDICES = "crosstask_idices.json"  # SCHEMA's spelling
SCHEMA_NIV_LISTS = {"train": "niv_train.json", "test": "niv_valid.json"}
SCHEMA_COIN_LISTS = {"train": "coin_train.json", "test": "coin_valid.json"}
FETCHED = "schema"  # the registry entry, and the folder ``clad-data fetch schema`` fills


def beside(raw: Path, name: str, needed_by: str) -> Path:
    """``name`` in ``raw``, its parent, or the ``schema`` folder beside either, first found."""
    folder = raw if raw.is_dir() else raw.parent
    places = (folder, folder.parent, folder.parent / FETCHED, folder.parent.parent / FETCHED)
    for place in places:
        if (place / name).is_file():
            return place / name
    raise InputError(
        folder,
        f"{needed_by} needs {name} here, in the parent folder or in a {FETCHED}/ folder "
        f"beside them (clad-data fetch {FETCHED} --to DIR puts it in DIR/{FETCHED}/)",
        name,
    )


def plate_lists(raw: Path) -> tuple[dict[str, list[str]], list[Path]]:
    """PlaTe's CrossTask lists as split -> ``<task>_<vid>`` stems, in list order."""
    lists, files = {}, []
    for split, name in PLATE_LISTS.items():
        path = beside(raw, name, "--split plate")
        entries = _parse.expect(_parse.read_json(path), list, path, "")
        stems = []
        for i, entry in enumerate(entries):
            entry = _parse.expect(entry, dict, path, f"[{i}]")
            ident = _parse.expect(entry.get("id"), dict, path, f"[{i}].id")
            vid = _parse.expect(ident.get("vid"), str, path, f"[{i}].id.vid")
            task = _parse.expect(ident.get("task"), str, path, f"[{i}].id.task")
            stems.append(f"{task}_{vid}")
        lists[split] = stems
        files.append(path)
    return lists, files


def schema_action_order(raw: Path, names: Sequence[str]) -> tuple[list[int], Path]:
    """SCHEMA's 0-based id of each of ``names`` ("<task name>_<step name>", one per task-step,
    in our order), from ``crosstask_idices.json``; the ids must be a permutation."""
    path = beside(raw, SCHEMA_INDICES, "--vocabulary schema")
    data = _parse.expect(_parse.read_json(path), dict, path, "")
    index = _parse.expect(data.get("action_idx"), dict, path, "action_idx")
    order = []
    for name in names:
        value = index.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(path, f"no 1-based id for task-step {name!r}", f"action_idx.{name}")
        order.append(value - 1)
    if sorted(order) != list(range(len(names))) or len(index) != len(names):
        raise InputError(
            path, f"ids are not 1..{len(names)}, one per task-step of the release", "action_idx"
        )
    return order, path


def schema_niv_lists(raw: Path) -> tuple[dict[str, list[str]], list[Path]]:
    """SCHEMA's NIV lists as split -> ``<task>_<NNNN>`` names, in list order (its
    ``niv_{train,valid}.json`` map each name to the video's steps; only the names are used)."""
    lists, files = {}, []
    for split, name in SCHEMA_NIV_LISTS.items():
        path = beside(raw, name, "--split schema")
        lists[split] = list(_parse.expect(_parse.read_json(path), dict, path, ""))
        files.append(path)
    return lists, files
