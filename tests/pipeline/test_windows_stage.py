"""The windows stage and ``clad-data windows``: real CrossTask, COIN and NIV annotations.

The steps and videos tables are built here straight from the fixture files (file order kept, as
docs/design.md §2 says), and feature lengths come from ``--frames`` mappings: lengths long
enough that nothing drops, and lengths chosen to trigger every drop rule and the end clamp.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.stages.windows import WindowsConfig, build_windows
from pipeline.store import StageRecord, Store
from schemas import InputError, SchemaError, StoreError
from schemas.tables import ACTIONS, DROP_RULE_KEY, STEPS, TASKS, VIDEOS

FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures"
needs_fixtures = pytest.mark.skipif(not FIXTURES.is_dir(), reason="no shared fixtures")
RULES = {"crosstask": "any_start_beyond", "coin": "last_end_beyond", "niv": "none"}


# -- fixture tables ------------------------------------------------------------------------------


def _crosstask() -> list[tuple[str, int, str, list]]:
    root = FIXTURES / "crosstask"
    tasks = (root / "crosstask_release" / "tasks_primary.txt").read_text().strip().split("\n\n")
    task_index = {record.split("\n")[0]: i for i, record in enumerate(tasks)}
    action = json.loads((root / "pdpp_split" / "actions_one_hot.json").read_text())
    out = []
    for split, name in (("train", "train_list"), ("test", "test_list")):
        for item in json.loads((root / "pdpp_split" / f"{name}.json").read_text()):
            stem = f"{item['task']}_{item['vid']}"
            path = root / "crosstask_release" / "annotations" / f"{stem}.csv"
            rows = [
                (action[f"{item['task']}_{r[0]}"], float(r[1]), float(r[2]))
                for r in csv.reader(path.open())
            ]
            out.append((item["vid"], task_index[item["task"]], split, rows))
    return out


def _coin() -> list[tuple[str, int, str, list]]:
    out = []
    for split, name in (("train", "coin_train_70"), ("test", "coin_test_30")):
        for item in json.loads((FIXTURES / "coin" / "pdpp_split" / f"{name}.json").read_text()):
            ((vid, record),) = item.items()
            rows = [(int(a["id"]) - 1, *map(float, a["segment"])) for a in record["annotation"]]
            out.append((vid, record["recipe_type"], split, rows))
    return out


def _niv() -> list[tuple[str, int, str, list]]:
    root = FIXTURES / "niv"
    steps = json.loads((root / "niv_task.json").read_text())
    names = [s.lower() for task in steps.values() for s in task]
    out = []
    for split, name in (("train", "train70"), ("test", "test30")):
        for item in json.loads((root / "pdpp_split" / f"{name}.json").read_text()):
            stem = item["feature"].rsplit("/", 1)[-1].removesuffix(".npy")
            reader = csv.reader((root / "csvs" / f"{stem}.csv").open())
            rows = [(names.index(r[0].lower()), float(r[1]), float(r[2])) for r in reader]
            out.append((stem, item["task_id"], split, rows))
    return out


READERS = {"crosstask": _crosstask, "coin": _coin, "niv": _niv}


@pytest.fixture(scope="module")
def fixture_videos():
    """dataset -> [(video_id, task_index, split, [(action, start_s, end_s), ...])]."""
    cache: dict[str, list] = {}

    def load(dataset: str) -> list:
        if dataset not in cache:
            cache[dataset] = READERS[dataset]()
        return cache[dataset]

    return load


def _ingest(store: Store, dataset: str, videos: list, rule: str) -> None:
    """Write the four base tables and commit an ingest stage, as ``ingest`` would."""
    ids = [v[0] for v in videos]
    video_table = pa.table(
        {
            "video_id": ids,
            "task_index": [v[1] for v in videos],
            "split": [v[2] for v in videos],
            "n_frames": pa.nulls(len(videos), pa.int32()),
            "fps": [1.0] * len(videos),
            "duration_s": pa.nulls(len(videos), pa.float64()),
            "source": ids,
            "feature_stem": ids,
        },
        schema=VIDEOS,
    )
    rows = [(v[0], i, *row) for v in videos for i, row in enumerate(v[3])]
    columns = list(zip(*rows, strict=True)) if rows else [[]] * 5
    steps = pa.table(dict(zip(STEPS.names, columns, strict=True)), schema=STEPS)
    n_tasks = max(v[1] for v in videos) + 1
    n_actions = max((row[0] for v in videos for row in v[3]), default=-1) + 1
    tasks = pa.table(
        {"task_index": range(n_tasks), "task_key": [f"t{i}" for i in range(n_tasks)],
         "name": [f"task {i}" for i in range(n_tasks)]},
        schema=TASKS,
    )  # fmt: skip
    actions = pa.table(
        {"action_index": range(n_actions), "description": [f"step {i}" for i in range(n_actions)],
         "task_index": [[0]] * n_actions, "keys": [[str(i)] for i in range(n_actions)]},
        schema=ACTIONS,
    )  # fmt: skip
    store.write_tables(
        dataset,
        {"tasks": tasks, "actions": actions, "videos": video_table, "steps": steps},
        extra_metadata={"videos": {DROP_RULE_KEY: rule}},
    )
    store.commit(dataset, StageRecord("ingest", inputs={}, params={"fixture": dataset}))


def _write_frames(path: Path, frames: dict[str, int]) -> Path:
    path.write_text(json.dumps(frames))
    return path


def _long_enough(videos: list) -> dict[str, int]:
    return {v[0]: math.ceil(max(e for _, _, e in v[3])) + 5 for v in videos if v[3]}


def _windows(store: Store, dataset: str, name: str) -> dict[str, list]:
    """video_id -> its window rows, in window order."""
    out: dict[str, list] = {}
    for row in store.read_table(dataset, f"windows_{name}").to_pylist():
        out.setdefault(row["video_id"], []).append(row)
    return out


# -- real fixtures -------------------------------------------------------------------------------


@needs_fixtures
@pytest.mark.parametrize("dataset", ["crosstask", "coin", "niv"])
def test_no_drop_lengths_give_max_k_minus_t_plus_1_windows(tmp_path, fixture_videos, dataset):
    videos = fixture_videos(dataset)
    store = Store(tmp_path / "s.zarr")
    _ingest(store, dataset, videos, RULES[dataset])
    frames = _write_frames(tmp_path / "frames.json", _long_enough(videos))
    for horizon, setting in ((3, "kepp"), (6, "pdpp")):
        result = build_windows(store, WindowsConfig(dataset, setting, horizon, frames=frames))
        expected = {v[0]: max(len(v[3]) - horizon + 1, 1) for v in videos if v[3]}
        per_video = _windows(store, dataset, f"{setting}_T{horizon}")
        assert {v: len(rows) for v, rows in per_video.items()} == expected
        assert result.n_windows == sum(expected.values())
        assert result.n_clamped_ends == 0
        drops = store.read_table(dataset, f"windows_{setting}_T{horizon}_drops").to_pylist()
        assert {d["reason"] for d in drops} <= {"no_steps"}
        assert sum(s.windows for s in result.splits.values()) == result.n_windows


RAW = {"crosstask": "crosstask/crosstask_release", "coin": "coin", "niv": "niv"}


@needs_fixtures
@pytest.mark.parametrize("dataset", ["crosstask", "coin", "niv"])
def test_windows_of_the_ingest_stage(tmp_path, dataset):
    """The same counts on the tables the real readers write (``clad-data ingest``)."""
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.ingest import run_ingest

    store = Store(tmp_path / "s.zarr")
    run_ingest(store, IngestConfig(dataset=dataset, raw=FIXTURES / RAW[dataset], split="pdpp"))
    steps = store.read_table(dataset, "steps").to_pylist()
    k, last = Counter(s["video_id"] for s in steps), {}
    for step in steps:
        last[step["video_id"]] = max(last.get(step["video_id"], 0), math.ceil(step["end_s"]) + 5)
    frames = _write_frames(tmp_path / "frames.json", last)
    result = build_windows(store, WindowsConfig(dataset, "kepp", 4, frames=frames))
    per_video = Counter(store.read_table(dataset, "windows_kepp_T4").column("video_id").to_pylist())
    assert per_video == {v: max(n - 3, 1) for v, n in k.items()}
    assert result.n_windows == sum(per_video.values()) and result.n_clamped_ends == 0


def _perturbed(videos: list) -> dict[str, int]:
    """Lengths that trigger every rule: absent, short of the last end, at the max end, 2 frames."""
    frames = {}
    for i, (vid, _, _, rows) in enumerate(videos):
        if not rows or i % 5 == 0:
            continue
        last_end, max_end = math.ceil(rows[-1][2]), math.ceil(max(r[2] for r in rows))
        frames[vid] = {1: max(last_end - 1, 1), 2: max(max_end, 1), 3: 2}.get(i % 5, max_end + 5)
    return frames


def _expected_reason(rows: list, n: int, rule: str) -> str:
    if n == 0:
        return "missing_features"
    if not rows:
        return "no_steps"
    if rule == "any_start_beyond" and any(math.floor(s) >= n for _, s, _ in rows):
        return rule
    if rule == "last_end_beyond" and math.ceil(rows[-1][2]) > n:
        return rule
    return "too_few_frames" if n < 3 else ""


@needs_fixtures
@pytest.mark.parametrize("dataset", ["crosstask", "coin", "niv"])
def test_drops_and_clamped_ends_are_exactly_those_of_the_rules(tmp_path, fixture_videos, dataset):
    videos, rule = fixture_videos(dataset), RULES[dataset]
    store = Store(tmp_path / "s.zarr")
    _ingest(store, dataset, videos, rule)
    lengths = _perturbed(videos)
    frames = _write_frames(tmp_path / "frames.json", lengths)
    result = build_windows(store, WindowsConfig(dataset, "pdpp", 4, frames=frames))
    expected = {v[0]: _expected_reason(v[3], lengths.get(v[0], 0), rule) for v in videos}
    drops = store.read_table(dataset, "windows_pdpp_T4_drops").to_pylist()
    assert {d["video_id"]: d["reason"] for d in drops} == {v: r for v, r in expected.items() if r}
    assert rule == "none" or rule in {d["reason"] for d in drops}
    per_video, clamped = _windows(store, dataset, "pdpp_T4"), 0
    for vid, _, _, rows in videos:
        if expected[vid]:
            assert vid not in per_video
            continue
        n = lengths[vid]
        ends = [min(math.ceil(e), n - 1) for _, _, e in rows]
        clamped += sum(math.ceil(e) > n - 1 for _, _, e in rows)
        pad = max(4 - len(ends), 0)
        ends = [ends[0]] * pad + ends
        assert [w["step_end"] for w in per_video[vid]] == [
            ends[i : i + 4] for i in range(len(ends) - 3)
        ]
    assert clamped > 0 and result.n_clamped_ends == clamped


# -- the stage -----------------------------------------------------------------------------------

TOY = [
    ("v0", 0, "train", [(1, 0.0, 2.5), (2, 3.0, 6.2), (3, 7.0, 12.0)]),
    ("v1", 1, "train", [(4, 4.4, 8.0)]),
    ("v2", 0, "test", [(1, 1.0, 3.0), (5, 4.0, 30.0)]),
    ("v3", 1, "test", [(2, 2.0, 4.0)]),
]


@pytest.fixture
def toy(tmp_path) -> tuple[Store, Path]:
    store = Store(tmp_path / "s.zarr")
    _ingest(store, "toy", TOY, "last_end_beyond")
    frames = _write_frames(tmp_path / "frames.json", {"v0": 20, "v1": 9, "v2": 25})
    return store, frames


def test_stage_writes_tables_metadata_and_manifest(toy):
    store, frames = toy
    result = build_windows(store, WindowsConfig("toy", "kepp", 3, frames=frames))
    assert (result.n_windows, result.up_to_date) == (2, False)
    rows = store.read_table("toy", "windows_kepp_T3").to_pylist()
    assert [(r["video_id"], r["actions"], r["pad"]) for r in rows] == [
        ("v0", [1, 2, 3], 0),
        ("v1", [4, 4, 4], 2),
    ]
    assert rows[0]["obs_start_frames"] == [0, 1, 2] and rows[1]["obs_goal_frames"] == [6, 7, 8]
    meta = store.table_metadata("toy", "windows_kepp_T3")
    assert (meta["setting"], meta["T"], meta["M"], meta["rules_version"]) == ("kepp", "3", "3", "1")
    drops = store.read_table("toy", "windows_kepp_T3_drops").to_pylist()
    assert drops == [
        {"video_id": "v2", "split": "test", "reason": "last_end_beyond"},
        {"video_id": "v3", "split": "test", "reason": "missing_features"},
    ]
    assert result.splits["test"].dropped == {"last_end_beyond": 1, "missing_features": 1}
    record = store.manifest("toy")["windows:kepp_T3"]
    assert record["report"]["n_windows"] == 2 and "frames:frames.json" in record["inputs"]


def test_up_to_date_stage_is_skipped_and_a_changed_input_rebuilds(toy):
    store, frames = toy
    config = WindowsConfig("toy", "pdpp", 4, frames=frames)
    first = build_windows(store, config)
    again = build_windows(store, config)
    assert again.up_to_date and again.splits == first.splits
    _write_frames(frames, {"v0": 20, "v1": 9, "v2": 25, "v3": 10})
    rebuilt = build_windows(store, config)
    assert not rebuilt.up_to_date and rebuilt.n_windows == first.n_windows + 1


def test_stage_refuses_bad_inputs_naming_file_and_field(toy, tmp_path):
    store, frames = toy
    with pytest.raises(StoreError, match=r"features"):
        build_windows(store, WindowsConfig("toy", "pdpp", 3))
    bad = _write_frames(tmp_path / "bad.json", {"v0": -3})
    with pytest.raises(InputError, match=r"bad\.json \[v0\]"):
        build_windows(store, WindowsConfig("toy", "pdpp", 3, frames=bad))
    with pytest.raises(StoreError, match="not ingested"):
        build_windows(store, WindowsConfig("other", "pdpp", 3, frames=frames))
    _ingest(store, "norule", TOY, "last_end_beyond")
    store.write_tables("norule", {"videos": store.read_table("toy", "videos")})
    with pytest.raises(SchemaError, match=r"videos\.parquet \[clad\.drop_rule\]"):
        build_windows(store, WindowsConfig("norule", "pdpp", 3, frames=frames))
    with pytest.raises(ValueError, match="T=7 is not supported"):
        WindowsConfig("toy", "pdpp", 7)


# -- the command ---------------------------------------------------------------------------------


def test_cli_writes_each_horizon_and_prints_a_summary_per_split(toy):
    store, frames = toy
    args = ["windows", "--dataset", "toy", "--setting", "pdpp", "--T", "3-4", "--T", "6"]
    args += ["--frames", str(frames), "--store", store.url]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    for horizon in (3, 4, 6):
        assert store.has_table("toy", f"windows_pdpp_T{horizon}")
        assert f"windows_pdpp_T{horizon}: 2 windows (written)" in result.output
    assert "train: 2 of 2 videos kept, 2 windows" in result.output
    assert "test: 0 of 2 videos kept, 0 windows; dropped 2" in result.output
    assert not store.has_table("toy", "windows_pdpp_T5")
    again = CliRunner().invoke(main, args)
    assert "(up to date)" in again.output


@pytest.mark.parametrize(
    ("option", "message"),
    [("7", "T=7 is not supported"), ("2-4", "T=2 is not supported"), ("x", "not a horizon")],
)
def test_cli_rejects_unsupported_horizons(toy, option, message):
    store, frames = toy
    args = ["windows", "--dataset", "toy", "--setting", "kepp", "--T", option]
    result = CliRunner().invoke(main, [*args, "--frames", str(frames), "--store", store.url])
    assert result.exit_code == 2 and message in result.output
    assert not store.has_table("toy", "windows_kepp_T3")


def test_cli_user_error_is_one_line_without_traceback(toy):
    store, _ = toy
    args = ["windows", "--dataset", "toy", "--setting", "kepp", "--T", "3", "--store", store.url]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.output.strip().count("\n") == 0 and "--frames" in result.output


def test_cli_materialises_when_features_are_imported(toy):
    store, _ = toy
    # A real, tiny features stage: 20 + 9 + 25 frames of 4-d features for v0..v2, none for v3.
    offsets = np.array([0, 20, 29, 54, 54])
    group = store.group("toy")
    group.create_array("offsets", shape=(5,), dtype="int64")[:] = offsets
    feats = group.create_array("features", shape=(54, 4), chunks=(54, 4), dtype="float32")
    feats[:] = np.arange(54 * 4, dtype=np.float32).reshape(54, 4)
    videos = store.read_table("toy", "videos")
    n_frames = pa.array([20, 9, 25, None], pa.int32())
    videos = videos.set_column(videos.schema.get_field_index("n_frames"), "n_frames", n_frames)
    store.write_tables(
        "toy", {"videos": videos}, extra_metadata={"videos": {DROP_RULE_KEY: "last_end_beyond"}}
    )
    store.commit("toy", StageRecord("features", inputs={}, params={"test": True}))
    args = ["windows", "--dataset", "toy", "--setting", "pdpp", "--T", "3", "--store", store.url]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "arrays windows/pdpp_T3: obs 12-d" in result.output
    obs = store.group("toy", mode="r")["windows/pdpp_T3/obs"][:]
    rows = store.read_table("toy", "windows_pdpp_T3").to_pylist()
    first = rows[0]["obs_start_frames"][0]  # v0 starts at row 0 of features
    assert obs.shape == (2, 2, 12) and obs[0, 0, 0] == feats[first, 0]
