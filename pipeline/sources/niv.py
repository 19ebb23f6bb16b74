"""NIV reader: one csv per video plus the task step list (``niv_task.json``).

The csv rows are not time-sorted and are kept in file order; step names match the task's list
case-insensitively. Splits ``pdpp`` and ``schema`` read the peers' lists.
Details: docs/data.md#what-each-reader-takes, docs/design.md §2.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from pipeline.sources import _parse, peer_lists
from pipeline.sources._parse import Action, Parsed, SplitAssignment, Step, Task, Video
from pipeline.sources.base import IngestConfig, Ingested, register
from schemas import InputError

TASK_PREFIXES = ("changing_tire", "coffee", "cpr", "jump_car", "repot")
PDPP_FILES = {"train": "train70.json", "test": "test30.json"}
_CSV_NAME = re.compile(r"^(.+)_(\d+)\.csv$")


def read_task_steps(path: Path) -> list[tuple[Task, list[str]]]:
    """(task, step names) in file order, paired with ``TASK_PREFIXES``."""
    data = _parse.expect(_parse.read_json(path), dict, path, "")
    if len(data) != len(TASK_PREFIXES):
        raise InputError(path, f"{len(data)} tasks, expected {len(TASK_PREFIXES)}", "")
    tasks = []
    for prefix, (name, steps) in zip(TASK_PREFIXES, data.items(), strict=True):
        steps = _parse.expect(steps, list, path, name)
        if not steps:
            raise InputError(path, "no steps", f"key {name!r}")
        for i, step in enumerate(steps):
            _parse.expect(step, str, path, f"{name}[{i}]")
        tasks.append((Task(prefix, name), steps))
    return tasks


def read_csv(path: Path, raw: Path, task_index: int, steps: dict[str, int]) -> Video:
    """One ``csvs/<task>_<NNNN>.csv``; ``steps`` maps a lower-case step name to an action."""
    rows = []
    for number, (name, start, end) in _parse.csv_rows(path, 3):
        where = f"line {number}"
        action = steps.get(name.lower())
        if action is None:
            raise InputError(
                path, f"unknown step {name!r} for task {TASK_PREFIXES[task_index]}", where
            )
        rows.append(Step(action, *_parse.parse_segment(start, end, path, where)))
    if not rows:
        raise InputError(path, "no annotated steps")
    rel = str(path.relative_to(raw))
    return Video(path.stem, task_index, rel, path.stem, tuple(rows))


@register("niv")
class NivSource:
    """Reads NIV (see the module docstring)."""

    name = "niv"
    drop_rule = "none"

    def read(self, config: IngestConfig) -> Ingested:
        _parse.check_options("niv", config.options)
        raw = Path(config.raw)
        task_file = raw / "niv_task.json"
        tasks = read_task_steps(task_file)
        actions: list[Action] = []
        step_maps: list[dict[str, int]] = []  # per task: step name, lower case -> action
        for task_index, (task, steps) in enumerate(tasks):
            step_maps.append({})
            for number, step in enumerate(steps, start=1):
                step_maps[-1][step.lower()] = len(actions)
                actions.append(Action(step, (task_index,), (f"{task.key}_{number}",)))
        csvs = self._csv_files(raw)
        videos = []
        for path in csvs:
            match = _CSV_NAME.match(path.name)
            assert match is not None  # _csv_files checked every name
            task_index = TASK_PREFIXES.index(match.group(1))
            videos.append(read_csv(path, raw, task_index, step_maps[task_index]))
        named = {"pdpp": lambda v: self._pdpp(raw, v), "schema": lambda v: self._schema(raw, v)}
        assignment = _parse.resolve_split(config.split, videos, named)
        parsed = Parsed([task for task, _ in tasks], actions, videos, [task_file, *csvs])
        return _parse.assemble(parsed, assignment, self.drop_rule)

    @staticmethod
    def _csv_files(raw: Path) -> list[Path]:
        """``csvs/*.csv``, or the csvs beside ``niv_task.json`` (as ``fetch niv`` places them)."""
        folder = raw / "csvs" if (raw / "csvs").is_dir() else raw
        files = _parse.csv_files(folder, "NIV's csvs/")
        for path in files:
            match = _CSV_NAME.match(path.name)
            if not match or match.group(1) not in TASK_PREFIXES:
                raise InputError(
                    path, f"name is not <task>_<NNNN>.csv with task in {TASK_PREFIXES}", "file name"
                )
        return files

    @staticmethod
    def _schema(raw: Path, videos: Sequence[Video]) -> SplitAssignment:
        """SCHEMA's ``niv_{train,valid}.json`` (train / test), by video name."""
        lists, files = peer_lists.schema_niv_lists(raw)
        listed = _parse.listed_split(lists, videos, files[0])
        return replace(listed, files=tuple(files))

    @staticmethod
    def _pdpp(raw: Path, videos: Sequence[Video]) -> SplitAssignment:
        """PDPP's lists; each entry's ``task_id`` must agree with the file prefix."""
        folder = raw / "pdpp_split"
        packaged = not all((folder / name).is_file() for name in PDPP_FILES.values())
        task_of = {v.video_id: v.task_index for v in videos}
        lists, files = {}, []
        for split, name in PDPP_FILES.items():
            path = _parse.DATA_DIR / f"niv_pdpp_{name}" if packaged else folder / name
            entries = _parse.expect(_parse.read_json(path), list, path, "")
            stems = []
            for i, entry in enumerate(entries):
                entry = _parse.expect(entry, dict, path, f"[{i}]")
                feature = _parse.expect(entry.get("feature"), str, path, f"[{i}].feature")
                stem = Path(feature).stem
                task = entry.get("task_id")
                if stem in task_of and task != task_of[stem]:
                    raise InputError(
                        path,
                        f"task_id {task!r} but {stem} is task {task_of[stem]}",
                        f"key '[{i}].task_id'",
                    )
                stems.append(stem)
            lists[split] = stems
            files.append(path)
        listed = _parse.listed_split(lists, videos, files[0].parent)
        return replace(listed, files=tuple(files))
