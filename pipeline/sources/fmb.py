"""FMB reader: raw Functional Manipulation Benchmark episodes, one ``.npy`` dict per episode.

The task is the episode's folder, the steps the run-length encoding of its ``primitive`` stream
(10 Hz), the actions its primitives (or primitive and object).
Details: docs/data.md#fmb-robot-episodes.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sources import _parse
from pipeline.sources._parse import Action, Parsed, Step, Task, Video
from pipeline.sources.base import IngestConfig, Ingested, register
from schemas import InputError

HZ = 10.0  # FMB control and camera rate: one feature frame per timestep
METADATA = _parse.DATA_DIR / "fmb_metadata.json"
VOCABULARIES = ("primitive", "primitive_object")
_BOARD = re.compile(r"board_?(\d+)$")


@dataclass(frozen=True)
class Run:
    """A maximal run of one primitive: timesteps ``first..last`` inclusive."""

    primitive: str
    first: int
    last: int


def primitive_runs(primitives: Sequence[str]) -> list[Run]:
    """Run-length encode a per-timestep primitive stream (neighbours alike merge)."""
    runs: list[Run] = []
    for t, name in enumerate(primitives):
        if runs and runs[-1].primitive == name:
            runs[-1] = Run(name, runs[-1].first, t)
        else:
            runs.append(Run(name, t, t))
    return runs


@dataclass(frozen=True)
class Episode:
    """What the reader keeps of one episode file."""

    rel: Path  # relative to --raw
    kind: str  # episode type (the task key)
    runs: tuple[Run, ...]
    n_steps: int  # timesteps T
    obj: str | None  # the object's name, None when unknown


def read_metadata() -> dict[str, Any]:
    return _parse.read_json(METADATA)


def episode_type(rel: Path, raw: Path) -> str:
    return rel.parent.as_posix() if rel.parent != Path(".") else raw.resolve().name


def read_episode(path: Path, raw: Path, meta: dict[str, Any]) -> Episode:
    """Parse one episode's ``primitive`` stream and ``object_info``."""
    from pipeline.files.safe_load import load_object

    data = load_object(path)
    if not isinstance(data, dict):
        raise InputError(path, f"expected a dict episode, found {type(data).__name__}")
    if "primitive" not in data:
        raise InputError(
            path, f"no 'primitive' among keys {sorted(map(str, data))[:8]}", "primitive"
        )
    primitives = [_text(p, path, "primitive") for p in _flat(data["primitive"])]
    known = meta["all_primitive_strings_seen_by_builder"]
    for t, name in enumerate(primitives):
        if name not in known:
            raise InputError(path, f"unknown primitive {name!r} at timestep {t}", "primitive")
    if not primitives:
        raise InputError(path, "no timesteps", "primitive")
    rel = path.relative_to(raw)
    kind = episode_type(rel, raw)
    obj = object_name(data.get("object_info"), kind, meta, path)
    return Episode(rel, kind, tuple(primitive_runs(primitives)), len(primitives), obj)


def _flat(value: Any) -> list[Any]:
    """A stream or scalar as a flat list (a dict or other non-array value is one item)."""
    if isinstance(value, (list, tuple, np.ndarray)):
        try:
            return np.asarray(value).reshape(-1).tolist()
        except ValueError:  # ragged nested lists
            return list(value)
    return [value]


def _text(value: Any, path: Path, field: str) -> str:
    if isinstance(value, bytes):
        try:
            return value.decode()
        except UnicodeDecodeError:
            raise InputError(path, f"{value[:20]!r} is not UTF-8 text", field) from None
    return str(value).strip()


def object_name(info: Any, kind: str, meta: dict[str, Any], path: Path) -> str | None:
    """The object's name from ``object_info["shape"]``: board episodes use their board's ids."""
    if not isinstance(info, dict) or "shape" not in info or not _flat(info["shape"]):
        return None
    shape = _text(_flat(info["shape"])[0], path, "object_info")
    board = _BOARD.search(kind)
    table = meta.get(f"board{board.group(1)}_object_ids", {}) if board else {}
    table = table or meta["object_ids_single_object"]
    if shape in table:
        return table[shape]
    return None if shape.isdigit() or not shape else shape


def describe(primitive: str, obj: str | None, meta: dict[str, Any]) -> str:
    """The primitive's language template, with the object or, unknown, without it."""
    template = meta["primitive_language_templates"][primitive]
    return template.format(object=obj) if obj else template.replace("{object} ", "")


ActionKey = tuple[str, str | None]  # (primitive, object or None)


def templated(meta: dict[str, Any]) -> set[str]:
    """The primitives whose template names the object."""
    return {p for p, t in meta["primitive_language_templates"].items() if "{object}" in t}


def action_key(primitive: str, obj: str | None, vocabulary: str, with_object: set[str]):
    """The vocabulary entry of a run: the object counts only for ``primitive_object``."""
    keep = vocabulary == "primitive_object" and primitive in with_object
    return (primitive, obj if keep else None)


def build_actions(
    episodes: Sequence[Episode], tasks: dict[str, int], vocabulary: str, meta: dict[str, Any]
) -> tuple[list[Action], dict[ActionKey, int]]:
    """The action list and the map from ``action_key`` to action index."""
    order = meta["all_primitive_strings_seen_by_builder"]
    with_object = templated(meta)
    users: dict[ActionKey, set[int]] = {}
    objects: dict[str, set[str | None]] = {p: set() for p in order}  # objects each one meets
    for ep in episodes:
        for run in ep.runs:
            key = action_key(run.primitive, ep.obj, vocabulary, with_object)
            users.setdefault(key, set()).add(tasks[ep.kind])
            objects[run.primitive].add(ep.obj)
    keys: list[ActionKey]
    if vocabulary == "primitive":
        keys = [(p, None) for p in order]  # all 7, seen or not: the paper's vocabulary
    else:
        keys = sorted(users, key=lambda k: (order.index(k[0]), k[1] or ""))
    actions = []
    for primitive, obj in keys:
        if obj is None and len(objects[primitive]) == 1:
            obj = next(iter(objects[primitive]))  # one object throughout: it is known
        name = primitive if vocabulary == "primitive" or obj is None else f"{primitive}:{obj}"
        used = tuple(sorted(users.get((primitive, obj if vocabulary != "primitive" else None), ())))
        actions.append(Action(describe(primitive, obj, meta), used, (name,)))
    return actions, {k: i for i, k in enumerate(keys)}


def task_name(kind: str, meta: dict[str, Any]) -> str:
    templates = meta["episode_instruction_templates"]
    template = templates.get(_BOARD.sub("board_N", kind)) or templates.get(kind)
    return template.replace("{object} ", "") if template else kind


def episode_video(ep: Episode, task_index: int, actions: dict, vocabulary: str, meta) -> Video:
    """One episode as a video record: a step per primitive run, times in seconds."""
    with_object = templated(meta)
    steps = tuple(
        Step(actions[action_key(r.primitive, ep.obj, vocabulary, with_object)],
             r.first / HZ, r.last / HZ)
        for r in ep.runs
    )  # fmt: skip
    video_id = ep.rel.with_suffix("").as_posix().replace("/", "__")
    return Video(video_id, task_index, ep.rel.as_posix(), video_id, steps, ep.n_steps / HZ)


@register("fmb")
class FmbSource:
    """Reads FMB episodes (see the module docstring)."""

    name = "fmb"
    drop_rule = "none"

    def read(self, config: IngestConfig) -> Ingested:
        vocabulary = _vocabulary(config.options)
        raw = Path(config.raw)
        paths = sorted(raw.rglob("*.npy")) if raw.is_dir() else []
        if not paths:
            raise InputError(raw, "no episode .npy files under this directory", "--raw")
        meta = read_metadata()
        episodes = [read_episode(p, raw, meta) for p in _progress(paths)]
        kinds = sorted({ep.kind for ep in episodes})
        task_index = {kind: i for i, kind in enumerate(kinds)}
        actions, action_index = build_actions(episodes, task_index, vocabulary, meta)
        videos = [
            episode_video(ep, task_index[ep.kind], action_index, vocabulary, meta)
            for ep in episodes
        ]
        paper = lambda vs: _parse.random_split(vs, 0.7, 0)  # noqa: E731
        assignment = _parse.resolve_split(config.split, videos, {"pdpp": paper, "paper": paper})
        parsed = Parsed(
            tasks=[Task(kind, task_name(kind, meta)) for kind in kinds],
            actions=actions,
            videos=videos,
            input_files=paths,
            notes=(f"{len(episodes)} episodes, {sum(e.n_steps for e in episodes)} timesteps",),
        )
        return _parse.assemble(parsed, assignment, self.drop_rule, fps=HZ)


def _vocabulary(options: Mapping[str, Any]) -> str:
    unknown = sorted(set(options) - {"actions"})
    if unknown:
        raise InputError("--option", f"fmb has no option {unknown[0]!r}")
    vocabulary = options.get("actions", "primitive")
    if vocabulary not in VOCABULARIES:
        raise InputError("--option", f"actions={vocabulary!r}: expected one of {VOCABULARIES}")
    return vocabulary


def _progress(paths: list[Path]):
    from tqdm import tqdm

    return tqdm(paths, desc="reading episodes", unit="ep", disable=None)
