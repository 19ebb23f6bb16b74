"""COIN reader: the official ``COIN.json`` or PDPP's list-of-records split files.

Splits ``pdpp`` and ``schema`` read their own lists; the others read ``COIN.json`` when present.
Task and action indices stay COIN's own: an unused one keeps a row with an empty name, and one
outside COIN's taxonomy is an error. Details: docs/data.md#what-each-reader-takes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.sources import _parse, peer_lists
from pipeline.sources._parse import Action, Parsed, SplitAssignment, Step, Task, Video
from pipeline.sources.base import IngestConfig, Ingested, register
from schemas import InputError

PDPP_FILES = {"train": "coin_train_70.json", "test": "coin_test_30.json"}
N_TASKS = 180  # COIN's taxonomy: 180 tasks (recipe_type 0..179) ...
N_ACTIONS = 778  # ... and 778 steps (id 1..778)
SUBSETS = {"training": "train", "testing": "test"}


@dataclass(frozen=True)
class Record:
    """One parsed COIN video record."""

    video: Video
    task_name: str
    labels: tuple[tuple[int, str], ...]  # (action index, label) per annotation
    subset: object  # the raw ``subset`` value, checked only by the official split
    path: Path


def parse_record(vid: str, record: Any, path: Path, source: str) -> Record:
    """A ``COIN.json`` video record; errors name the key path inside the file."""
    record = _parse.expect(record, dict, path, vid)
    for name in ("recipe_type", "class", "annotation"):
        if name not in record:
            raise InputError(path, "missing key", f"key '{vid}.{name}'")
    task = _parse.expect(record["recipe_type"], int, path, f"{vid}.recipe_type")
    if not 0 <= task < N_TASKS:
        raise InputError(
            path,
            f"recipe_type {task} is outside COIN's 0..{N_TASKS - 1}",
            f"key '{vid}.recipe_type'",
        )
    name = _parse.expect(record["class"], str, path, f"{vid}.class")
    annotation = _parse.expect(record["annotation"], list, path, f"{vid}.annotation")
    if not annotation:
        raise InputError(path, "no annotated steps", f"key '{vid}.annotation'")
    steps, labels = [], []
    for i, segment in enumerate(annotation):
        key = f"{vid}.annotation[{i}]"
        action, label, start, end = _parse_segment(segment, path, key)
        steps.append(Step(action, start, end))
        labels.append((action, label))
    duration = record.get("duration")
    if duration is not None:
        duration = _parse.parse_number(duration, path, f"key '{vid}.duration'", "duration")
    video = Video(vid, task, source, f"{name}_{task}_{vid}", tuple(steps), duration)
    return Record(video, name, tuple(labels), record.get("subset"), path)


def _parse_segment(segment: Any, path: Path, key: str) -> tuple[int, str, float, float]:
    segment = _parse.expect(segment, dict, path, key)
    for name in ("id", "segment", "label"):
        if name not in segment:
            raise InputError(path, "missing key", f"key '{key}.{name}'")
    text = str(segment["id"])
    if isinstance(segment["id"], bool) or not _parse.is_count(text) or int(text) < 1:
        raise InputError(
            path, f"step id {segment['id']!r} is not an integer >= 1", f"key '{key}.id'"
        )
    if int(text) > N_ACTIONS:
        raise InputError(
            path,
            f"step id {text} is outside COIN's {N_ACTIONS} steps (1..{N_ACTIONS})",
            f"key '{key}.id'",
        )
    times = _parse.expect(segment["segment"], list, path, f"{key}.segment")
    if len(times) != 2:
        raise InputError(
            path, f"{len(times)} values, expected [start, end]", f"key '{key}.segment'"
        )
    label = _parse.expect(segment["label"], str, path, f"{key}.label")
    start, end = _parse.parse_segment(times[0], times[1], path, f"key '{key}.segment'")
    return int(text) - 1, label, start, end


def read_database(path: Path, root: Path) -> list[Record]:
    """Records of ``COIN.json`` (``{"database": ...}``) or of a PDPP list file."""
    data = _parse.read_json(path)
    source = str(path.relative_to(root))
    if isinstance(data, dict):
        if "database" not in data:
            raise InputError(path, "expected {'database': {video id: record}}", "key 'database'")
        database = _parse.expect(data["database"], dict, path, "database")
        return [parse_record(vid, rec, path, source) for vid, rec in database.items()]
    entries = _parse.expect(data, list, path, "")
    records = []
    for i, entry in enumerate(entries):
        entry = _parse.expect(entry, dict, path, f"[{i}]")
        if len(entry) != 1:
            raise InputError(path, f"{len(entry)} keys, expected one {{vid: record}}", f"[{i}]")
        ((vid, record),) = entry.items()
        records.append(parse_record(vid, record, path, source))
    return records


def build_catalog(records: Sequence[Record]) -> tuple[list[Task], list[Action], list[str]]:
    """Tasks and actions indexed as COIN numbers them, plus notes on unused indices."""
    names: dict[int, str] = {}
    labels: dict[int, str] = {}
    used: dict[int, set[int]] = {}
    for record in records:
        task = record.video.task_index
        if names.setdefault(task, record.task_name) != record.task_name:
            key = f"key '{record.video.video_id}.class'"
            raise InputError(record.path, f"task {task} is also named {names[task]!r}", key)
        for action, label in record.labels:
            if labels.setdefault(action, label) != label:
                key = f"key '{record.video.video_id}.annotation'"
                raise InputError(
                    record.path, f"step id {action + 1} is also {labels[action]!r}", key
                )
            used.setdefault(action, set()).add(task)
    tasks = [Task(str(i), names.get(i, "")) for i in range(max(names) + 1)]
    actions = [
        Action(labels.get(i, ""), tuple(sorted(used.get(i, ()))), (str(i + 1),))
        for i in range(max(labels) + 1)
    ]
    notes = []
    if missing := [i for i in range(len(tasks)) if i not in names]:
        notes.append(f"tasks with no video (empty name): {missing}")
    if missing := [i for i in range(len(actions)) if i not in labels]:
        notes.append(f"actions with no annotation (empty description): {missing}")
    return tasks, actions, notes


@register("coin")
class CoinSource:
    """Reads COIN (see the module docstring)."""

    name = "coin"
    drop_rule = "last_end_beyond"

    def read(self, config: IngestConfig) -> Ingested:
        _parse.check_options("coin", config.options)
        raw = Path(config.raw)
        root = raw if raw.is_dir() else raw.parent
        if config.split == "pdpp":
            files = self._pdpp_files(raw)
        elif config.split == "schema":
            names = peer_lists.SCHEMA_COIN_LISTS.values()
            files = [peer_lists.beside(raw, name, "--split schema") for name in names]
        else:
            files = self._database_files(raw)
        records = [record for path in files for record in read_database(path, root)]
        if not records:
            raise InputError(files[0] if len(files) == 1 else root, "no video records")
        tasks, actions, notes = build_catalog(records)
        subsets = {r.video.video_id: r for r in records}
        named = {
            "pdpp": lambda videos: self._listed_split(records, PDPP_FILES),
            "schema": lambda videos: self._listed_split(records, peer_lists.SCHEMA_COIN_LISTS),
            "official": lambda videos: self._official(videos, subsets),
            "subset": lambda videos: self._official(videos, subsets),
        }
        videos = [r.video for r in records]
        assignment = _parse.resolve_split(config.split, videos, named)
        parsed = Parsed(tasks, actions, videos, files, notes)
        return _parse.assemble(parsed, assignment, self.drop_rule)

    @staticmethod
    def _pdpp_files(raw: Path) -> list[Path]:
        for folder in (raw / "pdpp_split", raw):
            if (folder / PDPP_FILES["train"]).is_file():
                return [folder / name for name in PDPP_FILES.values()]
        where = raw if raw.is_dir() else raw.parent
        raise InputError(
            where, f"--split pdpp needs pdpp_split/{' and '.join(PDPP_FILES.values())}"
        )

    @classmethod
    def _database_files(cls, raw: Path) -> list[Path]:
        if raw.is_file():
            return [raw]
        if not raw.is_dir():
            raise InputError(raw, "not found (expected COIN.json or a directory holding it)")
        if (raw / "COIN.json").is_file():
            return [raw / "COIN.json"]
        try:
            return cls._pdpp_files(raw)
        except InputError:
            raise InputError(raw, "no COIN.json and no PDPP split files here") from None

    @staticmethod
    def _listed_split(records: Sequence[Record], files: dict[str, str]) -> SplitAssignment:
        """Each video's split is the list file (split -> name) it came from; its position,
        its place there."""
        split_of = {name: split for split, name in files.items()}
        splits = {r.video.video_id: split_of[r.path.name] for r in records}
        positions: dict[str, int] = {}
        for name in files.values():
            listed = [r.video.video_id for r in records if r.path.name == name]
            positions.update({vid: i for i, vid in enumerate(listed)})
        return SplitAssignment(splits, positions=positions)

    @staticmethod
    def _official(videos: Sequence[Video], records: dict[str, Record]) -> SplitAssignment:
        splits = {}
        for video in videos:
            record = records[video.video_id]
            if not isinstance(record.subset, str) or record.subset not in SUBSETS:
                key = f"key '{video.video_id}.subset'"
                raise InputError(
                    record.path, f"subset {record.subset!r}, expected {tuple(SUBSETS)}", key
                )
            splits[video.video_id] = SUBSETS[record.subset]
        return SplitAssignment(splits)
