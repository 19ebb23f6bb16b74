"""KEPP's CrossTask graph from the real annotations: its videos, its counts, its edge order.

KEPP's ``PKG/graph_creation.py`` builds the graph from ``PKG/data/train_graph_lists/crossTask/
training_action_list.txt``: PDPP's train list (in its order) less the 22 videos below, i.e. the
1,921 train videos PDPP's curation keeps. The figures pinned here were computed outside the
tree from that file with KEPP's loop, and agree with its released pickled graphs
(``PKG/graphs/CrossTaskHow/{weighted_graph,out_edge_N_graph}/trained_graph.pkl``: the same 755
edges, the same counts, and every action's successors in the same order). The feature lengths
are not in the fixtures, so the test gives the 22 videos none and every other one enough.

``kepp_crosstask_t4_paths.json`` (tests/data/peers) holds, for each of the 758 distinct
(start, end) queries of KEPP's released T = 4 plan lists (``PKG/data/outputs/CrossTaskHow/T4/
{train,test}_list.json``: ``pred_list`` ends, ``graph_action_path``), the two paths its code
returned. ``kepp_top2`` below is that search as its ``find_top_n_paths`` /
``validate_graph_final`` describe it, written here over the stored table: a depth-first
enumeration of the 4-action walks, each action's successors in the order their edges were
first seen, a stable sort by the product of out-normalised weights.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pyarrow as pa
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.stages.transitions import build_transitions, counted_videos
from pipeline.store import StageRecord, Store
from schemas import StoreError
from schemas.tables import DROP_RULE_KEY

FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "crosstask"
KEPP_PATHS = Path(__file__).resolve().parents[1] / "data" / "peers" / "kepp_crosstask_t4_paths.json"
pytestmark = pytest.mark.skipif(not FIXTURES.is_dir(), reason="needs ../shared/fixtures")

# PDPP train videos missing from KEPP's training_action_list.txt (no features, or dropped)
NOT_IN_KEPP = frozenset(
    {
        "bUftQkVcdIQ",
        "oDYI2Jf_F28",
        "29dN4svdg5Y",
        "9XKYoe7BGgI",
        "VJOE9rDhC6E",
        "x2ZN8cW7WKQ",
        "Vzq2iz_v-z4",
        "nlsHB3c3fCw",
        "O-wLurZLdZw",
        "Aq3G8rLJxBQ",
        "6Bybi0OsxaM",
        "72RTYY1a7z4",
        "ygusN-Vll20",
        "EivBPahDshc",
        "heQOXeUWX0w",
        "wiLnkwytkCI",
        "7Z_Nb38CvLA",
        "VSWOyOyykIg",
        "Oy9LroX_RpI",
        "ylRpEJ5CKik",
        "aik2x6p4JLw",
        "Nxok_XFt3es",
    }
)
# sha256 of "from,to;from,to;..." over KEPP's edges in the order its graph added them
KEPP_EDGE_ORDER = "6339ccc6155cc0b3b52584d6cb5e4c26744340f27de31f3061798804780a7580"
KEPP_FIRST_EDGES = [(2, 0), (0, 5), (5, 0), (0, 4), (4, 5), (5, 4)]


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    """The real CrossTask annotations, PDPP's split, and feature lengths for all but the 22."""
    root = tmp_path_factory.mktemp("kepp") / "s.zarr"
    raw = FIXTURES / "crosstask_release"
    result = CliRunner().invoke(
        main, ["ingest", "crosstask", "--raw", str(raw), "--store", str(root)]
    )
    assert result.exit_code == 0, result.output
    store = Store(root)
    _set_lengths(store, lambda vid, last_end: 0 if vid in NOT_IN_KEPP else last_end + 5)
    return store


def _set_lengths(store: Store, length) -> None:
    """Write n_frames as a features stage would (``length(video, ceil(latest end))``)."""
    videos = store.read_table("crosstask", "videos")
    latest: dict[str, int] = {}
    for row in store.read_table("crosstask", "steps").to_pylist():
        vid = row["video_id"]
        latest[vid] = max(latest.get(vid, 0), math.ceil(row["end_s"]))
    n = [length(v, latest[v]) or None for v in videos["video_id"].to_pylist()]
    column = videos.schema.get_field_index("n_frames")
    videos = videos.set_column(column, "n_frames", pa.array(n, pa.int32()))
    meta = {DROP_RULE_KEY: store.table_metadata("crosstask", "videos")[DROP_RULE_KEY]}
    store.write_tables("crosstask", {"videos": videos}, extra_metadata={"videos": meta})
    store.commit("crosstask", StageRecord("features", inputs={}, params={"test": True}))


def _edges(store: Store) -> dict[tuple[int, int], tuple[int, int]]:
    rows = store.read_table("crosstask", "transitions").to_pylist()
    return {(r["from_action"], r["to_action"]): (r["count"], r["first_seen"]) for r in rows}


def test_the_graph_from_the_kept_videos_is_kepps(store):
    result = build_transitions(store, "crosstask", videos="kept")
    assert (result.n_videos, result.n_pairs, result.n_self_loops) == (1921, 755, 89)
    edges = _edges(store)
    assert sum(count for count, _ in edges.values()) == 12691
    order = sorted(edges, key=lambda e: edges[e][1])
    assert order[:6] == KEPP_FIRST_EDGES
    spelled = ";".join(f"{a},{b}" for a, b in order)
    assert hashlib.sha256(spelled.encode()).hexdigest() == KEPP_EDGE_ORDER
    assert store.table_metadata("crosstask", "transitions")["videos"] == "kept"
    table = store.read_table("crosstask", "transitions")
    pairs = list(zip(table["from_action"].to_pylist(), table["to_action"].to_pylist(), strict=True))
    assert pairs == sorted(pairs)  # rows stay in (from, to) order for older readers


def test_all_train_videos_give_83_other_counts(store):
    build_transitions(store, "crosstask", videos="kept")
    kept = _edges(store)
    result = build_transitions(store, "crosstask", videos="train")
    assert not result.skipped and result.n_videos == 1943
    every = _edges(store)
    assert set(every) == set(kept) and sum(c for c, _ in every.values()) == 12791
    assert sum(every[e][0] != kept[e][0] for e in every) == 83


def test_videos_are_scanned_in_the_train_lists_order(store):
    listed = store.read_table("crosstask", "videos").to_pylist()
    train = sorted((v for v in listed if v["split"] == "train"), key=lambda v: v["list_position"])
    assert [v["list_position"] for v in train] == list(range(1943))
    assert counted_videos(store, "crosstask", "train") == [v["video_id"] for v in train]
    assert train[0]["video_id"] == "DUhlrNEsKys"  # the first entry of PDPP's train_list.json
    assert {v["list_position"] for v in listed if v["split"] == "val"} == {None}


def test_kept_applies_the_drop_rule_and_features_does_not(store, tmp_path):
    vid = "DUhlrNEsKys"  # KEPP's first video; its steps start after 5 s
    _set_lengths(store, lambda v, end: 0 if v in NOT_IN_KEPP else (5 if v == vid else end + 5))
    try:
        assert vid not in counted_videos(store, "crosstask", "kept")  # steps start beyond 5
        assert vid in counted_videos(store, "crosstask", "features")
        assert len(counted_videos(store, "crosstask", "features")) == 1921
    finally:
        _set_lengths(store, lambda v, end: 0 if v in NOT_IN_KEPP else end + 5)


def test_kept_needs_the_feature_lengths(tmp_path):
    root = tmp_path / "s.zarr"
    raw = FIXTURES / "crosstask_release"
    CliRunner().invoke(main, ["ingest", "crosstask", "--raw", str(raw), "--store", str(root)])
    with pytest.raises(StoreError, match="no features stage: run clad-data features import"):
        build_transitions(Store(root), "crosstask", videos="kept")
    assert not Store(root).has_table("crosstask", "transitions")
    assert build_transitions(Store(root), "crosstask").n_videos == 1943


def test_cli_counts_the_kept_videos(store):
    args = ["transitions", "--dataset", "crosstask", "--videos", "kept", "--store", store.url]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "755 pairs (89 self-loops) over 105 actions from 1921 train videos" in result.output
    assert "(videos: kept; " in result.output


def kepp_top2(edges: dict[tuple[int, int], tuple[int, int]], start: int, end: int, by: str):
    """KEPP's two paths from ``start`` to ``end`` (module docstring); ``by`` orders each
    action's successors: ``first_seen`` (KEPP's graph) or ``id``."""
    totals: dict[int, int] = {}
    for (a, _), (count, _) in edges.items():
        totals[a] = totals.get(a, 0) + count
    key = (lambda e: edges[e][1]) if by == "first_seen" else (lambda e: e[1])
    successors: dict[int, list[int]] = {}
    for a, b in sorted(edges, key=key):
        successors.setdefault(a, []).append(b)
    walks = []
    for b in successors.get(start, []):
        for c in successors.get(b, []):
            if end in successors.get(c, []):
                path = [start, b, c, end]
                weight = 1.0
                for a, z in zip(path, path[1:], strict=False):
                    weight *= edges[(a, z)][0] / totals[a]
                walks.append((path, weight))
    best = [path for path, _ in sorted(walks, key=lambda w: w[1], reverse=True)[:2]]
    if not best:
        return [[start, start, end, end]] * 2
    return best if len(best) == 2 else best * 2


def test_kepps_search_on_the_table_returns_its_released_paths_ties_included(store):
    build_transitions(store, "crosstask", videos="kept")
    edges = _edges(store)
    queries = json.loads(KEPP_PATHS.read_text())
    assert len(queries) == 758
    for start, end, *paths in queries:
        assert kepp_top2(edges, start, end, "first_seen") == paths, (start, end)
    by_id = sum(kepp_top2(edges, s, e, "id") != paths for s, e, *paths in queries)
    assert by_id == 10  # ties broken by action id instead: these queries differ
