"""``validate_store`` and ``clad-data validate``: a clean store passes; each break is named."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import google_crc32c
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.distributed import SchedulerConfig
from pipeline.stages.features_import import ImportConfig, import_features
from pipeline.stages.materialise import materialise_windows
from pipeline.stages.windows import WindowsConfig, build_windows
from pipeline.store import StageRecord, Store
from pipeline.validate import validate_store
from schemas import layout
from schemas.tables import WINDOWS

LENGTHS = [20, 0, 15, 9]


@pytest.fixture
def store(tmp_path, write_tables, write_files) -> Store:
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", LENGTHS)
    write_files(tmp_path / "feat", LENGTHS)
    config = ImportConfig(
        "toy",
        tmp_path / "feat",
        chunk_frames=4,
        shard_frames=16,
        scheduler=SchedulerConfig(workers=1),
        allow_missing=True,
    )
    import_features(store, config)
    return store


def _messages(store: Store) -> list[str]:
    return [str(p) for p in validate_store(store)]


def test_clean_store_has_no_problems(store):
    assert _messages(store) == []


def test_tables_only_store_before_import_is_clean(tmp_path, write_tables):
    store = Store(tmp_path / "t.zarr")
    write_tables(store, "toy", LENGTHS)
    assert _messages(store) == []


def test_n_frames_disagreeing_with_offsets(store):
    videos = store.read_table("toy", "videos")
    wrong = pa.array([20, None, 14, 9], pa.int32())
    store.write_tables("toy", {"videos": videos.set_column(3, "n_frames", wrong)})
    assert _messages(store) == [
        f"{store.table_path('toy', 'videos')} [n_frames]: 1 videos whose n_frames differ from "
        "the offsets, e.g. 'v002': 14 vs 15"
    ]


def test_stale_stage_after_upstream_change(store):
    store.commit("toy", StageRecord("ingest", inputs={"raw": "changed"}, params={}))
    (message,) = _messages(store)
    assert "[stages.features.upstream.ingest]: stage 'features' was built from ingest" in message
    assert message.endswith("re-run features")


def test_uncommitted_arrays_and_misaligned_offsets(store):
    store.uncommit("toy", "features")
    group = store.group("toy")
    group.create_array(layout.OFFSETS, shape=(4,), dtype="int64", overwrite=True)[:] = [
        0,
        20,
        20,
        35,
    ]
    messages = _messages(store)
    assert any("features: present but not committed" in m for m in messages)
    assert any("last offset 35, features has 44 rows" in m for m in messages)
    assert any("4 offsets for 4 videos (expected V + 1)" in m for m in messages)


def test_references_out_of_range(store):
    steps = store.read_table("toy", "steps")
    bad = steps.set_column(2, "action_index", pa.array([0, 9] * 4, pa.int32()))
    bad = bad.set_column(0, "video_id", pa.array(["v000"] * 7 + ["ghost"]))
    store.write_tables("toy", {"steps": bad})
    messages = _messages(store)
    path = store.table_path("toy", "steps")
    assert f"{path} [action_index]: index out of range [0, 4): min 0, max 9" in messages
    assert f"{path} [video_id]: 1 unknown videos, e.g. 'ghost'" in messages


def test_window_arrays_must_match_their_table(store):
    store.write_tables("toy", {"windows_pdpp_T3": WINDOWS.empty_table()})
    out = store.group("toy").require_group(layout.window_group("pdpp", 3))
    for name in layout.WINDOW_ARRAYS[:-1]:  # "split" missing
        out.create_array(name, shape=(2, 3), dtype="int32")
    messages = _messages(store)
    where = store.path("toy", layout.window_group("pdpp", 3))
    assert f"{where}/obs: 2 rows, table has 0" in messages
    assert f"{where}/split: missing window array" in messages


def test_bad_table_schema_is_reported_with_its_field(store):
    tasks = pa.table({"task_index": pa.array([0], pa.int64()), "task_key": ["t0"], "name": ["x"]})

    pq.write_table(tasks, store.table_path("toy", "tasks"), filesystem=store.fs)
    messages = _messages(store)
    assert (
        f"{store.table_path('toy', 'tasks')} [task_index]: type int64, expected int32" in messages
    )


def test_cli_lists_problems_and_exits_non_zero(store):
    ok = CliRunner().invoke(main, ["validate", "--store", store.root])
    assert ok.exit_code == 0 and "ok (toy)" in ok.output
    store.commit("toy", StageRecord("ingest", inputs={"raw": "changed"}, params={}))
    bad = CliRunner().invoke(main, ["validate", "--store", store.root])
    assert bad.exit_code == 1 and "stage 'features' was built from ingest" in bad.output
    assert "Error: 1 problems in" in bad.output and "Traceback" not in bad.output


def _with_windows(store: Store) -> str:
    """Build and materialise pdpp T=3 on the toy store; returns the window group's path."""
    build_windows(store, WindowsConfig("toy", "pdpp", 3))
    materialise_windows(store, "toy", "pdpp", 3)
    assert _messages(store) == []
    return store.path("toy", layout.window_group("pdpp", 3))


def _rewrite(store: Store, name: str, change) -> None:
    """Write a table back changed, without the contract check (as a hand edit would)."""
    table = store.read_table("toy", name, validate=False)
    pq.write_table(change(table), store.table_path("toy", name), filesystem=store.fs)


def _set_column(name: str, values, type_) -> callable:
    return lambda t: t.set_column(t.schema.get_field_index(name), name, pa.array(values, type_))


def _break_window_frame(store: Store) -> None:
    ends = store.read_table("toy", "windows_pdpp_T3").column("step_end").to_pylist()
    ends[0][-1] = 99
    _rewrite(store, "windows_pdpp_T3", _set_column("step_end", ends, pa.list_(pa.int32())))


BREAKS = {
    "missing base table": (
        lambda s: s.fs.rm(s.table_path("toy", "tasks")),
        "tasks.parquet: missing table",
    ),
    "unknown table": (
        lambda s: pq.write_table(
            pa.table({"x": [1]}), s.table_path("toy", "extra"), filesystem=s.fs
        ),
        "extra.parquet: a table the contract does not know",
    ),
    "duplicate video ids": (
        lambda s: _rewrite(s, "videos", _set_column("video_id", ["v000"] * 4, pa.string())),
        "videos.parquet [video_id]: duplicate video ids",
    ),
    "task index not dense": (
        lambda s: _rewrite(s, "tasks", _set_column("task_index", [1], pa.int32())),
        "tasks.parquet [task_index]: row 0 has 1, expected 0",
    ),
    "features not float32": (
        lambda s: s.group("toy").create_array(
            layout.FEATURES, shape=(44, 8), dtype="float64", overwrite=True
        ),
        "features: float64 (44, 8), expected float32 [frames, D]",
    ),
    "offsets decrease": (
        lambda s: s.group("toy")[layout.OFFSETS].__setitem__(slice(None), [0, 20, 10, 35, 44]),
        "offsets: offsets must start at 0 and never decrease",
    ),
    "features without offsets": (
        lambda s: s.group("toy").__delitem__(layout.OFFSETS),
        "[offsets]: features and offsets must both be present",
    ),
    "text rows and commit": (
        lambda s: (
            s.group("toy")
            .require_group(layout.TEXT_GROUP)
            .create_array("enc", shape=(3, 5), dtype="float32")
        ),
        "text/enc: 3 rows for 4 actions",
    ),
    "text not committed": (
        lambda s: (
            s.group("toy")
            .require_group(layout.TEXT_GROUP)
            .create_array("enc", shape=(4, 5), dtype="float32")
        ),
        "text/enc: present but not committed in the manifest (an interrupted run?): "
        "re-run clad-data text",
    ),
    "tables not committed": (
        lambda s: s.uncommit("toy", "ingest"),
        "tasks.parquet: present but not committed in the manifest (an interrupted run?): "
        "re-run clad-data ingest",
    ),
    "unreadable manifest": (
        lambda s: s.fs.pipe(s.path("toy", layout.MANIFEST), b"{not json"),
        "manifest.json [stages]: unreadable manifest",
    ),
}


@pytest.mark.parametrize("case", sorted(BREAKS))
def test_each_check_fires_on_its_break(store, case):
    breaks, expected = BREAKS[case]
    breaks(store)
    messages = _messages(store)
    assert any(expected in m for m in messages), messages


WINDOW_BREAKS = {
    "window frame past the video": (
        _break_window_frame,
        "windows_pdpp_T3.parquet [step_end]: 1 frame indices outside [0, n_frames), "
        "e.g. window 0: frame 99 of a 20-frame video",
    ),
    "window arrays not committed": (
        lambda s: s.uncommit("toy", "materialise:pdpp_T3"),
        "pdpp_T3: present but not committed in the manifest (an interrupted run?): "
        "re-run clad-data windows",
    ),
    "window arrays from another run": (
        lambda s: s.group("toy")[layout.window_group("pdpp", 3)].attrs.update({"digest": "x"}),
        "pdpp_T3: arrays do not match their manifest entry: re-run clad-data windows",
    ),
    "windows table not committed": (
        lambda s: s.uncommit("toy", "windows:pdpp_T3"),
        "windows_pdpp_T3_drops.parquet: present but not committed",
    ),
    "window arrays without their table": (
        lambda s: s.fs.rm(s.table_path("toy", "windows_pdpp_T3")),
        "pdpp_T3: no valid table 'windows_pdpp_T3' for these window arrays",
    ),
    "window actions of another horizon": (
        lambda s: s.group("toy")[layout.window_group("pdpp", 3)].create_array(
            "actions",
            shape=(s.read_table("toy", "windows_pdpp_T3").num_rows, 4),
            dtype="int32",
            overwrite=True,
        ),
        "actions: shape",
    ),
}


@pytest.mark.parametrize("case", sorted(WINDOW_BREAKS))
def test_each_window_check_fires_on_its_break(store, case):
    _with_windows(store)
    breaks, expected = WINDOW_BREAKS[case]
    breaks(store)
    messages = _messages(store)
    assert any(expected in m for m in messages), messages


def _shard_files(store: Store) -> list:
    return sorted(p for p in Path(store.root, "toy", "features", "c").rglob("*") if p.is_file())


def test_the_manifest_records_every_shards_checksum(store):
    checksums = store.manifest("toy")["features"]["checksums"]
    assert sorted(checksums) == [f"features/c/{i}/0" for i in range(3)]  # 44 rows, 16 a shard
    assert len(_shard_files(store)) == 3
    for path, value in checksums.items():  # crc32c, taken as the import wrote each shard
        assert (
            value == f"crc32c:{google_crc32c.value(Path(store.path('toy', path)).read_bytes()):08x}"
        )


def _as_before(store: Store) -> None:
    """Rewrite the features entry's checksums as the importer recorded them before crc32c: the
    sha256 of each shard."""
    manifest = Path(store.path("toy", layout.MANIFEST))
    body = json.loads(manifest.read_text())
    checksums = body["stages"]["features"]["checksums"]
    for path in checksums:
        checksums[path] = hashlib.sha256(Path(store.path("toy", path)).read_bytes()).hexdigest()
    manifest.write_text(json.dumps(body, indent=2))


def test_a_store_written_with_sha256_checksums_still_validates(store):
    _as_before(store)
    assert all(len(v) == 64 for v in store.manifest("toy")["features"]["checksums"].values())
    assert _messages(store) == []
    shard = _shard_files(store)[2]
    shard.write_bytes(shard.read_bytes()[:-1] + b"\0")
    (message,) = _messages(store)
    assert message.startswith(f"{store.path('toy', 'features/c/2/0')} [stages.features.checksums]")


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_a_truncated_or_altered_shard_is_reported_and_quick_skips_it(store, damage):
    shard = _shard_files(store)[1]
    data = shard.read_bytes()
    if damage == "truncate":
        shard.write_bytes(data[: len(data) // 2])
    else:
        shard.write_bytes(data[:10] + bytes([data[10] ^ 1]) + data[11:])
    (message,) = _messages(store)
    assert message == (
        f"{store.path('toy', 'features/c/1/0')} [stages.features.checksums]: truncated or "
        "altered: its checksum differs from the manifest's; re-run clad-data features import "
        "--force (or features encode)"
    )
    assert validate_store(store, quick=True) == []
    cli = CliRunner().invoke(main, ["validate", "--store", store.root])
    assert cli.exit_code == 1 and "features/c/1/0" in cli.output
    assert CliRunner().invoke(main, ["validate", "--quick", "--store", store.root]).exit_code == 0


def test_import_force_rewrites_a_damaged_shard(store, tmp_path):
    shard = _shard_files(store)[0]
    shard.write_bytes(shard.read_bytes()[:100])
    config = ImportConfig(
        "toy", tmp_path / "feat", chunk_frames=4, shard_frames=16, allow_missing=True
    )
    assert import_features(store, config).skipped  # up to date by its digest
    assert _messages(store)
    assert not import_features(store, replace(config, force=True)).skipped
    assert _messages(store) == []


def test_an_altered_materialised_array_is_reported(store):
    where = _with_windows(store)
    stage = store.manifest("toy")["materialise:pdpp_T3"]
    assert {f"windows/pdpp_T3/{a}" for a in ("obs", "split", "obs_min")} <= set(stage["checksums"])
    obs = store.group("toy")[layout.window_group("pdpp", 3)]["obs"]
    obs[0] = obs[0] + 1
    (message,) = _messages(store)
    assert message.startswith(f"{where}/obs [stages.materialise:pdpp_T3.checksums]: truncated")
    assert message.endswith("re-run clad-data windows --force")
