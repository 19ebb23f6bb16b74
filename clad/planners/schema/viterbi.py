"""Viterbi decoding of per-step action probabilities with a transition matrix (SCHEMA's decoder).

SCHEMA decodes its softmax outputs with the row-normalised transition counts of the train split
and a uniform prior: the plan maximising ``prior[a_1] · Π_t emission[t, a_t] · Π_t
transition[a_t, a_{t+1}]``. Its code works in probability space in float32 one sample at a
time; here a batch at once in float64 (no underflow at T ≤ 6 for any A in these datasets), with
ties going to the lowest index as numpy's argmax gives them.
"""

from __future__ import annotations

import numpy as np


def row_normalise(counts: np.ndarray) -> np.ndarray:
    """[A, A] counts -> transition probabilities; a row without counts stays all zero."""
    counts = np.asarray(counts, dtype=np.float64)
    totals = counts.sum(axis=1, keepdims=True)
    return np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)


def viterbi(
    emission: np.ndarray, transition: np.ndarray, prior: np.ndarray | None = None
) -> np.ndarray:
    """emission [B, T, A] probabilities, transition [A, A], prior [A] -> plans int64 [B, T]."""
    emission = np.asarray(emission, dtype=np.float64)
    transition = np.asarray(transition, dtype=np.float64)
    batch, horizon, n = emission.shape
    if prior is None:
        prior = np.full(n, 1.0 / n)
    trellis = prior[None, :] * emission[:, 0]  # [B, A]
    back = np.zeros((batch, horizon, n), dtype=np.int64)
    for t in range(1, horizon):
        scores = trellis[:, :, None] * transition[None]  # [B, from, to]
        back[:, t] = scores.argmax(axis=1)
        trellis = emission[:, t] * scores.max(axis=1)
    plans = np.zeros((batch, horizon), dtype=np.int64)
    plans[:, -1] = trellis.argmax(axis=1)
    rows = np.arange(batch)
    for t in range(horizon - 1, 0, -1):
        plans[:, t - 1] = back[rows, t, plans[:, t]]
    return plans
