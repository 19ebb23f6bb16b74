"""KEPP's knowledge graph: normalisation, the exact top-k walk search, the fallbacks."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import test_kepp_graph as kepp_graph
from hypothesis import given, settings
from hypothesis import strategies as st
from test_kepp_graph import store  # noqa: F401  (the fixture: real CrossTask annotations)

from clad.planners.kepp.graph import KnowledgeGraph, Walk
from pipeline.stages.transitions import build_transitions


def brute_force(graph: KnowledgeGraph, start: int, end: int, length: int, k: int) -> list[Walk]:
    """Every walk of ``length`` actions, scored left to right, sorted, the first ``k``."""
    walks = []
    for middle in itertools.product(range(graph.n_actions), repeat=length - 2):
        actions = (start, *middle, end)
        probability = 1.0
        for a, b in itertools.pairwise(actions):
            probability *= float(graph.weights[a, b])
        if probability > 0:
            walks.append(Walk(actions, probability))
    return sorted(walks, key=lambda w: (-w.probability, w.actions))[:k]


def test_out_edges_are_normalised_per_node():
    graph = KnowledgeGraph.from_counts([0, 0, 1, 1], [1, 2, 1, 0], [3, 1, 2, 2], n_actions=3)
    assert graph.weights.tolist() == [[0.0, 0.75, 0.25], [0.5, 0.5, 0.0], [0.0, 0.0, 0.0]]


def test_top_two_walks_by_hand():
    # 0 -> 1 (0.75) -> 2 (1.0) beats 0 -> 2 (0.25) -> 2 (self-loop 1.0)
    graph = KnowledgeGraph.from_counts([0, 0, 1, 2], [1, 2, 2, 2], [3, 1, 5, 4], n_actions=3)
    walks = graph.top_walks(0, 2, 3)
    assert [w.actions for w in walks] == [(0, 1, 2), (0, 2, 2)]
    assert walks[0].probability == pytest.approx(0.75)


def test_fallbacks_no_walk_and_one_walk():
    graph = KnowledgeGraph.from_counts([0, 1], [1, 2], [1, 1], n_actions=4)
    assert graph.paths(0, 3, 4) == ((0, 0, 3, 3), (0, 0, 3, 3))
    assert graph.paths(0, 3, 3) == ((0, 0, 3), (0, 0, 3))
    assert graph.paths(0, 2, 3) == ((0, 1, 2), (0, 1, 2))  # the one walk, duplicated


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    st.integers(2, 5).flatmap(
        lambda n: st.tuples(
            st.just(n),
            st.lists(st.integers(0, 3), min_size=n * n, max_size=n * n),
            st.integers(0, n - 1),
            st.integers(0, n - 1),
            st.integers(2, 6),
            st.integers(1, 3),
        )
    )
)
def test_search_equals_brute_force(case):
    n, counts, start, end, length, k = case
    grid = np.asarray(counts).reshape(n, n)
    src, dst = np.nonzero(grid)
    graph = KnowledgeGraph.from_counts(src, dst, grid[src, dst], n_actions=n)
    assert graph.top_walks(start, end, length, k) == brute_force(graph, start, end, length, k)


def test_scales_to_coin_sizes():
    rng = np.random.default_rng(0)
    n, edges = 778, 2226  # COIN's released graph
    src, dst = rng.integers(0, n, edges), rng.integers(0, n, edges)
    graph = KnowledgeGraph.from_counts(src, dst, np.ones(edges, int), n_actions=n)
    for length in range(3, 7):
        for walk in graph.top_walks(int(src[0]), int(dst[1]), length):
            assert len(walk.actions) == length


def _graph(store, ties: bool) -> KnowledgeGraph:  # noqa: F811
    table = store.read_table("crosstask", "transitions").to_pydict()
    order = table["first_seen"] if ties else None
    rows = table["from_action"], table["to_action"], table["count"]
    return KnowledgeGraph.from_counts(*rows, n_actions=105, first_seen=order)


@pytest.mark.skipif(not kepp_graph.FIXTURES.is_dir(), reason="needs ../shared/fixtures")
def test_retrieval_equals_kepps_code_on_every_query_ties_included(store):  # noqa: F811
    build_transitions(store, "crosstask", videos="kept")  # KEPP's graph videos
    queries = json.loads(kepp_graph.KEPP_PATHS.read_text())
    graph = _graph(store, ties=True)
    for start, end, *paths in queries:
        assert [list(p) for p in graph.paths(start, end, 4)] == paths, (start, end)
    by_id = _graph(store, ties=False)  # ties to the smaller action id: 10 queries differ
    assert sum([list(p) for p in by_id.paths(s, e, 4)] != paths for s, e, *paths in queries) == 10
