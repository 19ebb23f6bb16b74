"""Baseline planners evaluated on the same store and windows as CLAD (docs/design.md §5).

- ``random_plans``: every action uniform over the vocabulary, from one seeded generator.
- ``NearestNeighbourPlanner``: the plan of the training window whose ``[o_s, o_g]`` is nearest
  (cosine or L2 on the raw observations), a memorisation baseline with no learning.
- ``with_gt_ends``: the paper's fairness protocol. Baselines cannot read the start and goal
  descriptions CLAD is given, so after prediction their first and last actions are replaced by
  the ground truth ``a_1`` and ``a_T``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Distance = Literal["cosine", "l2"]


def random_plans(n_windows: int, horizon: int, n_actions: int, seed: int) -> np.ndarray:
    """int64 ``[N, T]`` actions drawn uniformly from ``0..n_actions-1``."""
    if n_actions < 1 or horizon < 1 or n_windows < 0:
        raise ValueError(f"bad sizes: N={n_windows}, T={horizon}, A={n_actions}")
    rng = np.random.default_rng(seed)
    return rng.integers(0, n_actions, size=(n_windows, horizon), dtype=np.int64)


def with_gt_ends(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """A copy of ``pred`` ``[N, T]`` whose first and last actions are those of ``gt``."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must both be [N, T]")
    out = pred.copy()
    out[:, 0] = gt[:, 0]
    out[:, -1] = gt[:, -1]
    return out


@dataclass(frozen=True)
class NeighbourResult:
    """For each query window: the predicted plan and the train row it was copied from."""

    actions: np.ndarray  # int64 [B, T]
    neighbour: np.ndarray  # int64 [B], row of the train arrays
    distance: np.ndarray  # float32 [B], L2 distance or 1 - cosine similarity


class NearestNeighbourPlanner:
    """Predict the plan of the nearest training window in ``[o_s, o_g]`` space.

    Distances are computed for blocks of ``chunk`` queries against blocks of ``chunk`` train
    windows, keeping a running best, so memory stays at ``chunk x chunk`` floats however large
    either side is. Ties go to the lowest train row.
    """

    def __init__(
        self,
        train_obs: np.ndarray,
        train_actions: np.ndarray,
        distance: Distance = "cosine",
        chunk: int = 2048,
    ):
        """``train_obs`` float ``[N, 2, O]``, ``train_actions`` int ``[N, T]``."""
        if distance not in ("cosine", "l2"):
            raise ValueError(f"distance must be 'cosine' or 'l2', got {distance!r}")
        if len(train_obs) == 0 or len(train_obs) != len(train_actions):
            raise ValueError(f"{len(train_obs)} train observations for {len(train_actions)} plans")
        self.distance = distance
        self.chunk = chunk
        self.keys = self._keys(train_obs)
        self.key_sq = np.einsum("nd,nd->n", self.keys, self.keys)
        self.actions = np.asarray(train_actions, dtype=np.int64)

    def _keys(self, obs: np.ndarray) -> np.ndarray:
        """``[N, 2, O]`` -> float32 ``[N, 2O]``, unit length for cosine."""
        keys = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
        if self.distance == "cosine":
            norms = np.linalg.norm(keys, axis=1, keepdims=True)
            keys = keys / np.maximum(norms, 1e-12)
        return keys

    def _block_distance(self, queries: np.ndarray, q_sq: np.ndarray, lo: int, hi: int):
        """Distances ``[b, hi - lo]`` of a query block to train rows ``lo:hi``."""
        dots = queries @ self.keys[lo:hi].T
        if self.distance == "cosine":
            return 1.0 - dots
        sq = q_sq[:, None] + self.key_sq[None, lo:hi] - 2.0 * dots
        return np.sqrt(np.maximum(sq, 0.0))

    def _nearest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q_sq = np.einsum("nd,nd->n", queries, queries)
        best = np.full(len(queries), np.inf, dtype=np.float32)
        arg = np.zeros(len(queries), dtype=np.int64)
        for lo in range(0, len(self.keys), self.chunk):
            dist = self._block_distance(queries, q_sq, lo, lo + self.chunk)
            local = np.argmin(dist, axis=1)  # first minimum: lowest row wins ties
            value = dist[np.arange(len(queries)), local]
            better = value < best  # strict: an earlier block keeps a tie
            best[better] = value[better]
            arg[better] = lo + local[better]
        return arg, best

    def plan(self, obs: np.ndarray) -> NeighbourResult:
        """Plans for query windows ``obs`` float ``[B, 2, O]``."""
        queries = self._keys(obs)
        rows, dists = [], []
        for lo in range(0, len(queries), self.chunk):
            arg, best = self._nearest(queries[lo : lo + self.chunk])
            rows.append(arg)
            dists.append(best)
        neighbour = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        distance = np.concatenate(dists) if dists else np.zeros(0, dtype=np.float32)
        return NeighbourResult(self.actions[neighbour], neighbour, distance)
