"""NIV reader: the real csvs, the shipped PDPP split, a tiny sample, and bad input."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import pytest

from pipeline.sources.base import IngestConfig, get_source
from schemas import InputError

TINY = Path(__file__).parents[1] / "data" / "ingest" / "niv"
FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "niv"
needs_fixtures = pytest.mark.skipif(not FIXTURES.is_dir(), reason="no shared NIV fixtures")


def read(raw: Path, split: str = "pdpp"):
    return get_source("niv").read(IngestConfig("niv", raw, split))


def splits_of(ingested) -> dict[str, str]:
    videos = ingested.videos
    return dict(
        zip(videos.column("video_id").to_pylist(), videos.column("split").to_pylist(), strict=True)
    )


@pytest.fixture
def tiny(tmp_path) -> Path:
    return Path(shutil.copytree(TINY, tmp_path / "niv"))


@needs_fixtures
def test_real_counts_split_and_spellings():
    ingested = read(FIXTURES)
    counts = {name: table.num_rows for name, table in ingested.tables().items()}
    assert counts == {"tasks": 5, "actions": 48, "videos": 148, "steps": 1320}
    assert Counter(splits_of(ingested).values()) == {"train": 100, "test": 42, "val": 6}
    assert "grind coffe" in ingested.actions.column("description").to_pylist()
    assert ingested.tasks.column("task_key").to_pylist() == [
        "changing_tire",
        "coffee",
        "cpr",
        "jump_car",
        "repot",
    ]
    stems = ingested.videos.column("feature_stem").to_pylist()
    assert stems == ingested.videos.column("video_id").to_pylist()
    assert stems[0] == "changing_tire_0001"
    assert ingested.drop_rule == "none"


@needs_fixtures
def test_shipped_pdpp_split_equals_the_release_lists(tmp_path):
    raw = tmp_path / "niv"
    raw.mkdir()
    (raw / "csvs").symlink_to(FIXTURES / "csvs")
    (raw / "niv_task.json").symlink_to(FIXTURES / "niv_task.json")
    shipped = read(raw)
    assert splits_of(shipped) == splits_of(read(FIXTURES))
    assert {p.parent.name for p in shipped.input_files if p.suffix == ".json"} >= {"data"}


def test_unsorted_rows_stay_in_file_order(tiny):
    ingested = read(tiny)
    tire = [s for s in ingested.steps.to_pylist() if s["video_id"] == "changing_tire_0001"]
    assert [(s["order"], s["action_index"], s["start_s"]) for s in tire] == [
        (0, 1, 20.5),
        (1, 0, 2.0),
        (2, 1, 11.0),
    ]
    repot = [s["action_index"] for s in ingested.steps.to_pylist() if s["video_id"] == "repot_0003"]
    assert repot == [7, 6]  # mixed-case names match the task's list
    assert ingested.actions.column("keys").to_pylist()[3] == ["coffee_2"]
    assert splits_of(ingested) == {
        "changing_tire_0001": "train",
        "coffee_0002": "train",
        "repot_0003": "test",
    }


@pytest.mark.parametrize(
    ("file", "text", "pattern"),
    [
        ("csvs/coffee_0002.csv", "FILL WATER,1,3\nBREW,3,6\n", r"\[line 2\]: unknown step 'BREW'"),
        ("csvs/coffee_0002.csv", "JACK UP,1,3\n", r"\[line 1\]: unknown step 'JACK UP' for task"),
        ("csvs/coffee_0002.csv", "FILL WATER,4,3\n", r"\[line 1\]: end 3 is before start 4"),
        ("csvs/coffee_0002.csv", "FILL WATER;4;3\n", r"\[line 1\]: 1 fields, expected 3"),
        ("csvs/coffee_0002.csv", "FILL WATER,1_5,3\n", r"\[line 1\]: start '1_5' is not a"),
        ("csvs/coffee_0002.csv", "FILL WATER,1,Infinity\n", r"\[line 1\]: end 'Infinity' is not"),
        ("csvs/baking_0001.csv", "X,1,2\n", r"baking_0001.csv \[file name\]"),
        ("niv_task.json", '{"a": ["x"]}', r"niv_task.json: 1 tasks, expected 5"),
    ],
)
def test_bad_input_names_file_and_line(tiny, file, text, pattern):
    (tiny / file).write_text(text)
    with pytest.raises(InputError, match=pattern):
        read(tiny)


def test_a_utf8_bom_in_the_csvs_and_the_task_list_is_dropped(tiny):
    plain = read(tiny)
    for path in [tiny / "niv_task.json", *sorted((tiny / "csvs").glob("*.csv"))]:
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    bom = read(tiny)
    assert bom.steps.equals(plain.steps) and bom.actions.equals(plain.actions)


def test_split_list_must_agree_and_fit(tiny):
    test30 = tiny / "pdpp_split" / "test30.json"
    test30.write_text(json.dumps([{"feature": "processed_data/repot_0003.npy", "task_id": 1}]))
    with pytest.raises(InputError, match=r"test30.json \[key '\[0\].task_id'\]: task_id 1"):
        read(tiny)
    test30.write_text(json.dumps([{"feature": "processed_data/repot_0099.npy", "task_id": 4}]))
    with pytest.raises(InputError, match="'repot_0099'.*--split random"):
        read(tiny)


def test_empty_and_missing(tiny):
    for csv in (tiny / "csvs").iterdir():
        csv.unlink()
    with pytest.raises(InputError, match=r"csvs: no annotation csvs"):
        read(tiny)
    (tiny / "niv_task.json").unlink()
    with pytest.raises(InputError, match=r"niv_task.json: file not found"):
        read(tiny)
