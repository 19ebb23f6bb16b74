"""A simulated CrossTask-like release: the default dataset of the demo and of tests.

This module holds the settings, seeds the world (``pipeline.simulate.world``) and writes its
files in the layouts of the real downloads. One ``numpy`` ``SeedSequence`` drives everything and
files are written in sorted order without timestamps, so the same seed gives byte-identical
files. Details: docs/data.md#the-simulated-default-dataset.
"""

from __future__ import annotations

import io
import json
import shutil
import uuid
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline import __version__
from pipeline.files.released import write_feature_file
from pipeline.simulate.world import (
    SimulateConfig,
    StateDescriptions,
    Video,
    World,
    build_world,
    sample_video,
    state_descriptions,
    text_embeddings,
)
from schemas import InputError

RELEASE_DIR = "crosstask_release"
FEATURES_DIR = "processed_data"
TEXT_FILE = "act_lang_emb.npz"
RECORD_FILE = "simulation.json"
SPLIT_FILE = "split.txt"
DESCRIPTORS_FILE = "descriptors_sim.json"
STATE_FEATURES_FILE = "state_prompt_features_sim.npy"
STATE_INDICES_FILE = "state_indices_sim.json"
PEERS_DIR = "schema"  # SCHEMA's split lists and task-step index, as `clad-data fetch schema`
PLATE_LEFT_OUT, PLATE_TEST = 0.08, 0.13  # PlaTe's CrossTask lists: 210 of 2,750 out, 340 test
ID_ALPHABET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"


@dataclass(frozen=True)
class SimulateResult:
    """Where the release was written, and what it holds."""

    out: Path
    release_dir: Path  # pass to ``clad-data ingest crosstask --raw``
    features_dir: Path  # pass to ``clad-data features import --from``
    text_file: Path  # pass to ``clad-data text --encoder import --from``
    descriptors_file: Path  # pass to ``clad-data states --from``
    state_features_file: Path  # ... with ``--features``
    state_indices_file: Path  # ... and ``--indices``
    n_tasks: int
    n_actions: int  # merged vocabulary size A
    n_task_steps: int  # (task, step) pairs, >= n_actions
    n_videos: int
    n_val_videos: int
    steps_per_video: tuple[int, int, float]  # min, max, mean
    seconds_per_video: tuple[int, int, float]  # min, max, mean
    n_frames: int  # total feature frames


def simulate(config: SimulateConfig) -> SimulateResult:
    """Write the release under ``config.out``: staged in a sibling directory, then renamed."""
    out = config.out
    if out.exists() and any(out.iterdir()) and not config.overwrite:
        raise InputError(out, "exists and is not empty (--overwrite replaces it)", "out")
    root = np.random.SeedSequence(config.seed)
    world_seq, text_seq, ids_seq, val_seq, split_seq, videos_seq = root.spawn(6)
    (states_seq,) = root.spawn(1)  # after the six: the files above keep their draws
    (peers_seq,) = root.spawn(1)  # after the states: every file above keeps its draws
    world = build_world(config, np.random.default_rng(world_seq))
    ids = _video_ids(config, np.random.default_rng(ids_seq))
    stage = out.parent / f".{out.name}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        videos = _write_videos(config, world, ids, videos_seq, stage)
        val = _write_release(
            config, world, videos, stage / RELEASE_DIR, np.random.default_rng(val_seq)
        )
        emb = text_embeddings(config, world, np.random.default_rng(text_seq))
        _write_split(config, world, videos, stage / SPLIT_FILE, np.random.default_rng(split_seq))
        _write_npz(stage / TEXT_FILE, ids=np.arange(1, len(emb) + 1, dtype=np.int64), emb=emb)
        states = state_descriptions(config, world, np.random.default_rng(states_seq))
        _write_states(stage, states)
        _write_peer_lists(
            config, world, videos, stage / PEERS_DIR, np.random.default_rng(peers_seq)
        )
        result = _result(config, world, videos, val)
        _write_record(stage / RECORD_FILE, config, world, result)
        if out.exists():
            shutil.rmtree(out)
        stage.rename(out)
    finally:
        if stage.exists():
            shutil.rmtree(stage)
    return result


def _video_ids(config: SimulateConfig, rng: np.random.Generator) -> list[list[str]]:
    """Distinct 11-character YouTube-like ids, ``[task][video]``."""
    n = config.tasks * config.videos_per_task
    seen: dict[str, None] = {}
    while len(seen) < n:
        seen["".join(rng.choice(list(ID_ALPHABET), 11))] = None
    flat = list(seen)
    k = config.videos_per_task
    return [flat[t * k : (t + 1) * k] for t in range(config.tasks)]


def _write_videos(
    config: SimulateConfig,
    world: World,
    ids: list[list[str]],
    videos_seq: np.random.SeedSequence,
    stage: Path,
) -> list[Video]:
    """Sample every video from its own seed and save its feature file; annotations come later."""
    (stage / FEATURES_DIR).mkdir(parents=True)
    seeds = videos_seq.spawn(config.tasks * config.videos_per_task)
    videos = []
    jobs = [(t, v) for t in range(config.tasks) for v in range(config.videos_per_task)]
    for (t, v), seed in tqdm(list(zip(jobs, seeds, strict=True)), desc="simulate", unit="video"):
        video = sample_video(config, world, t, ids[t][v], np.random.default_rng(seed))
        path = stage / FEATURES_DIR / f"{world.tasks[t].key}_{video.video_id}.npy"
        write_feature_file(path, video.features)
        videos.append(video)
    return videos


def _write_release(
    config: SimulateConfig,
    world: World,
    videos: list[Video],
    release: Path,
    rng: np.random.Generator,
) -> int:
    """The CrossTask release files; returns the number of videos listed in videos_val.csv."""
    (release / "annotations").mkdir(parents=True)
    records = [
        f"{t.key}\n{t.name}\nhttps://www.wikihow.com/{t.name.replace(' ', '-')}\n"
        f"{len(t.steps)}\n{','.join(t.steps)}\n\n"
        for t in world.tasks
    ]
    (release / "tasks_primary.txt").write_text("".join(records))
    rows = []
    for video in videos:
        key = world.tasks[video.task].key
        lines = [
            f"{s + 1},{a:.2f},{b:.2f}\n"
            for s, a, b in zip(video.steps, video.starts, video.ends, strict=True)
        ]
        (release / "annotations" / f"{key}_{video.video_id}.csv").write_text("".join(lines))
        rows.append(f"{key},{video.video_id},https://www.youtube.com/watch?v={video.video_id}\n")
    (release / "videos.csv").write_text("".join(rows))
    # the official validation list: a fixed share of each task's videos, like CrossTask's
    k = config.videos_per_task
    n_val = int(round(config.val_fraction * k))
    val = [
        rows[t * k + int(i)]
        for t in range(config.tasks)
        for i in sorted(rng.permutation(k)[:n_val])
    ]
    (release / "videos_val.csv").write_text("".join(val))
    return len(val)


def _write_split(
    config: SimulateConfig, world: World, videos: list[Video], path: Path, rng: np.random.Generator
) -> None:
    """A stratified train/test split file for ``ingest --split FILE``: ``<task>_<vid>,SPLIT``."""
    k = config.videos_per_task
    n_test = int(round(config.test_fraction * k))
    lines = []
    for t in range(config.tasks):
        test = set(rng.permutation(k)[:n_test].tolist())
        for v in range(k):
            video = videos[t * k + v]
            lines.append(
                f"{world.tasks[t].key}_{video.video_id},{'test' if v in test else 'train'}\n"
            )
    path.write_text("# simulated release: a stratified random split\n" + "".join(lines))


def _write_states(stage: Path, states: StateDescriptions) -> None:
    """SCHEMA's three files (``simulation.json`` lists no file, so it is unchanged by them)."""
    (stage / DESCRIPTORS_FILE).write_text(json.dumps(states.descriptors, indent=4) + "\n")
    task_idx = {task: i for i, task in enumerate(states.descriptors)}
    index = {"action_idx": states.rows, "task_idx": task_idx}
    (stage / STATE_INDICES_FILE).write_text(json.dumps(index, indent=4) + "\n")
    np.save(stage / STATE_FEATURES_FILE, states.features, allow_pickle=False)


def _write_peer_lists(
    config: SimulateConfig,
    world: World,
    videos: list[Video],
    folder: Path,
    rng: np.random.Generator,
) -> None:
    """SCHEMA's CrossTask files in its repository's formats, where ``ingest --split plate
    --vocabulary schema`` looks for them (``folder`` = ``schema/``, as ``clad-data fetch schema``
    places them): PlaTe's train and test lists (``cross_task_data_{False,True}.json``; like the
    real ones they leave some videos out: about 8 % of each task's, 13 % test) and the task-step
    index (``crosstask_idices.json``, the same rows as ``state_indices_sim.json``)."""
    folder.mkdir()
    k = config.videos_per_task
    n_out, n_test = round(PLATE_LEFT_OUT * k), max(1, round(PLATE_TEST * k))
    lists: dict[str, list[dict[str, Any]]] = {"train": [], "test": []}
    for t in range(config.tasks):
        order = rng.permutation(k).tolist()
        for rank, v in enumerate(order[n_out:]):
            video = videos[t * k + v]
            entry = {"id": {"task": world.tasks[t].key, "vid": video.video_id}}
            lists["test" if rank < n_test else "train"].append(entry)
    for split, name in (
        ("train", "cross_task_data_False.json"),
        ("test", "cross_task_data_True.json"),
    ):
        (folder / name).write_text(json.dumps(lists[split], indent=1) + "\n")
    shutil.copyfile(folder.parent / STATE_INDICES_FILE, folder / "crosstask_idices.json")


def _write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Like ``np.savez`` but byte-reproducible: zip entries carry a fixed timestamp."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for name in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(
                buffer, np.ascontiguousarray(arrays[name]), allow_pickle=False
            )
            archive.writestr(
                zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buffer.getvalue()
            )


def _result(
    config: SimulateConfig, world: World, videos: list[Video], n_val: int
) -> SimulateResult:
    lengths = np.array([len(v.steps) for v in videos])
    seconds = np.array([len(v.features) for v in videos])
    return SimulateResult(
        out=config.out,
        release_dir=config.out / RELEASE_DIR,
        features_dir=config.out / FEATURES_DIR,
        text_file=config.out / TEXT_FILE,
        descriptors_file=config.out / DESCRIPTORS_FILE,
        state_features_file=config.out / STATE_FEATURES_FILE,
        state_indices_file=config.out / STATE_INDICES_FILE,
        n_tasks=len(world.tasks),
        n_actions=len(world.actions),
        n_task_steps=sum(len(t.steps) for t in world.tasks),
        n_videos=len(videos),
        n_val_videos=n_val,
        steps_per_video=(int(lengths.min()), int(lengths.max()), round(float(lengths.mean()), 3)),
        seconds_per_video=(int(seconds.min()), int(seconds.max()), round(float(seconds.mean()), 3)),
        n_frames=int(seconds.sum()),
    )


def _write_record(path: Path, config: SimulateConfig, world: World, result: SimulateResult) -> None:
    """simulation.json: what made the files, the grammars (the ground truth) and statistics."""
    stats = {k: v for k, v in asdict(result).items() if not isinstance(v, Path)}
    record = {
        "generator": "pipeline.simulate.crosstask",
        "version": __version__,
        "numpy": np.__version__,
        "config": config.to_json(),
        "tasks": [asdict(t) for t in world.tasks],
        "actions": list(world.actions),
        "stats": stats,
    }
    path.write_text(json.dumps(record, indent=2) + "\n")
