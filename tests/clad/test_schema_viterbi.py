"""Viterbi decoding: equal to scoring every plan, with numpy's first-index ties."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from clad.planners.schema.viterbi import row_normalise, viterbi


def brute_force(emission: np.ndarray, transition: np.ndarray) -> list[tuple[int, ...]]:
    """The most probable plan of each sample by enumeration (uniform prior)."""
    _, horizon, n = emission.shape
    best = []
    for e in emission:
        scored = []
        for plan in itertools.product(range(n), repeat=horizon):
            p = 1.0 / n * e[0, plan[0]]
            for t in range(1, horizon):
                p *= transition[plan[t - 1], plan[t]] * e[t, plan[t]]
            scored.append((p, plan))
        top = max(p for p, _ in scored)
        best.append([plan for p, plan in scored if p == top])
    return best


def test_transition_matrix_rows_sum_to_one_or_zero():
    probs = row_normalise(np.array([[1, 3], [0, 0]]))
    assert probs.tolist() == [[0.25, 0.75], [0.0, 0.0]]


def test_a_forbidden_transition_overrules_the_emission():
    emission = np.array([[[0.6, 0.4], [0.9, 0.1]]])  # alone: 0 then 0
    transition = np.array([[0.0, 1.0], [0.5, 0.5]])  # but 0 -> 0 never happens
    # (0, 1): 0.6 · 1 · 0.1 = 0.06; (1, 0): 0.4 · 0.5 · 0.9 = 0.18; (1, 1): 0.02
    assert viterbi(emission, transition).tolist() == [[1, 0]]


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    st.tuples(st.integers(2, 4), st.integers(2, 4), st.integers(1, 3)).flatmap(
        lambda s: st.tuples(
            st.just(s),
            st.lists(st.integers(0, 4), min_size=s[0] * s[0], max_size=s[0] * s[0]),
            st.lists(st.integers(1, 9), min_size=s[2] * s[1] * s[0], max_size=s[2] * s[1] * s[0]),
        )
    )
)
def test_equals_brute_force(case):
    (n, horizon, batch), counts, weights = case
    transition = row_normalise(np.asarray(counts).reshape(n, n))
    emission = np.asarray(weights, dtype=np.float64).reshape(batch, horizon, n)
    emission /= emission.sum(axis=-1, keepdims=True)
    plans = viterbi(emission, transition)
    for plan, optimal in zip(plans, brute_force(emission, transition), strict=True):
        assert tuple(plan) in optimal  # one of the most probable plans (ties are possible)
