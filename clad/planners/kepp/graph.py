"""KEPP's procedure knowledge graph and its path retrieval, for any horizon.

Edge ``a -> b`` weighs how often ``b`` directly follows ``a`` in the train videos, normalised over
``a``'s out-edges; retrieval returns the ``k`` most probable walks of exactly T actions. A dynamic
program makes the search exact at O(T · edges · k), with brute force's ties and floats.
Details: docs/planners/kepp.md#what-it-is-following-its-code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from clad.planners.schema.viterbi import row_normalise

TOP_K = 2  # KEPP keeps the two most probable walks
UNSEEN = np.iinfo(np.int64).max  # the rank of an edge that never occurs


@dataclass(frozen=True)
class Walk:
    actions: tuple[int, ...]  # [T] action indices, start first
    probability: float  # product of the edge weights along the walk
    # what breaks a tie of probabilities, smaller first: the first-seen rank of each edge along
    # the walk (KEPP's DFS visits successors in the order their edges entered its graph), or
    # without an edge order the actions themselves (the lexicographically smaller walk)
    ties: tuple[int, ...] = field(default=(), compare=False)


@dataclass(frozen=True)
class KnowledgeGraph:
    """Row-normalised out-edges over A actions."""

    weights: np.ndarray  # float64 [A, A]; row a sums to 1, or is all zero (no out-edges)
    # int64 [A, A]: edge a -> b's rank in the order the edges were first seen (the transitions
    # table's first_seen); None: ties go to the lexicographically smaller walk
    order: np.ndarray | None = None

    @classmethod
    def from_counts(
        cls,
        from_action: Sequence[int],
        to_action: Sequence[int],
        count: Sequence[int],
        n_actions: int,
        first_seen: Sequence[int] | None = None,
    ) -> KnowledgeGraph:
        """From the rows of a transitions table (``from_action``, ``to_action``, ``count`` and,
        for KEPP's tie order, ``first_seen``)."""
        pairs = (np.asarray(from_action), np.asarray(to_action))
        counts = np.zeros((n_actions, n_actions), np.float64)
        np.add.at(counts, pairs, np.asarray(count, np.float64))
        order = None
        if first_seen is not None:
            order = np.full((n_actions, n_actions), UNSEEN, np.int64)
            order[pairs] = np.asarray(first_seen, np.int64)
        return cls.from_matrix(counts, order)

    @classmethod
    def from_matrix(cls, counts: np.ndarray, order: np.ndarray | None = None) -> KnowledgeGraph:
        """From counts [A, A] (row a: how often each action follows a), normalised per row."""
        return cls(row_normalise(counts), order)

    @property
    def n_actions(self) -> int:
        return int(self.weights.shape[0])

    def top_walks(self, start: int, end: int, length: int, k: int = TOP_K) -> list[Walk]:
        """The ``k`` most probable walks of exactly ``length`` actions from ``start`` to ``end``."""
        return self.walks_from(start, length, k).get(end, [])

    def walks_from(self, start: int, length: int, k: int = TOP_K) -> dict[int, list[Walk]]:
        """The ``k`` most probable walks of exactly ``length`` actions from ``start`` to every
        action they can end at: one search serves every end (a planner caches it per start)."""
        if length < 1:
            raise ValueError(f"length: a walk has at least one action, got {length}")
        successors = [np.flatnonzero(row) for row in self.weights]
        first = () if self.order is not None else (start,)
        beams: dict[int, list[Walk]] = {start: [Walk((start,), 1.0, first)]}
        for _ in range(length - 1):
            grown: dict[int, list[Walk]] = {}
            for u, walks in beams.items():
                for v in successors[u]:
                    weight = float(self.weights[u, v])
                    tie = int(v) if self.order is None else int(self.order[u, v])
                    grown.setdefault(int(v), []).extend(
                        Walk((*w.actions, int(v)), w.probability * weight, (*w.ties, tie))
                        for w in walks
                    )
            beams = {v: _best(walks, k) for v, walks in grown.items()}
        return beams

    def paths(self, start: int, end: int, length: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """KEPP's two retrieved paths, with its fallbacks (:func:`kepp_paths`)."""
        return kepp_paths(self.top_walks(start, end, length, TOP_K), start, end, length)


def kepp_paths(
    walks: list[Walk], start: int, end: int, length: int
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The two paths KEPP retrieves from the best ``walks`` from ``start`` to ``end``.

    No walk: ``[s, s, …, e, e]`` (the first ceil(T/2) actions ``s``, the rest ``e``) for both;
    one walk: that walk twice.
    """
    if not walks:
        half = (length + 1) // 2
        fallback = (start,) * half + (end,) * (length - half)
        return fallback, fallback
    first = walks[0].actions
    return first, (walks[1].actions if len(walks) > 1 else first)


def _best(walks: list[Walk], k: int) -> list[Walk]:
    # extending by one edge appends the same tie key to every walk from a node, so the k best
    # at each step contain the k best of the next: the search stays exact, ties included
    return sorted(walks, key=lambda w: (-w.probability, w.ties))[:k]
