"""The peers' own split lists where they differ from PDPP's: SCHEMA's NIV and COIN lists.

SCHEMA's ``dataset/niv/niv_{train,valid}.json`` name 103 / 45 of NIV's 148 annotated videos
(PDPP's lists: 100 / 42 of them, a different draw); its ``dataset/coin/coin_{train,valid}.json``
are record lists in the layout of PDPP's COIN files. The NIV names are in ``tests/data/peers``
(written back here as SCHEMA's JSON, a name per key); the COIN test re-uses PDPP's records under
SCHEMA's file names, since only the plumbing differs.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.store import Store

ROOT = Path(__file__).resolve().parents[1]
PEERS = ROOT / "data" / "peers"
FIXTURES = ROOT.parents[1] / "shared" / "fixtures"
pytestmark = pytest.mark.skipif(not FIXTURES.is_dir(), reason="needs ../shared/fixtures")


def _ingest(*args: str) -> str:
    result = CliRunner().invoke(main, ["ingest", *args])
    assert result.exit_code == 0, result.output
    return result.output


def _splits(store: Path, dataset: str) -> dict[str, str]:
    rows = Store(store).read_table(dataset, "videos").to_pylist()
    return {row["video_id"]: row["split"] for row in rows}


def test_niv_split_schema_reads_schemas_lists_beside_the_raw(tmp_path):
    raw = tmp_path / "niv"
    raw.mkdir()
    (raw / "niv_task.json").symlink_to(FIXTURES / "niv" / "niv_task.json")
    (raw / "csvs").symlink_to(FIXTURES / "niv" / "csvs", target_is_directory=True)
    lists = {}
    for split, name in (("train", "niv_train.json"), ("test", "niv_valid.json")):
        lists[split] = (PEERS / f"schema_niv_{split}.txt").read_text().split()
        (tmp_path / name).write_text(json.dumps({vid: {} for vid in lists[split]}))  # the parent
    store = tmp_path / "s.zarr"
    output = _ingest("niv", "--raw", str(raw), "--store", str(store), "--split", "schema")
    assert "(splits: test 45, train 103)" in output
    splits = _splits(store, "niv")
    assert {v for v, s in splits.items() if s == "test"} == set(lists["test"])
    videos = Store(store).read_table("niv", "videos").to_pylist()
    order = sorted((v for v in videos if v["split"] == "train"), key=lambda v: v["list_position"])
    assert [v["video_id"] for v in order] == lists["train"]  # SCHEMA's order kept


def test_niv_split_schema_without_the_lists_names_the_file(tmp_path):
    store = tmp_path / "s.zarr"
    args = ["ingest", "niv", "--raw", str(FIXTURES / "niv"), "--store", str(store)]
    result = CliRunner().invoke(main, [*args, "--split", "schema"])
    assert result.exit_code != 0 and result.output.count("\n") == 1
    assert (
        "--split schema needs niv_train.json here, in the parent folder or in a schema/ folder"
        in result.output
    )
    assert not store.exists()


def test_coin_split_schema_reads_the_record_lists(tmp_path):
    raw = tmp_path / "coin"
    raw.mkdir()
    pdpp = FIXTURES / "coin" / "pdpp_split"
    (raw / "coin_train.json").symlink_to(pdpp / "coin_test_30.json")  # any record list will do
    (raw / "coin_valid.json").symlink_to(pdpp / "coin_train_70.json")
    store = tmp_path / "s.zarr"
    _ingest("coin", "--raw", str(raw), "--store", str(store), "--split", "schema")
    splits = _splits(store, "coin")
    first_test = next(iter(json.loads((pdpp / "coin_train_70.json").read_text())[0]))
    assert splits[first_test] == "test"
    assert sum(s == "train" for s in splits.values()) == 3006
