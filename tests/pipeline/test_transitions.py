"""The transitions stage: consecutive action pairs of the train videos, versioned like every stage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.stages.transitions import build_transitions, count_pairs
from pipeline.store import Store

FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures"
CROSSTASK = FIXTURES / "crosstask" / "crosstask_release"
SMALL = Path(__file__).parents[1] / "data" / "ingest" / "crosstask"


def _ingest(raw: Path, store: Path, *extra: str) -> None:
    result = CliRunner().invoke(
        main, ["ingest", "crosstask", "--raw", str(raw), "--store", str(store), *extra]
    )
    assert result.exit_code == 0, result.output


def test_count_pairs_by_hand():
    videos = np.array(["b", "a", "a", "a", "b", "c", "c"])
    order = np.array([1, 2, 0, 1, 0, 0, 1])
    actions = np.array([2, 1, 0, 1, 2, 0, 0])
    # a: 0 1 1 -> (0,1), (1,1); b: 2 2 -> (2,2); c is not counted
    pairs = count_pairs(videos, order, actions, ["a", "b"], n_actions=3)
    assert pairs.tolist() == [[0, 1, 1, 0], [1, 1, 1, 1], [2, 2, 1, 2]]
    # scanned b first, its pair is seen first; the rows stay sorted by (from, to)
    pairs = count_pairs(videos, order, actions, ["b", "a"], n_actions=3)
    assert pairs.tolist() == [[0, 1, 1, 1], [1, 1, 1, 2], [2, 2, 1, 0]]


@pytest.mark.skipif(not CROSSTASK.is_dir(), reason="needs ../shared/fixtures")
def test_crosstask_pdpp_train_graph_equals_kepps(tmp_path):
    store = tmp_path / "s.zarr"
    _ingest(CROSSTASK, store)
    result = CliRunner().invoke(
        main, ["transitions", "--dataset", "crosstask", "--store", str(store)]
    )
    assert result.exit_code == 0, result.output
    table = Store(store).read_table("crosstask", "transitions")
    src, dst = table["from_action"].to_numpy(), table["to_action"].to_numpy()
    # KEPP's released CrossTask graph: 105 nodes, 755 edges, 89 of them self-loops
    assert table.num_rows == 755
    assert int((src == dst).sum()) == 89
    assert len(np.union1d(src, dst)) == 105
    assert "755 pairs (89 self-loops) over 105 actions" in result.output


def test_rerun_is_up_to_date_and_reingest_makes_it_stale(tmp_path):
    store_dir = tmp_path / "s.zarr"
    _ingest(SMALL, store_dir, "--split", str(SMALL.parent / "crosstask_split.txt"))
    store = Store(store_dir)
    first = build_transitions(store, "crosstask")
    assert not first.skipped and first.n_pairs > 0
    manifest = (store_dir / "crosstask" / "manifest.json").read_bytes()
    assert build_transitions(store, "crosstask").skipped
    assert (store_dir / "crosstask" / "manifest.json").read_bytes() == manifest
    counts = store.read_table("crosstask", "transitions")["count"].to_numpy()
    assert counts.min() >= 1 and counts.sum() == first_pairs_total(store)
    _ingest(SMALL, store_dir, "--split", "random:0.5:1")  # another split: other train videos
    again = build_transitions(store, "crosstask")
    assert not again.skipped
    assert again.n_videos == sum(
        v["split"] == "train" for v in store.read_table("crosstask", "videos").to_pylist()
    )


def first_pairs_total(store: Store) -> int:
    """Consecutive pairs of the train videos, counted the slow way."""
    videos = store.read_table("crosstask", "videos").to_pylist()
    train = {v["video_id"] for v in videos if v["split"] == "train"}
    steps = store.read_table("crosstask", "steps").to_pylist()
    lengths: dict[str, int] = {}
    for row in steps:
        if row["video_id"] in train:
            lengths[row["video_id"]] = lengths.get(row["video_id"], 0) + 1
    return sum(n - 1 for n in lengths.values())


def test_without_ingest_is_one_line_and_writes_nothing(tmp_path):
    store = tmp_path / "s.zarr"
    result = CliRunner().invoke(
        main, ["transitions", "--dataset", "crosstask", "--store", str(store)]
    )
    assert result.exit_code == 1
    assert len(result.output.strip().splitlines()) == 1
    assert "no ingest stage" in result.output
    assert not (store / "crosstask" / "tables").exists()
