"""COIN reader: PDPP's split files, COIN.json, a tiny hand-made sample, and bad input."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import pytest

from pipeline.sources.base import IngestConfig, get_source
from schemas import InputError

TINY = Path(__file__).parents[1] / "data" / "ingest" / "coin"
FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "coin"


def read(raw: Path, split: str = "pdpp"):
    return get_source("coin").read(IngestConfig("coin", raw, split))


def splits_of(ingested) -> dict[str, str]:
    videos = ingested.videos
    return dict(
        zip(videos.column("video_id").to_pylist(), videos.column("split").to_pylist(), strict=True)
    )


@pytest.fixture
def tiny(tmp_path) -> Path:
    return Path(shutil.copytree(TINY, tmp_path / "coin"))


@pytest.mark.skipif(not FIXTURES.is_dir(), reason="no shared COIN fixtures")
def test_pdpp_files_counts_and_indices():
    ingested = read(FIXTURES)
    assert ingested.videos.num_rows == 10070
    assert Counter(splits_of(ingested).values()) == {"train": 7064, "test": 3006}
    actions = ingested.steps.column("action_index").to_pylist()
    assert (min(actions), max(actions)) == (0, 777)
    assert ingested.actions.num_rows == 778 and ingested.tasks.num_rows == 180
    assert ingested.tasks.column("name")[46].as_py() == ""  # no PDPP video of task 46
    assert any("[46, 77]" in note for note in ingested.notes)
    row = ingested.videos.slice(0, 1).to_pylist()[0]
    name = ingested.tasks.column("name")[row["task_index"]].as_py()
    assert row["feature_stem"] == f"{name}_{row['task_index']}_{row['video_id']}"
    assert row["duration_s"] > 0
    assert ingested.drop_rule == "last_end_beyond"


def test_coin_json_official_split_and_catalog(tiny):
    (tiny / "pdpp_split" / "coin_train_70.json").unlink()  # COIN.json alone
    ingested = read(tiny, "official")
    assert splits_of(ingested) == {
        "tea1": "train",
        "tea2": "test",
        "bike1": "train",
        "bike2": "train",
    }
    assert ingested.tasks.to_pylist()[1] == {"task_index": 1, "task_key": "1", "name": ""}
    assert ingested.tasks.column("name").to_pylist() == ["MakeTea", "", "FixBike"]
    actions = ingested.actions.to_pylist()
    assert [a["description"] for a in actions] == [
        "boil water",
        "pour water",
        "",
        "remove wheel",
        "patch tube",
    ]
    assert [a["task_index"] for a in actions] == [[0], [0], [], [2], [2]]
    assert actions[1]["keys"] == ["2"]
    tea1 = [s for s in ingested.steps.to_pylist() if s["video_id"] == "tea1"]
    assert [(s["action_index"], s["start_s"]) for s in tea1] == [(1, 3.0), (0, 1.0), (1, 6.0)]
    assert ingested.videos.column("source").to_pylist()[0] == "COIN.json"


def test_pdpp_split_reads_the_pdpp_files(tiny):
    ingested = read(tiny, "pdpp")
    assert splits_of(ingested) == {"tea1": "train", "tea2": "test", "bike1": "train"}
    assert {p.name for p in ingested.input_files} == {"coin_train_70.json", "coin_test_30.json"}
    sources = set(ingested.videos.column("source").to_pylist())
    assert sources == {"pdpp_split/coin_train_70.json", "pdpp_split/coin_test_30.json"}


def test_raw_may_be_one_json_file(tiny):
    ingested = read(tiny / "COIN.json", "subset")
    assert ingested.videos.num_rows == 4
    seeded = read(tiny / "COIN.json", "random:0.5:7")
    assert seeded.videos.equals(read(tiny / "COIN.json", "random:0.5:7").videos)
    with pytest.raises(InputError, match="--split pdpp needs pdpp_split/coin_train_70.json"):
        read(tiny / "COIN.json", "pdpp")


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (lambda d: d["database"]["tea1"].pop("annotation"), r"\[key 'tea1.annotation'\]: missing"),
        (
            lambda d: d["database"]["tea1"]["annotation"][1].update(segment=[5, 2]),
            r"\[key 'tea1.annotation\[1\].segment'\]: end 2 is before start 5",
        ),
        (
            lambda d: d["database"]["tea2"]["annotation"][0].update(id="x"),
            r"\[key 'tea2.annotation\[0\].id'\]: step id 'x'",
        ),
        (
            lambda d: d["database"]["bike2"].update(recipe_type="2"),
            r"\[key 'bike2.recipe_type'\]: expected int, got str",
        ),
        (
            lambda d: d["database"]["bike2"]["annotation"][0].update(label="fix tube"),
            r"\[key 'bike2.annotation'\]: step id 5 is also 'patch tube'",
        ),
        (
            lambda d: d["database"]["tea2"].update(subset="dev"),
            r"\[key 'tea2.subset'\]: subset 'dev'",
        ),
        (lambda d: d.update(database=[1, 2]), r"\[key 'database'\]: expected dict, got list"),
        (lambda d: d.update(database={}), r"COIN.json: no video records"),
        (lambda d: d["database"]["tea2"].update(subset=[]), r"\[key 'tea2.subset'\]: subset \[\]"),
        (
            lambda d: d["database"]["tea2"]["annotation"][1].update(id="99999"),
            r"COIN.json \[key 'tea2.annotation\[1\].id'\]: step id 99999 is outside COIN's 778",
        ),
        (
            lambda d: d["database"]["tea2"]["annotation"][1].update(id="9" * 5000),
            r"\[key 'tea2.annotation\[1\].id'\]: step id '9999",
        ),
        (
            lambda d: d["database"]["tea2"]["annotation"][1].update(id="\u00b2"),
            r"\[key 'tea2.annotation\[1\].id'\]: step id '\u00b2' is not an integer",
        ),
        (
            lambda d: d["database"]["bike2"].update(recipe_type=180),
            r"\[key 'bike2.recipe_type'\]: recipe_type 180 is outside COIN's 0..179",
        ),
        (
            lambda d: d["database"]["tea1"]["annotation"][0].update(segment=["1_0", 12]),
            r"\[key 'tea1.annotation\[0\].segment'\]: start '1_0' is not a number",
        ),
        (
            lambda d: d["database"]["tea1"]["annotation"][0].update(segment=[True, 12]),
            r"\[key 'tea1.annotation\[0\].segment'\]: start True is not a number",
        ),
    ],
)
def test_bad_records_name_the_key(tiny, change, pattern):
    _edit(tiny / "COIN.json", change)
    with pytest.raises(InputError, match=pattern):
        read(tiny, "official")


def test_the_largest_coin_id_is_accepted_and_a_bom_is_dropped(tiny):
    _edit(tiny / "COIN.json", lambda d: d["database"]["tea1"]["annotation"][0].update(id=778))
    path = tiny / "COIN.json"
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    ingested = read(tiny, "official")
    assert ingested.actions.num_rows == 778


def test_an_out_of_vocabulary_id_leaves_the_store_as_it_was(tiny, tmp_path):
    from click.testing import CliRunner

    from pipeline.cli import main

    args = ["ingest", "coin", "--raw", str(tiny), "--split", "official"]
    args += ["--store", str(tmp_path / "s.zarr")]
    assert CliRunner().invoke(main, args).exit_code == 0
    before = {p: p.read_bytes() for p in sorted((tmp_path / "s.zarr").rglob("*")) if p.is_file()}
    _edit(tiny / "COIN.json", lambda d: d["database"]["tea1"]["annotation"][0].update(id="99999"))
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
    assert "[key 'tea1.annotation[0].id']: step id 99999 is outside" in result.output
    after = {p: p.read_bytes() for p in sorted((tmp_path / "s.zarr").rglob("*")) if p.is_file()}
    assert after == before


def test_wrong_json_shapes_and_syntax(tiny):
    train = tiny / "pdpp_split" / "coin_train_70.json"
    train.write_text(json.dumps([{"a": {}, "b": {}}]))
    with pytest.raises(InputError, match=r"coin_train_70.json \[\[0\]\]: 2 keys, expected one"):
        read(tiny, "pdpp")
    train.write_text(json.dumps({"videos": {}}))
    with pytest.raises(InputError, match=r"\[key 'database'\]: expected \{'database'"):
        read(tiny, "pdpp")
    train.write_text('[\n{"tea1": \n')
    with pytest.raises(InputError, match=r"coin_train_70.json \[line 3\]: invalid JSON"):
        read(tiny, "pdpp")


def test_missing_inputs(tmp_path):
    with pytest.raises(InputError, match="no COIN.json and no PDPP split files"):
        read(tmp_path, "official")
    with pytest.raises(InputError, match="not found"):
        read(tmp_path / "absent", "official")
