"""SCHEMA's curation (the ``schema`` windows setting, ``--split plate``, ``--vocabulary schema``)
against SCHEMA's loader on the real CrossTask annotations, video by video.

``expected_windows`` is written here from reading SCHEMA's ``utils.parse_annotation`` and
``dataset/crosstask_dataloader.py`` (at ``WenliangGuo/SCHEMA@15e64be0d3``), independently of
``pipeline.curation``: a video's step times are ``int(np.round(t))``; a video whose feature file
is missing is skipped; window ``i`` takes steps ``i .. i+T-1`` for ``i < k - T + 1`` (so a video
with fewer than T steps gives none); a step with ``start < 0`` or ``end >= n_frames`` yields no
feature, so its window's product of features is empty and the window is lost; the start and end
features average the frames ``max(0, t-1) .. min(t+1, n-1)``. Labels are ``action_idx - 1``.

PlaTe's lists and SCHEMA's index file are in ``tests/data/peers`` (the lists as their
``task_vid`` stems, written back here in PlaTe's JSON layout): no network. Feature lengths are
not in the fixtures, so they are chosen to hit every rule: enough for every step, none, one
frame short of the last step's end, and exactly its end (the goal cut to two frames).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.stages.transitions import build_transitions
from pipeline.stages.windows import WindowsConfig, build_windows
from pipeline.store import StageRecord, Store

ROOT = Path(__file__).resolve().parents[1]
PEERS = ROOT / "data" / "peers"
FIXTURES = ROOT.parents[1] / "shared" / "fixtures" / "crosstask" / "crosstask_release"
pytestmark = pytest.mark.skipif(not FIXTURES.is_dir(), reason="needs ../shared/fixtures")
PLATE = {"train": "cross_task_data_False.json", "test": "cross_task_data_True.json"}
# with every video's features long enough: windows per split and T (SCHEMA's loader's count
# before real feature lengths drop some: its logs give 12,255 / 2,023 at T = 3)
ALL_LONG = {
    "train": {3: 12293, 4: 10233, 5: 8321, 6: 6636},
    "test": {3: 2030, 4: 1716, 5: 1425, 6: 1162},
}
SHORT = {"train": {3: 140, 4: 288, 5: 515, 6: 811}, "test": {3: 26, 4: 49, 5: 77, 6: 113}}


@pytest.fixture(scope="module")
def download(tmp_path_factory) -> Path:
    """A fetch-like download folder: the release, PlaTe's lists and SCHEMA's indices beside it."""
    root = tmp_path_factory.mktemp("crosstask")
    (root / "crosstask_release").symlink_to(FIXTURES, target_is_directory=True)
    for split, name in PLATE.items():
        stems = (PEERS / f"plate_{split}.txt").read_text().split()
        entries = [{"id": _ident(stem), "instruction_len": 0} for stem in stems]
        (root / name).write_text(json.dumps(entries))
    (root / "crosstask_idices.json").write_bytes((PEERS / "crosstask_idices.json").read_bytes())
    return root


def _ident(stem: str) -> dict[str, str]:
    task, vid = stem.split("_", 1)
    return {"vid": vid, "task": task, "feature": f"/features/{vid}.npy"}


@pytest.fixture(scope="module")
def store(download) -> Store:
    raw = download / "crosstask_release"
    args = ["ingest", "crosstask", "--raw", str(raw), "--store", str(download / "s.zarr")]
    result = CliRunner().invoke(main, [*args, "--split", "plate", "--vocabulary", "schema"])
    assert result.exit_code == 0, result.output
    assert "splits: test 340, train 2200, val 210" in result.output
    return Store(download / "s.zarr")


def _annotations() -> dict[str, tuple[str, list[list[str]]]]:
    """video id -> (task id, csv rows)."""
    out = {}
    for path in sorted(FIXTURES.joinpath("annotations").iterdir()):
        task, vid = path.stem.split("_", 1)
        out[vid] = (task, list(csv.reader(path.open())))
    return out


def _lengths(annotations) -> dict[str, int]:
    """Feature lengths hitting every rule, by the video's place in the sorted ids."""
    lengths = {}
    for i, (vid, (_, rows)) in enumerate(sorted(annotations.items())):
        last_end = round(float(rows[-1][2]))
        latest = max(math.ceil(float(r[2])) for r in rows)
        lengths[vid] = [latest + 3, 0, last_end, last_end + 1, latest + 1][i % 5]
    return lengths


def expected_windows(rows, task_name, steps_of, action_idx, n, horizon):
    """SCHEMA's windows of one video: [(actions, o_s frames, o_g frames)], or None when its
    feature file is missing (written from its loader's rules; see the module docstring)."""
    if n == 0:
        return None
    steps = []
    for step, start, end in rows:
        label = action_idx[f"{task_name}_{steps_of[int(step) - 1]}"] - 1
        steps.append((label, int(np.round(float(start))), int(np.round(float(end)))))
    out = []
    for i in range(len(steps) - horizon + 1):
        window = steps[i : i + horizon]
        if any(s < 0 or e >= n for _, s, e in window):
            continue
        first, last = window[0][1], window[-1][2]
        o_s = list(range(max(0, first - 1), min(first + 2, n)))
        o_g = list(range(max(0, last - 1), min(last + 2, n)))
        out.append(([a for a, _, _ in window], o_s, o_g))
    return out


def _tasks() -> dict[str, tuple[str, list[str]]]:
    records = FIXTURES.joinpath("tasks_primary.txt").read_text().strip().split("\n\n")
    out = {}
    for record in records:
        key, name, _url, _count, steps = record.strip().split("\n")
        out[key.strip()] = (name.strip(), [s.strip() for s in steps.split(",")])
    return out


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_windows_equal_schemas_loader_video_by_video(store, download, tmp_path, horizon):
    annotations, tasks = _annotations(), _tasks()
    lengths = _lengths(annotations)
    frames = tmp_path / "frames.json"
    frames.write_text(json.dumps({v: n for v, n in lengths.items() if n}))
    config = WindowsConfig("crosstask", "schema", horizon, frames=frames)
    result = build_windows(store, config)
    table = store.read_table("crosstask", f"windows_schema_T{horizon}").to_pylist()
    got: dict[str, list] = {}
    for row in table:
        entry = (row["actions"], row["obs_start_frames"], row["obs_goal_frames"])
        got.setdefault(row["video_id"], []).append(entry)
        assert row["pad"] == 0
    action_idx = json.loads((PEERS / "crosstask_idices.json").read_text())["action_idx"]
    compared = dropped = 0
    for name in PLATE.values():
        for entry in json.loads((download / name).read_text()):
            vid = entry["id"]["vid"]
            task, rows = annotations[vid]
            want = expected_windows(rows, *tasks[task], action_idx, lengths[vid], horizon)
            assert got.get(vid, []) == (want or []), vid
            compared += 1
            dropped += want is not None and len(rows) >= horizon and not want
    assert compared == 2540 and dropped > 0  # some videos lose every window, some only a few
    assert result.n_dropped_windows > 0
    drops = store.read_table("crosstask", f"windows_schema_T{horizon}_drops").to_pylist()
    reasons = {row["reason"] for row in drops}
    assert {"missing_features", "too_few_steps", "steps_beyond_features"} <= reasons


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_window_counts_per_split_with_long_features(store, tmp_path, horizon):
    annotations = _annotations()
    frames = tmp_path / "frames.json"
    frames.write_text(json.dumps({v: 10_000 for v in annotations}))
    result = build_windows(store, WindowsConfig("crosstask", "schema", horizon, frames=frames))
    for split in ("train", "test"):
        summary = result.splits[split]
        assert summary.windows == ALL_LONG[split][horizon]
        assert summary.dropped == {"too_few_steps": SHORT[split][horizon]}
    assert result.n_dropped_windows == 0


def test_vocabulary_is_the_133_task_steps_in_schemas_order(store):
    actions = store.read_table("crosstask", "actions").to_pylist()
    tasks = {t["task_index"]: t["name"] for t in store.read_table("crosstask", "tasks").to_pylist()}
    action_idx = json.loads((PEERS / "crosstask_idices.json").read_text())["action_idx"]
    assert len(actions) == 133
    for action in actions:
        (task,) = action["task_index"]
        assert action_idx[f"{tasks[task]}_{action['description']}"] == action["action_index"] + 1


def test_schemas_transition_matrix_counts_the_train_videos_with_features(store):
    videos = store.read_table("crosstask", "videos")
    n = [10_000 if split == "train" else None for split in videos["split"].to_pylist()]
    column = videos.schema.get_field_index("n_frames")
    meta = store.table_metadata("crosstask", "videos")
    keep = {k: meta[k] for k in ("drop_rule", "schema_rounding")}
    store.write_tables(
        "crosstask",
        {"videos": videos.set_column(column, "n_frames", pa.array(n, pa.int32()))},
        extra_metadata={"videos": keep},
    )
    store.commit("crosstask", StageRecord("features", inputs={}, params={"test": True}))
    result = build_transitions(store, "crosstask", videos="features")
    counts = store.read_table("crosstask", "transitions")["count"].to_numpy()
    assert result.n_videos == 2200 and counts.sum() == 14447  # sum of (steps - 1) over them
