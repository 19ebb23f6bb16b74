"""``features import`` on tiny real stores: layout, checks, no-op, invalidation, crash and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.distributed import SchedulerConfig
from pipeline.stages.features_import import ImportConfig, import_features
from pipeline.store import StageRecord, Store
from pipeline.validate import validate_store
from schemas import InputError

LENGTHS = [50, 0, 33, 70, 5, 41]  # video 1 has no file
SMALL = {"chunk_frames": 8, "shard_frames": 32}  # 7 shards for 199 frames


def _config(source: Path, workers: int = 2, **kw) -> ImportConfig:
    """LENGTHS leaves video 1 without a file: allowed here, an error by default."""
    return ImportConfig(
        "toy",
        source,
        scheduler=SchedulerConfig("threads", workers=workers),
        **{**SMALL, "allow_missing": True, **kw},
    )


def _read(store: Store) -> tuple[np.ndarray, np.ndarray]:
    group = store.group("toy", mode="r")
    return group["features"][:], group["offsets"][:]


@pytest.fixture(params=["disk", "memory"])
def store(request, tmp_path) -> Store:
    if request.param == "disk":
        return Store(tmp_path / "s.zarr")
    return Store(f"memory://{uuid.uuid4().hex}/s.zarr")


def test_import_concatenates_in_video_order_and_fills_n_frames(
    store, tmp_path, write_tables, write_files
):
    ids = write_tables(store, "toy", LENGTHS)
    files = write_files(tmp_path / "feat", LENGTHS)
    result = import_features(store, _config(tmp_path / "feat"))
    features, offsets = _read(store)
    assert offsets.tolist() == np.concatenate([[0], np.cumsum(LENGTHS)]).tolist()
    for row in range(len(LENGTHS)):
        expected = files.get(f"t0_v{row:03d}", np.zeros((0, 8), np.float32))
        assert np.array_equal(features[offsets[row] : offsets[row + 1]], expected)
    assert result.missing == (ids[1],) and result.total_frames == sum(LENGTHS) and result.dim == 8
    videos = store.read_table("toy", "videos")
    assert videos.column("n_frames").to_pylist() == [n or None for n in LENGTHS]
    assert store.table_metadata("toy", "videos")["drop_rule"] == "none"  # preserved
    entry = store.manifest("toy")["features"]
    assert entry["upstream"] == {"ingest": store.stage_digest("toy", "ingest")}
    assert sorted(entry["inputs"]) == sorted(f"{stem}.npy" for stem in files)
    assert entry["report"]["missing"] == [ids[1]] and entry["report"]["n_missing"] == 1
    assert store.group("toy", mode="r")["features"].shards == (32, 8)


def test_rerun_is_a_noop_and_a_changed_file_invalidates(
    tmp_path, write_tables, write_files, frames_for, write_s3d
):
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", LENGTHS)
    write_files(tmp_path / "feat", LENGTHS)
    first = import_features(store, _config(tmp_path / "feat"))
    stamp = (
        store.manifest("toy")["features"]["time"],
        os.stat(tmp_path / "s.zarr/toy/manifest.json").st_mtime_ns,
    )
    again = import_features(store, _config(tmp_path / "feat"))
    assert again.skipped and not first.skipped and again.missing == first.missing
    assert os.stat(tmp_path / "s.zarr/toy/manifest.json").st_mtime_ns == stamp[1]
    changed = frames_for(99, 20, 8)
    write_s3d(tmp_path / "feat/t0_v002.npy", changed)
    third = import_features(store, _config(tmp_path / "feat"))
    features, offsets = _read(store)
    assert not third.skipped and np.array_equal(features[offsets[2] : offsets[3]], changed)
    assert store.read_table("toy", "videos").column("n_frames")[2].as_py() == 20
    # a changed upstream stage also invalidates the import
    store.commit("toy", StageRecord("ingest", inputs={"raw": "other"}, params={}))
    assert not import_features(store, _config(tmp_path / "feat")).skipped


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        ("nan", r"t0_v003\.npy \[frames_features\]: non-finite value nan at frame 0"),
        ("dim", r"t0_v003\.npy \[frames_features\]: feature dim 6, expected 8"),
        ("pickle", r"t0_v003\.npy \[pickle\]: refused to unpickle global (posix|os)\.system"),
    ],
    ids=["nan", "dim", "pickle"],
)
def test_bad_file_fails_before_anything_is_written(
    tmp_path, corrupt, message, write_tables, write_files, write_s3d, write_malicious, frames_for
):
    corruptions = {
        "nan": lambda p: write_s3d(p, np.full((5, 8), np.nan, np.float32)),
        "dim": lambda p: write_s3d(p, frames_for(3, 5, 6)),
        "pickle": lambda p: write_malicious(p, p.with_suffix(".ran")),
    }
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", LENGTHS)
    write_files(tmp_path / "feat", LENGTHS)
    corruptions[corrupt](tmp_path / "feat/t0_v003.npy")
    with pytest.raises(InputError, match=message):
        import_features(store, _config(tmp_path / "feat"))
    assert "features" not in store.manifest("toy")
    assert "features" not in store.group("toy")
    assert not (tmp_path / "feat/t0_v003.ran").exists()


def test_no_matching_file_is_an_error(tmp_path, write_tables):
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", LENGTHS)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty \[--from\]: no file matches"):
        import_features(store, _config(tmp_path / "empty"))


def test_niv_file_steps_replace_the_csv_steps_and_disagreements_are_reported(
    tmp_path, write_tables, write_s3d, frames_for
):
    store = Store(tmp_path / "s.zarr")
    ids = write_tables(store, "toy", [6, 6, 6])
    source = tmp_path / "feat"
    source.mkdir()
    agree = {
        "steps_ids": np.array([0, 1]),
        "steps_starts": np.array([0.5, 2.25]),
        "steps_ends": np.array([2.0, 3.75]),
    }
    scaled = {k: (v * 25 / 30 if k != "steps_ids" else v) for k, v in agree.items()}
    other = {
        "steps_ids": np.array([2]),
        "steps_starts": np.array([1.0]),
        "steps_ends": np.array([3.0]),
    }
    for row, steps in enumerate([agree, scaled, other]):
        write_s3d(
            source / f"t0_v{row:03d}.npy",
            frames_for(row, 6, 8),
            {"num_steps": len(steps["steps_ids"]), **steps},
        )
    result = import_features(store, _config(source))
    assert result.steps.from_files == 3
    assert set(result.steps.disagreements) == {ids[1], ids[2]}
    assert "end ratio 0.833" in result.steps.disagreements[ids[1]]
    assert "1 steps in the file, 2 in the csv" in result.steps.disagreements[ids[2]]
    steps = store.read_table("toy", "steps").to_pylist()
    assert [(s["video_id"], s["action_index"]) for s in steps][-1] == (ids[2], 2)
    assert store.manifest("toy")["features"]["report"]["steps"]["n_disagreements"] == 2


# The import in a child process whose Runner kills it (SIGKILL) once the driver has recorded
# KILL_AFTER written units: the point a real kill -9 can land between two shards.
_CRASHING_RUN = """
import os, signal, sys
from pathlib import Path
from pipeline.distributed import Runner, SchedulerConfig
from pipeline.stages import feature_units
from pipeline.stages.features_import import ImportConfig, import_features
from pipeline.store import Store

KILL_AFTER = int(sys.argv[3])
map_unordered = Runner.map_unordered

def map_then_kill(self, fn, items, *args):
    results = map_unordered(self, fn, items, *args)
    if fn is not feature_units.write_unit:
        yield from results
        return
    for count, result in enumerate(results, 1):
        yield result  # resumed when the driver asks for the next: this one is recorded
        if count == KILL_AFTER:
            os.kill(os.getpid(), signal.SIGKILL)

Runner.map_unordered = map_then_kill
config = ImportConfig("toy", Path(sys.argv[2]), chunk_frames=8, shard_frames=32,
                      scheduler=SchedulerConfig("threads", workers=2), allow_missing=True)
import_features(Store(sys.argv[1]), config)
"""


def test_kill_9_mid_import_then_rerun_resumes_and_equals_a_clean_run(
    tmp_path, write_files, write_tables
):
    crashed, clean = Store(tmp_path / "crashed.zarr"), Store(tmp_path / "clean.zarr")
    for store in (crashed, clean):
        write_tables(store, "toy", LENGTHS)
    write_files(tmp_path / "feat", LENGTHS)
    proc = subprocess.run(
        [sys.executable, "-c", _CRASHING_RUN, crashed.root, str(tmp_path / "feat"), "3"],
        capture_output=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    assert "features" not in crashed.manifest("toy")  # readers see no committed features
    marker = json.loads((tmp_path / "crashed.zarr/toy/features/zarr.json").read_text())
    assert len(marker["attributes"]["clad.import"]["done"]) == 3  # killed right after the third
    # a temporary as kill -9 can leave one mid-write: the re-run removes it
    partial = tmp_path / "crashed.zarr/toy/features/c/6/0.5e1f.partial"
    partial.parent.mkdir(parents=True, exist_ok=True)
    partial.write_bytes(b"half a shard")
    resumed = import_features(crashed, _config(tmp_path / "feat"))
    assert (resumed.resumed_units, resumed.written_units) == (3, 4)  # of 7 shards
    assert not list((tmp_path / "crashed.zarr").rglob("*.partial"))
    assert validate_store(crashed) == []  # every shard checksum, resumed ones included
    import_features(clean, _config(tmp_path / "feat", workers=1))
    for got, want in zip(_read(crashed), _read(clean), strict=True):
        assert np.array_equal(got, want)
    assert crashed.read_table("toy", "videos").equals(clean.read_table("toy", "videos"))


def test_cli_import_writes_the_store_and_reports_errors_in_one_line(
    tmp_path, write_tables, write_files
):
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", LENGTHS)
    write_files(tmp_path / "feat", LENGTHS)
    args = [
        "features",
        "import",
        "--dataset",
        "toy",
        "--from",
        str(tmp_path / "feat"),
        "--store",
        store.root,
    ]
    refused = CliRunner().invoke(main, args)
    assert refused.exit_code == 1 and len(refused.output.strip().splitlines()) == 1
    assert "1 of 6 videos have no feature file, e.g. t0_v001.npy" in refused.output
    assert "features" not in store.manifest("toy")
    args.append("--allow-missing")
    result = CliRunner().invoke(
        main, [*args, "--shard-frames", "64", "--chunk-frames", "16", "--workers", "2"]
    )
    assert result.exit_code == 0, result.output
    assert (
        "5/6 videos, 199 frames x 8" in result.output
        and "1 videos without features: v001" in result.output
    )
    assert store.group("toy", mode="r")["features"].shards == (64, 8)
    again = CliRunner().invoke(main, [*args, "--shard-frames", "64", "--chunk-frames", "16"])
    assert "up to date" in again.output
    bad = CliRunner().invoke(main, [*args, "--dim", "7"])
    assert bad.exit_code == 1 and "feature dim 8, expected 7 (--dim)" in bad.output
    assert "Traceback" not in bad.output and len(bad.output.strip().splitlines()) == 1
