"""``clad-data ingest``: what it writes, the idempotent re-run, failures that touch nothing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.store import Store
from schemas.tables import DROP_RULE_KEY

TINY = Path(__file__).parents[1] / "data" / "ingest"
FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures"


def ingest(*args: str):
    return CliRunner().invoke(main, ["ingest", *args], catch_exceptions=False)


@pytest.fixture
def raw(tmp_path) -> Path:
    return Path(shutil.copytree(TINY / "crosstask", tmp_path / "crosstask_release"))


def snapshot(store_dir: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(store_dir)): p.read_bytes() for p in store_dir.rglob("*") if p.is_file()
    }


def test_ingest_writes_tables_manifest_and_drop_rule(raw, tmp_path):
    store_dir = tmp_path / "s.zarr"
    result = ingest(
        "crosstask", "--raw", str(raw), "--store", str(store_dir), "--split", "official"
    )
    assert result.exit_code == 0, result.output
    assert "ingested 2 tasks, 3 actions, 4 videos, 8 steps" in result.output
    store = Store(store_dir)
    assert store.read_table("crosstask", "steps").num_rows == 8
    assert store.read_table("crosstask", "videos").column("split").to_pylist().count("test") == 2
    assert store.table_metadata("crosstask", "videos")[DROP_RULE_KEY] == "any_start_beyond"
    record = store.manifest("crosstask")["ingest"]
    assert record["params"] == {
        "dataset": "crosstask",
        "split": "official",
        "options": {},
        "tables_version": 3,
    }
    assert set(record["inputs"]) == {
        "tasks_primary.txt",
        "videos_val.csv",
        *(f"annotations/{p.name}" for p in (raw / "annotations").iterdir()),
    }
    assert sorted(record["outputs"]) == ["actions", "steps", "tasks", "videos"]


def test_rerun_is_up_to_date_and_changes_are_redone(raw, tmp_path):
    store_dir = tmp_path / "s.zarr"
    args = ("crosstask", "--raw", str(raw), "--store", str(store_dir), "--split", "official")
    assert ingest(*args).exit_code == 0
    before = snapshot(store_dir)
    again = ingest(*args)
    assert again.exit_code == 0 and "up to date" in again.output
    assert snapshot(store_dir) == before  # nothing rewritten
    (raw / "annotations" / "200_vidD.csv").write_text("1,1,2\n")
    changed = ingest(*args)
    assert "ingested" in changed.output and "7 steps" in changed.output
    per_task = ingest(*args, "--vocabulary", "per-task")
    assert "5 actions" in per_task.output
    digest = Store(store_dir).stage_digest("crosstask", "ingest")
    assert digest != json.loads(before["crosstask/manifest.json"])["stages"]["ingest"]["digest"]


def test_a_split_file_is_recorded_by_name_and_content(raw, tmp_path):
    ids = ["vidA", "vidC"]  # two of the tiny release's annotated videos
    store_dir = tmp_path / "s.zarr"
    first, second = tmp_path / "a" / "split.txt", tmp_path / "b" / "split.txt"
    for path in (first, second):
        path.parent.mkdir()
        path.write_text(f"{ids[0]},test\n")
    assert (
        ingest(
            "crosstask", "--raw", str(raw), "--store", str(store_dir), "--split", str(first)
        ).exit_code
        == 0
    )
    record = Store(store_dir).manifest("crosstask")["ingest"]
    assert (
        record["params"]["split"] == "file:split.txt" and "external:split.txt" in record["inputs"]
    )
    moved = ingest(
        "crosstask", "--raw", str(raw), "--store", str(store_dir), "--split", str(second)
    )
    assert "up to date" in moved.output  # same content elsewhere: nothing to redo
    second.write_text(f"{ids[1]},test\n")
    changed = ingest(
        "crosstask", "--raw", str(raw), "--store", str(store_dir), "--split", str(second)
    )
    assert "ingested" in changed.output


@pytest.mark.parametrize(
    ("dataset", "corrupt", "pattern"),
    [
        ("crosstask", ("annotations/100_vidA.csv", "1,0.5\n"), "100_vidA.csv [line 1]: 2 fields"),
        ("crosstask", ("annotations/100_vidA.csv", "7,0,1\n"), "[line 1]: unknown step number"),
        ("crosstask", ("annotations/100_vidA.csv", "1,3,1\n"), "[line 1]: end 1 is before start 3"),
        ("crosstask", ("tasks_primary.txt", None), "tasks_primary.txt: file not found"),
        ("coin", None, "no COIN.json and no PDPP split files"),
        ("flowers", None, "flowers [DATASET]: unknown dataset; known: coin, crosstask"),
    ],
)
def test_bad_input_is_one_line_and_leaves_the_store_untouched(
    raw, tmp_path, dataset, corrupt, pattern
):
    store_dir = tmp_path / "s.zarr"
    good = ("--raw", str(raw), "--store", str(store_dir), "--split", "official")
    assert ingest("crosstask", *good).exit_code == 0
    before = snapshot(store_dir)
    if corrupt:
        path = raw / corrupt[0]
        path.unlink() if corrupt[1] is None else path.write_text(corrupt[1])
    result = ingest(dataset, *good)
    assert result.exit_code != 0
    assert len(result.output.strip().splitlines()) == 1
    assert pattern in result.output and "Traceback" not in result.output
    assert snapshot(store_dir) == before


def test_empty_raw_directory_and_missing_raw(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    store_dir = tmp_path / "s.zarr"
    result = ingest("niv", "--raw", str(empty), "--store", str(store_dir))
    assert result.exit_code == 1 and "niv_task.json: file not found" in result.output
    result = ingest("crosstask", "--raw", str(tmp_path / "nowhere"), "--store", str(store_dir))
    assert result.exit_code == 1 and "[--raw]: raw data not found" in result.output
    assert not store_dir.exists()


def test_interrupted_write_leaves_no_committed_mix(raw, tmp_path, monkeypatch):
    store_dir = tmp_path / "s.zarr"
    args = ("crosstask", "--raw", str(raw), "--store", str(store_dir), "--split", "official")
    assert ingest(*args).exit_code == 0
    old_steps = Store(store_dir).read_table("crosstask", "steps")
    (raw / "annotations" / "100_vidA.csv").write_text("1,0,1\n")
    real_write = pq.write_table
    calls = []

    def interrupted(table, where, **kwargs):  # Ctrl-C while the third table is staged
        calls.append(where)
        if len(calls) == 3:
            raise KeyboardInterrupt
        real_write(table, where, **kwargs)

    monkeypatch.setattr(pq, "write_table", interrupted)
    assert "Aborted" in ingest(*args).output  # click turns Ctrl-C into exit code 1
    monkeypatch.setattr(pq, "write_table", real_write)
    store = Store(store_dir)
    assert "ingest" not in store.manifest("crosstask")  # reads as not done
    assert store.read_table("crosstask", "steps").equals(old_steps)  # nothing half-replaced
    assert not list((store_dir / "crosstask" / "tables").glob(".staging-*"))
    redo = ingest(*args)
    assert "ingested" in redo.output and store.read_table("crosstask", "steps").num_rows == 6


@pytest.mark.skipif(not (FIXTURES / "crosstask").is_dir(), reason="no shared fixtures")
def test_real_releases_through_the_cli(tmp_path):
    store_dir = str(tmp_path / "s.zarr")
    release = FIXTURES / "crosstask" / "crosstask_release"
    result = ingest("crosstask", "--raw", str(release), "--store", store_dir)
    assert "18 tasks, 105 actions, 2750 videos, 20919 steps" in result.output
    assert "test 805, train 1943, val 2" in result.output
    result = ingest("niv", "--raw", str(FIXTURES / "niv"), "--store", store_dir)
    assert "5 tasks, 48 actions, 148 videos" in result.output
    store = Store(store_dir)
    assert store.datasets() == ["crosstask", "niv"]
    assert store.read_table("crosstask", "videos").num_rows == 2750
    manifest = store.manifest("crosstask")["ingest"]["inputs"]
    assert "package:crosstask_pdpp_train_list.json" in manifest
    assert "ingest" in store.manifest("niv")
