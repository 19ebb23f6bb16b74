"""CrossTask reader: the official ``crosstask_release`` layout.

Vocabularies ``merged`` (the PDPP family's 105 actions, the default), ``per-task`` (133) and
``schema``; splits ``pdpp``, ``plate``, ``official``, ``random`` or a file. Rows are kept in file
order. Details: docs/data.md#what-each-reader-takes, docs/design.md §2.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from pipeline.sources import _parse, peer_lists
from pipeline.sources._parse import Action, Parsed, SplitAssignment, Step, Task, Video
from pipeline.sources.base import IngestConfig, Ingested, register
from schemas import InputError

VOCABULARIES = ("merged", "per-task", "schema")
PDPP_LISTS = {"train": "crosstask_pdpp_train_list.json", "test": "crosstask_pdpp_test_list.json"}
_ANNOTATION_NAME = re.compile(r"^(\d+)_(.+)\.csv$")


def read_tasks(path: Path) -> list[tuple[Task, list[str]]]:
    """(task, step names) per record of ``tasks_primary.txt``, in file order."""
    lines = _parse.read_text(path).splitlines()
    records: list[tuple[int, list[str]]] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        if number == 1 or not lines[number - 2].strip():
            records.append((number, []))
        records[-1][1].append(line.strip())
    if not records:
        raise InputError(path, "no task records")
    tasks, seen = [], set()
    for number, record in records:
        where = f"line {number}"
        if len(record) != 5:
            raise InputError(path, f"task record has {len(record)} lines, expected 5", where)
        key, name, _url, count, step_text = record
        steps = [s.strip() for s in step_text.split(",")]
        if not _parse.is_count(count) or int(count) != len(steps):
            raise InputError(path, f"step count {count!r} but {len(steps)} steps listed", where)
        if key in seen:
            raise InputError(path, f"task {key!r} listed twice", where)
        seen.add(key)
        tasks.append((Task(key, name), steps))
    return tasks


def build_vocabulary(
    tasks: Sequence[tuple[Task, list[str]]], vocabulary: str
) -> tuple[list[Action], dict[str, int]]:
    """The actions and the map ``"<task>_<step number>"`` -> action index."""
    actions: list[Action] = []
    index_of: dict[str, int] = {}  # merge key (step name, or the task-step key) -> action
    step_map: dict[str, int] = {}
    for task_index, (task, steps) in enumerate(tasks):
        for number, name in enumerate(steps, start=1):
            key = f"{task.key}_{number}"
            merge_key = name if vocabulary == "merged" else key
            if merge_key not in index_of:
                index_of[merge_key] = len(actions)
                actions.append(Action(name, (), ()))
            i = index_of[merge_key]
            used = actions[i].task_index
            tasks_using = used if task_index in used else (*used, task_index)
            actions[i] = Action(name, tasks_using, (*actions[i].keys, key))
            step_map[key] = i
    return actions, step_map


def schema_order(
    raw: Path,
    tasks: Sequence[tuple[Task, list[str]]],
    actions: list[Action],
    step_map: dict[str, int],
) -> tuple[list[Action], dict[str, int], Path]:
    """The per-task vocabulary renumbered in SCHEMA's order; also the index file read."""
    names = [f"{tasks[a.task_index[0]][0].name}_{a.description}" for a in actions]
    order, path = peer_lists.schema_action_order(raw, names)
    renumbered = [actions[0]] * len(actions)
    for old, new in enumerate(order):
        renumbered[new] = actions[old]
    return renumbered, {key: order[i] for key, i in step_map.items()}, path


def read_annotation(
    path: Path, raw: Path, task_index: int, task_key: str, vid: str, step_map: dict[str, int]
) -> Video:
    """One ``annotations/<task>_<vid>.csv``, rows in file order."""
    steps = []
    for number, (step, start, end) in _parse.csv_rows(path, 3):
        where = f"line {number}"
        action = step_map.get(f"{task_key}_{step}")
        if action is None:
            raise InputError(path, f"unknown step number {step!r} for task {task_key}", where)
        steps.append(Step(action, *_parse.parse_segment(start, end, path, where)))
    if not steps:
        raise InputError(path, "no annotated steps")
    rel = str(path.relative_to(raw))
    return Video(vid, task_index, rel, f"{task_key}_{vid}", tuple(steps))


@register("crosstask")
class CrossTaskSource:
    """Reads ``crosstask_release`` (see the module docstring)."""

    name = "crosstask"
    drop_rule = "any_start_beyond"
    schema_rounding = "half_even"  # SCHEMA's utils.parse_annotation: int(np.round(t))

    def read(self, config: IngestConfig) -> Ingested:
        raw = Path(config.raw)
        vocabulary = self._vocabulary(config)
        tasks_file = raw / "tasks_primary.txt"
        tasks = read_tasks(tasks_file)
        actions, step_map = build_vocabulary(tasks, vocabulary)
        extra_files = []
        if vocabulary == "schema":
            actions, step_map, indices = schema_order(raw, tasks, actions, step_map)
            extra_files.append(indices)
        annotations = self._annotation_files(raw)
        task_index = {task.key: i for i, (task, _) in enumerate(tasks)}
        videos = []
        for path in tqdm(annotations, desc="crosstask annotations", unit="file", disable=None):
            match = _ANNOTATION_NAME.match(path.name)
            assert match is not None  # _annotation_files checked every name
            task_key, vid = match.groups()
            if task_key not in task_index:
                raise InputError(path, f"task {task_key} is not in {tasks_file.name}", "file name")
            videos.append(read_annotation(path, raw, task_index[task_key], task_key, vid, step_map))
        named = {
            "pdpp": self._pdpp,
            "plate": lambda v: self._plate(raw, v),
            "official": lambda v: self._official(raw, v),
        }
        assignment = _parse.resolve_split(config.split, videos, named)
        parsed = Parsed(
            tasks=[task for task, _ in tasks],
            actions=actions,
            videos=videos,
            input_files=[tasks_file, *extra_files, *annotations],
            notes=[f"vocabulary {vocabulary}: {len(actions)} actions"],
        )
        return _parse.assemble(
            parsed, assignment, self.drop_rule, schema_rounding=self.schema_rounding
        )

    @staticmethod
    def _vocabulary(config: IngestConfig) -> str:
        _parse.check_options("crosstask", config.options, known=("vocabulary",))
        vocabulary = config.options.get("vocabulary", "merged")
        if vocabulary not in VOCABULARIES:
            raise InputError("--vocabulary", f"{vocabulary!r}; expected one of {VOCABULARIES}")
        return vocabulary

    @staticmethod
    def _annotation_files(raw: Path) -> list[Path]:
        files = _parse.csv_files(raw / "annotations", "a crosstask_release")
        for path in files:
            if not _ANNOTATION_NAME.match(path.name):
                raise InputError(path, "name is not <task id>_<video id>.csv", "file name")
        return files

    @staticmethod
    def _pdpp(videos: Sequence[Video]) -> SplitAssignment:
        """PDPP's lists (``vid``, ``task``, ``length``); lengths must match the csvs."""
        by_stem = {v.feature_stem: v for v in videos}
        lists, files = {}, []
        for split, name in PDPP_LISTS.items():
            path = _parse.DATA_DIR / name
            entries = _parse.expect(_parse.read_json(path), list, path, "")
            stems = []
            for i, entry in enumerate(entries):
                entry = _parse.expect(entry, dict, path, f"[{i}]")
                stem = f"{entry.get('task')}_{entry.get('vid')}"
                video = by_stem.get(stem)
                if video is not None and len(video.steps) != entry.get("length"):
                    raise InputError(
                        video.source,
                        f"{len(video.steps)} rows, but the PDPP list says {entry.get('length')}:"
                        " not the release PDPP used; use --split random or a split file",
                    )
                stems.append(stem)
            lists[split] = stems
            files.append(path)
        listed = _parse.listed_split(lists, videos, "PDPP split lists (package data)")
        return replace(listed, files=tuple(files))

    @staticmethod
    def _plate(raw: Path, videos: Sequence[Video]) -> SplitAssignment:
        """PlaTe's lists (SCHEMA's ``dataset/crosstask``), by ``<task>_<vid>``."""
        lists, files = peer_lists.plate_lists(raw)
        listed = _parse.listed_split(lists, videos, files[0])
        return replace(listed, files=tuple(files))

    @staticmethod
    def _official(raw: Path, videos: Sequence[Video]) -> SplitAssignment:
        """``videos_val.csv`` is test, every other annotated video train."""
        path = raw / "videos_val.csv"
        by_stem = {v.feature_stem: v.video_id for v in videos}
        splits = {v.video_id: "train" for v in videos}
        for _, (task, vid, _url) in _parse.csv_rows(path, 3):
            if f"{task}_{vid}" in by_stem:  # the val list also names unannotated videos
                splits[by_stem[f"{task}_{vid}"]] = "test"
        return SplitAssignment(splits, files=(path,))
