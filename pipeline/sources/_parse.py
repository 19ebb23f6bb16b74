"""What the dataset readers share: checked file reading, split specs, and table assembly.

Every reader parses its raw files into ``Video`` records (steps in file order, no split yet),
resolves the ``--split`` spec into a ``SplitAssignment`` and hands both to ``assemble``, which
builds the four base tables of ``schemas.tables``. Parse errors raise ``schemas.InputError``
naming the file, the line or key, and the problem.
"""

from __future__ import annotations

import csv
import json
import math
import random
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from pipeline.sources.base import Ingested
from schemas import SPLITS, InputError
from schemas.tables import ACTIONS, LIST_POSITION, STEPS, TASKS, VIDEOS

DATA_DIR = Path(__file__).parent / "data"  # PDPP split lists shipped with the package
FPS = 1.0  # the released S3D features are one frame per second
# a plain decimal: digits, one optional point, an optional exponent; no "1_0", "nan", "inf"
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_INTEGER = re.compile(r"[0-9]{1,9}")


# -- reading files ------------------------------------------------------------------------
def read_text(path: Path) -> str:
    """A file's text, a leading UTF-8 BOM dropped; ``InputError`` when missing or not UTF-8."""
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not UTF-8 text (byte {exc.start})") from exc
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or type(exc).__name__})") from exc


def read_json(path: Path) -> Any:
    """Parsed JSON; ``InputError`` naming the line of a syntax error."""
    try:
        return json.loads(read_text(path))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"invalid JSON: {exc.msg}", f"line {exc.lineno}") from exc


def csv_files(folder: Path, expected: str) -> list[Path]:
    """The ``*.csv`` files of ``folder``, sorted; ``InputError`` when there are none.

    ``expected`` says what the folder should be, for the error when it is missing.
    """
    if not folder.is_dir():
        raise InputError(folder, f"directory not found (expected {expected})")
    files = sorted(p for p in folder.iterdir() if p.suffix == ".csv")
    if not files:
        raise InputError(folder, "no annotation csvs")
    return files


def check_options(reader: str, options: Mapping[str, Any], known: Sequence[str] = ()) -> None:
    """``InputError`` naming the first of ``options`` that ``reader`` does not take."""
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise InputError("--option", f"{reader} has no option {unknown[0]!r}")


def csv_rows(path: Path, width: int) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of each non-blank row, which must have exactly ``width`` fields."""
    for number, row in enumerate(csv.reader(read_text(path).splitlines()), start=1):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != width:
            raise InputError(path, f"{len(row)} fields, expected {width}", f"line {number}")
        yield number, [cell.strip() for cell in row]


def parse_number(text: object, path: Path, where: str, what: str) -> float:
    """A finite, non-negative number (a time in seconds): a JSON number or a plain decimal
    string (``float`` alone would also take ``"1_0"`` as 10, ``"nan"`` and ``"inf"``)."""
    plain = isinstance(text, str) and _DECIMAL.fullmatch(text.strip()) is not None
    if not plain and (isinstance(text, bool) or not isinstance(text, (int, float))):
        raise InputError(path, f"{what} {text!r} is not a number (a plain decimal)", where)
    value = float(text)  # type: ignore[arg-type]
    if not math.isfinite(value) or value < 0:
        raise InputError(path, f"{what} {text!r} must be a finite number >= 0", where)
    return value


def is_count(text: str) -> bool:
    """``text`` is 1 to 9 ASCII digits (``str.isdigit`` also takes "²" and other scripts)."""
    return _INTEGER.fullmatch(text) is not None


def parse_segment(start: object, end: object, path: Path, where: str) -> tuple[float, float]:
    """(start, end) in seconds with ``end >= start``."""
    s = parse_number(start, path, where, "start")
    e = parse_number(end, path, where, "end")
    if e < s:
        raise InputError(path, f"end {e:g} is before start {s:g}", where)
    return s, e


def expect(value: Any, kind: type | tuple[type, ...], path: Path, key: str) -> Any:
    """``value`` if it has JSON type ``kind``; else an error naming the key."""
    if isinstance(value, bool) or not isinstance(value, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise InputError(path, f"expected {names}, got {type(value).__name__}", f"key {key!r}")
    return value


# -- parsed records -----------------------------------------------------------------------
@dataclass(frozen=True)
class Step:
    action_index: int
    start_s: float
    end_s: float


@dataclass(frozen=True)
class Video:
    """One annotated video, steps in file order."""

    video_id: str
    task_index: int
    source: str  # the annotation file, relative to --raw
    feature_stem: str  # released feature file stem
    steps: tuple[Step, ...]
    duration_s: float | None = None


@dataclass(frozen=True)
class Action:
    description: str
    task_index: tuple[int, ...]  # tasks that use it
    keys: tuple[str, ...]  # native step keys


@dataclass(frozen=True)
class Task:
    key: str
    name: str


# -- splits -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SplitAssignment:
    """video id -> split, with the files it was read from and anything worth telling."""

    splits: Mapping[str, str]
    files: tuple[Path, ...] = ()
    notes: tuple[str, ...] = ()
    # video id -> position in the published list that assigned it (videos.list_position)
    positions: Mapping[str, int] = field(default_factory=dict)


NamedSplit = Callable[[Sequence[Video]], SplitAssignment]
RANDOM_DEFAULTS = (0.7, 0)  # fraction of each task's videos in train, seed


def resolve_split(
    spec: str, videos: Sequence[Video], named: Mapping[str, NamedSplit]
) -> SplitAssignment:
    """Resolve ``--split``: a reader's named split, ``random[:FRAC[:SEED]]``, or a file."""
    if spec in named:
        return named[spec](videos)
    if spec == "random" or spec.startswith("random:"):
        frac, seed = parse_random(spec)
        return random_split(videos, frac, seed)
    if Path(spec).is_file():
        return split_file(Path(spec), videos)
    choices = ", ".join([*named, "random[:FRAC[:SEED]]", "a file of video ids"])
    raise InputError("--split", f"unknown split {spec!r}; expected {choices}")


def parse_random(spec: str) -> tuple[float, int]:
    """``random:0.7:3`` -> (0.7, 3); the fraction goes to train, per task."""
    parts = spec.split(":")[1:]
    if len(parts) > 2:
        raise InputError("--split", f"{spec!r}: expected random[:FRAC[:SEED]]")
    frac, seed = RANDOM_DEFAULTS
    try:
        if parts and parts[0]:
            frac = float(parts[0])
        if len(parts) == 2:
            seed = int(parts[1])
    except ValueError:
        raise InputError("--split", f"{spec!r}: FRAC must be a number, SEED an integer") from None
    if not 0.0 < frac < 1.0:
        raise InputError("--split", f"{spec!r}: FRAC must lie strictly between 0 and 1")
    return frac, seed


def random_split(videos: Sequence[Video], frac: float, seed: int) -> SplitAssignment:
    """Per task, shuffle the sorted ids with ``random.Random(seed)``; the first part is train.

    Stratifying by task keeps every task in both splits; a task with two or more videos
    always gets at least one of each, so tiny simulated datasets split sensibly too.
    """
    rng = random.Random(seed)
    by_task: dict[int, list[str]] = {}
    for video in videos:
        by_task.setdefault(video.task_index, []).append(video.video_id)
    splits = {}
    for task in sorted(by_task):
        ids = sorted(by_task[task])
        rng.shuffle(ids)
        n_train = round(frac * len(ids))
        if len(ids) >= 2:
            n_train = min(max(n_train, 1), len(ids) - 1)
        splits.update({vid: "train" if i < n_train else "test" for i, vid in enumerate(ids)})
    return SplitAssignment(splits)


def split_file(path: Path, videos: Sequence[Video]) -> SplitAssignment:
    """A text file, one ``VIDEO_ID`` or ``VIDEO_ID,SPLIT`` per line (``#`` starts a comment).

    A bare id means test (like CrossTask's ``videos_val.csv``); unlisted videos are train.
    An id may be the video id or the feature stem.
    """
    lookup = {v.feature_stem: v.video_id for v in videos} | {v.video_id: v.video_id for v in videos}
    splits = {v.video_id: "train" for v in videos}
    for number, line in enumerate(read_text(path).splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        name, _, split = (part.strip() for part in text.partition(","))
        split = split or "test"
        if split not in SPLITS:
            raise InputError(path, f"unknown split {split!r} (expected {SPLITS})", f"line {number}")
        if name not in lookup:
            raise InputError(path, f"video {name!r} is not in the annotations", f"line {number}")
        splits[lookup[name]] = split
    return SplitAssignment(splits, files=(path,))


def listed_split(
    lists: Mapping[str, Sequence[str]], videos: Sequence[Video], origin: Path | str
) -> SplitAssignment:
    """Split from published lists (split -> ids or feature stems); unlisted videos go to val.

    Every listed video must be annotated: a list that names unknown videos belongs to another
    release (a simulated one, say), and silently splitting by it would be wrong.
    """
    lookup = {v.feature_stem: v.video_id for v in videos} | {v.video_id: v.video_id for v in videos}
    splits: dict[str, str] = {}
    positions: dict[str, int] = {}
    for split, names in lists.items():
        missing = [name for name in names if name not in lookup]
        if missing:
            raise InputError(
                origin,
                f"{len(missing)} listed videos are not in the annotations (first: {missing[0]!r});"
                " this split fits only the official release: use --split random or a split file",
                split,
            )
        splits.update({lookup[name]: split for name in names})
        for i, name in enumerate(names):
            positions.setdefault(lookup[name], i)  # a list naming a video twice: its first
    unlisted = sorted(v.video_id for v in videos if v.video_id not in splits)
    notes: tuple[str, ...] = ()
    if unlisted:
        splits.update({vid: "val" for vid in unlisted})
        notes = (
            f"{len(unlisted)} annotated videos are in no published split list; "
            f"they are kept with split 'val': {', '.join(unlisted)}",
        )
    return SplitAssignment(splits, notes=notes, positions=positions)


# -- tables -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Parsed:
    """Everything a reader parsed, before it becomes tables."""

    tasks: Sequence[Task]
    actions: Sequence[Action]
    videos: Sequence[Video]
    input_files: Sequence[Path]
    notes: Sequence[str] = field(default_factory=tuple)


def assemble(
    parsed: Parsed,
    assignment: SplitAssignment,
    drop_rule: str,
    fps: float = FPS,
    schema_rounding: str = "truncate",
) -> Ingested:
    """The four base tables; videos sorted by (task, id), steps in file order per video.

    ``fps`` is the feature frame rate (S3D's one per second by default).
    """
    videos = sorted(parsed.videos, key=lambda v: (v.task_index, v.video_id))
    _check_unique(videos)
    tasks = pa.table(
        {
            "task_index": list(range(len(parsed.tasks))),
            "task_key": [t.key for t in parsed.tasks],
            "name": [t.name for t in parsed.tasks],
        },
        schema=TASKS,
    )
    actions = pa.table(
        {
            "action_index": list(range(len(parsed.actions))),
            "description": [a.description for a in parsed.actions],
            "task_index": [list(a.task_index) for a in parsed.actions],
            "keys": [list(a.keys) for a in parsed.actions],
        },
        schema=ACTIONS,
    )
    return Ingested(
        tasks=tasks,
        actions=actions,
        videos=_videos_table(videos, assignment, fps),
        steps=_steps_table(videos),
        input_files=tuple(dict.fromkeys([*parsed.input_files, *assignment.files])),
        notes=(*parsed.notes, *assignment.notes),
        drop_rule=drop_rule,
        schema_rounding=schema_rounding,
    )


def _check_unique(videos: Sequence[Video]) -> None:
    seen: dict[str, str] = {}
    for video in videos:
        if video.video_id in seen:
            raise InputError(
                video.source, f"video {video.video_id!r} also annotated in {seen[video.video_id]}"
            )
        seen[video.video_id] = video.source


def _videos_table(videos: Sequence[Video], assignment: SplitAssignment, fps: float) -> pa.Table:
    return pa.table(
        {
            "video_id": [v.video_id for v in videos],
            "task_index": [v.task_index for v in videos],
            "split": [assignment.splits[v.video_id] for v in videos],
            "n_frames": pa.nulls(len(videos), pa.int32()),
            "fps": [fps] * len(videos),
            "duration_s": [v.duration_s for v in videos],
            "source": [v.source for v in videos],
            "feature_stem": [v.feature_stem for v in videos],
            LIST_POSITION.name: [assignment.positions.get(v.video_id) for v in videos],
        },
        schema=VIDEOS.append(LIST_POSITION),
    )


def _steps_table(videos: Sequence[Video]) -> pa.Table:
    rows = [(v.video_id, i, s) for v in videos for i, s in enumerate(v.steps)]
    return pa.table(
        {
            "video_id": [r[0] for r in rows],
            "order": [r[1] for r in rows],
            "action_index": [r[2].action_index for r in rows],
            "start_s": [r[2].start_s for r in rows],
            "end_s": [r[2].end_s for r in rows],
        },
        schema=STEPS,
    )
