"""KEPP's procedure knowledge graph and its path retrieval, for any horizon.

Edge ``a -> b`` weighs how often ``b`` directly follows ``a`` in the train videos, normalised over
``a``'s out-edges; retrieval returns the ``k`` most probable walks of exactly T actions. A dynamic
program makes the search exact at O(T · edges · k), with brute force's ties and floats.
Details: docs/planners/kepp.md#what-it-is-following-its-code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from clad.planners.schema.viterbi import row_normalise

TOP_K = 2  # KEPP keeps the two most probable walks


@dataclass(frozen=True)
class Walk:
    actions: tuple[int, ...]  # [T] action indices, start first
    probability: float  # product of the edge weights along the walk


@dataclass(frozen=True)
class KnowledgeGraph:
    """Row-normalised out-edges over A actions."""

    weights: np.ndarray  # float64 [A, A]; row a sums to 1, or is all zero (no out-edges)

    @classmethod
    def from_counts(
        cls,
        from_action: Sequence[int],
        to_action: Sequence[int],
        count: Sequence[int],
        n_actions: int,
    ) -> KnowledgeGraph:
        """From the rows of a transitions table (``from_action``, ``to_action``, ``count``)."""
        counts = np.zeros((n_actions, n_actions), np.float64)
        np.add.at(
            counts, (np.asarray(from_action), np.asarray(to_action)), np.asarray(count, np.float64)
        )
        return cls.from_matrix(counts)

    @classmethod
    def from_matrix(cls, counts: np.ndarray) -> KnowledgeGraph:
        """From counts [A, A] (row a: how often each action follows a), normalised per row."""
        return cls(row_normalise(counts))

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
        beams: dict[int, list[Walk]] = {start: [Walk((start,), 1.0)]}
        for _ in range(length - 1):
            grown: dict[int, list[Walk]] = {}
            for u, walks in beams.items():
                for v in successors[u]:
                    weight = float(self.weights[u, v])
                    grown.setdefault(int(v), []).extend(
                        Walk((*w.actions, int(v)), w.probability * weight) for w in walks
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
    return sorted(walks, key=lambda w: (-w.probability, w.actions))[:k]
