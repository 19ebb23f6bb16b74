"""CrossTask reader: the real release, a hand-made tiny release, and every kind of bad input."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import pytest

from pipeline.sources.base import IngestConfig, get_source
from schemas import InputError

TINY = Path(__file__).parents[1] / "data" / "ingest"
FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "crosstask"
RELEASE = FIXTURES / "crosstask_release"
needs_fixtures = pytest.mark.skipif(not RELEASE.is_dir(), reason="no shared CrossTask fixtures")


def read(raw: Path, split: str = "pdpp", **options):
    return get_source("crosstask").read(IngestConfig("crosstask", raw, split, options))


def splits_of(ingested) -> Counter:
    return Counter(ingested.videos.column("split").to_pylist())


@pytest.fixture(scope="module")
def release():
    if not RELEASE.is_dir():
        pytest.skip("no shared CrossTask fixtures")
    return read(RELEASE)


@pytest.fixture
def tiny(tmp_path) -> Path:
    return Path(shutil.copytree(TINY / "crosstask", tmp_path / "crosstask_release"))


# -- the real release ---------------------------------------------------------------------
@needs_fixtures
def test_release_counts_and_pdpp_split(release):
    counts = {name: table.num_rows for name, table in release.tables().items()}
    assert counts == {"tasks": 18, "actions": 105, "videos": 2750, "steps": 20919}
    assert splits_of(release) == {"train": 1943, "test": 805, "val": 2}
    val = release.videos.filter(release.videos.column("split").to_numpy(False) == "val")
    assert sorted(val.column("feature_stem").to_pylist()) == [
        "105222_rzxVluau83Q",
        "91515_BanqwWgLqt8",
    ]
    assert any("split 'val'" in note for note in release.notes)
    assert release.drop_rule == "any_start_beyond"


@needs_fixtures
def test_merged_vocabulary_equals_pdpp_actions_one_hot(release):
    expected = json.loads((FIXTURES / "pdpp_split" / "actions_one_hot.json").read_text())
    actions = release.actions.to_pylist()
    derived = {key: a["action_index"] for a in actions for key in a["keys"]}
    assert derived == expected
    assert actions[0]["description"] == "pour water"
    assert len(actions[0]["task_index"]) > 1  # shared by several tasks


@needs_fixtures
def test_release_per_task_vocabulary_and_official_split():
    per_task = read(RELEASE, "official", vocabulary="per-task")
    assert per_task.actions.num_rows == 133
    assert splits_of(per_task) == {"train": 2750 - 360, "test": 360}


@needs_fixtures
def test_release_videos_carry_task_stem_and_source(release):
    row = release.videos.slice(0, 1).to_pylist()[0]
    task_key = release.tasks.column("task_key")[row["task_index"]].as_py()
    assert row["feature_stem"] == f"{task_key}_{row['video_id']}"
    assert row["source"] == f"annotations/{row['feature_stem']}.csv"
    assert row["fps"] == 1.0 and row["n_frames"] is None


# -- a tiny hand-made release -------------------------------------------------------------
def test_tiny_merged_vocabulary_and_steps_in_file_order(tiny):
    ingested = read(tiny, "official")
    assert ingested.actions.column("description").to_pylist() == [
        "pour water",
        "stir",
        "cut lemon",
    ]
    assert ingested.actions.column("task_index").to_pylist() == [[0, 1], [0], [0, 1]]
    assert ingested.actions.column("keys").to_pylist()[0] == ["100_1", "200_2"]
    steps = [s for s in ingested.steps.to_pylist() if s["video_id"] == "vidA"]
    # overlapping segments and a repeated step, exactly as in the file
    assert [(s["order"], s["action_index"], s["start_s"], s["end_s"]) for s in steps] == [
        (0, 0, 0.5, 4.0),
        (1, 1, 3.0, 6.5),
        (2, 0, 6.0, 8.0),
    ]
    assert ingested.videos.column("video_id").to_pylist() == ["vidA", "vid_B", "vidC", "vidD"]
    assert dict(
        zip(
            ingested.videos.column("video_id").to_pylist(),
            ingested.videos.column("split").to_pylist(),
            strict=True,
        )
    ) == {
        "vidA": "train",
        "vid_B": "test",
        "vidC": "train",
        "vidD": "test",
    }


def test_tiny_per_task_vocabulary(tiny):
    ingested = read(tiny, "official", vocabulary="per-task")
    assert ingested.actions.column("keys").to_pylist() == [
        ["100_1"],
        ["100_2"],
        ["100_3"],
        ["200_1"],
        ["200_2"],
    ]
    vid_c = [s["action_index"] for s in ingested.steps.to_pylist() if s["video_id"] == "vidC"]
    assert vid_c == [4, 3]


def test_split_file_and_random_split(tiny):
    by_file = read(tiny, str(TINY / "crosstask_split.txt"))
    got = dict(
        zip(
            by_file.videos.column("video_id").to_pylist(),
            by_file.videos.column("split").to_pylist(),
            strict=True,
        )
    )
    assert got == {"vidA": "test", "vid_B": "train", "vidC": "val", "vidD": "train"}
    assert TINY / "crosstask_split.txt" in by_file.input_files
    first, again = read(tiny, "random:0.5:3"), read(tiny, "random:0.5:3")
    assert first.videos.equals(again.videos)
    # stratified per task: each task's two videos go one to train, one to test
    pairs = Counter(
        zip(
            first.videos.column("task_index").to_pylist(),
            first.videos.column("split").to_pylist(),
            strict=True,
        )
    )
    assert pairs == {(0, "train"): 1, (0, "test"): 1, (1, "train"): 1, (1, "test"): 1}


def test_pdpp_split_on_another_release_fails_clearly(tiny):
    with pytest.raises(InputError, match="not in the annotations.*--split random"):
        read(tiny, "pdpp")


# -- bad input ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("file", "text", "pattern"),
    [
        ("annotations/100_vidA.csv", "1,0.5,4.0\n2,3.0\n", r"100_vidA.csv \[line 2\]: 2 fields"),
        (
            "annotations/100_vidA.csv",
            "1,0.5,4.0\n9,3.0,4.0\n",
            r"\[line 2\]: unknown step number '9'",
        ),
        ("annotations/100_vidA.csv", "1,5.0,4.0\n", r"\[line 1\]: end 4 is before start 5"),
        ("annotations/100_vidA.csv", "1,abc,4.0\n", r"\[line 1\]: start 'abc' is not a number"),
        ("annotations/100_vidA.csv", "1,1_0,14\n", r"\[line 1\]: start '1_0' is not a number"),
        ("annotations/100_vidA.csv", "1,0,nan\n", r"\[line 1\]: end 'nan' is not a number"),
        ("annotations/100_vidA.csv", "1,0,inf\n", r"\[line 1\]: end 'inf' is not a number"),
        ("annotations/100_vidA.csv", "1,0,0x10\n", r"\[line 1\]: end '0x10' is not a number"),
        ("annotations/100_vidA.csv", "1,0,\u0661\n", r"\[line 1\]: end '\u0661' is not a number"),
        (
            "tasks_primary.txt",
            "100\nMake Tea\nurl\n\u00b2\na,b\n",
            r"\[line 1\]: step count '\u00b2'",
        ),
        ("annotations/100_vidA.csv", "\n", r"100_vidA.csv: no annotated steps"),
        ("annotations/999_vidZ.csv", "1,0,1\n", r"999_vidZ.csv \[file name\]: task 999 is not in"),
        ("annotations/novideo.csv", "1,0,1\n", r"novideo.csv \[file name\]: name is not"),
        ("tasks_primary.txt", "100\nMake Tea\nurl\n4\na,b\n", r"\[line 1\]: step count '4' but 2"),
        ("tasks_primary.txt", "100\nMake Tea\n3\na,b,c\n", r"\[line 1\]: task record has 4 lines"),
    ],
)
def test_bad_input_names_file_and_line(tiny, file, text, pattern):
    (tiny / file).write_text(text)
    with pytest.raises(InputError, match=pattern):
        read(tiny, "official")


def test_a_utf8_bom_is_not_part_of_the_first_step(tiny):
    plain = read(tiny, "official")
    for path in [tiny / "tasks_primary.txt", *sorted((tiny / "annotations").glob("*.csv"))]:
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    bom = read(tiny, "official")
    assert bom.steps.equals(plain.steps) and bom.actions.equals(plain.actions)


def test_plain_decimals_and_exponents_are_times(tiny):
    (tiny / "annotations/100_vidA.csv").write_text("1, .5 ,4.\n2,+3,6.5e0\n")
    steps = read(tiny, "official").steps.to_pylist()
    times = [(s["start_s"], s["end_s"]) for s in steps if s["video_id"] == "vidA"]
    assert times == [(0.5, 4.0), (3.0, 6.5)]


def test_missing_files_and_empty_directory(tiny):
    (tiny / "videos_val.csv").unlink()
    with pytest.raises(InputError, match=r"videos_val.csv: file not found"):
        read(tiny, "official")
    for csv in (tiny / "annotations").iterdir():
        csv.unlink()
    with pytest.raises(InputError, match=r"annotations: no annotation csvs"):
        read(tiny, "official")
    (tiny / "tasks_primary.txt").unlink()
    with pytest.raises(InputError, match=r"tasks_primary.txt: file not found"):
        read(tiny, "official")


@pytest.mark.parametrize(
    ("split", "pattern"),
    [
        ("random:1.5", "strictly between 0 and 1"),
        ("random:x", "FRAC must be a number"),
        ("random:0.5:1:2", "expected random"),
        ("nonsense", "unknown split 'nonsense'; expected pdpp, plate, official, random"),
    ],
)
def test_bad_split_specs(tiny, split, pattern):
    with pytest.raises(InputError, match=pattern):
        read(tiny, split)


def test_bad_split_file_lines(tiny, tmp_path):
    split_file = tmp_path / "split.txt"
    split_file.write_text("vidA\nvidQ\n")
    with pytest.raises(InputError, match=r"split.txt \[line 2\]: video 'vidQ' is not"):
        read(tiny, str(split_file))
    split_file.write_text("vidA,holdout\n")
    with pytest.raises(InputError, match=r"\[line 1\]: unknown split 'holdout'"):
        read(tiny, str(split_file))


def test_bad_vocabulary_option(tiny):
    with pytest.raises(InputError, match="'per-step'"):
        read(tiny, "official", vocabulary="per-step")
