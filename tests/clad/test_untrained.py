"""Random plans, the ground-truth-ends protocol and the nearest-neighbour planner."""

from __future__ import annotations

import numpy as np
import pytest

from clad.evaluation.metrics import success_rate
from clad.evaluation.untrained import NearestNeighbourPlanner, random_plans, with_gt_ends


def test_random_plans_are_seeded_uniform_and_in_range():
    a = random_plans(4000, 3, 5, seed=1)
    assert a.shape == (4000, 3) and a.dtype == np.int64
    np.testing.assert_array_equal(a, random_plans(4000, 3, 5, seed=1))
    assert not np.array_equal(a, random_plans(4000, 3, 5, seed=2))
    counts = np.bincount(a.ravel(), minlength=5)
    assert counts.min() > 0.9 * 2400 and counts.max() < 1.1 * 2400  # 12000 draws / 5 actions


def test_random_sr_is_near_chance():
    gt = random_plans(20000, 2, 4, seed=0)
    sr = success_rate(random_plans(20000, 2, 4, seed=3), gt)
    assert sr == pytest.approx(100 / 16, abs=1.0)


def test_gt_ends_replaces_only_first_and_last():
    pred = np.array([[0, 0, 0, 0], [9, 9, 9, 9]])
    gt = np.array([[1, 2, 3, 4], [5, 6, 7, 8]])
    out = with_gt_ends(pred, gt)
    np.testing.assert_array_equal(out, [[1, 0, 0, 4], [5, 9, 9, 8]])
    assert pred[0, 0] == 0  # the input is untouched
    with pytest.raises(ValueError):
        with_gt_ends(pred, gt[:, :3])


def _toy_train():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(50, 2, 6)).astype(np.float32)
    actions = rng.integers(0, 9, size=(50, 3))
    return obs, actions


@pytest.mark.parametrize("distance", ["cosine", "l2"])
def test_nearest_neighbour_finds_perturbed_train_windows(distance):
    obs, actions = _toy_train()
    rng = np.random.default_rng(1)
    rows = np.array([3, 17, 42, 3])
    queries = obs[rows] * 1.01 + rng.normal(scale=1e-3, size=obs[rows].shape).astype(np.float32)
    planner = NearestNeighbourPlanner(obs, actions, distance=distance, chunk=7)
    result = planner.plan(queries)
    np.testing.assert_array_equal(result.neighbour, rows)
    np.testing.assert_array_equal(result.actions, actions[rows])


def test_nearest_neighbour_chunking_agrees_with_brute_force():
    obs, actions = _toy_train()
    queries = np.random.default_rng(2).normal(size=(23, 2, 6)).astype(np.float32)
    brute = np.linalg.norm(queries.reshape(23, 1, -1) - obs.reshape(1, 50, -1), axis=2)
    expected = brute.argmin(axis=1)
    for chunk in (1, 5, 64):
        result = NearestNeighbourPlanner(obs, actions, distance="l2", chunk=chunk).plan(queries)
        np.testing.assert_array_equal(result.neighbour, expected)
        np.testing.assert_allclose(result.distance, brute.min(axis=1), rtol=1e-4)


def test_nearest_neighbour_ties_go_to_lowest_row():
    obs = np.ones((6, 2, 2), dtype=np.float32)  # every train window equally near
    actions = np.arange(18).reshape(6, 3)
    result = NearestNeighbourPlanner(obs, actions, distance="l2", chunk=2).plan(obs[:2])
    np.testing.assert_array_equal(result.neighbour, [0, 0])


def test_nearest_neighbour_rejects_bad_input():
    obs, actions = _toy_train()
    with pytest.raises(ValueError, match="distance"):
        NearestNeighbourPlanner(obs, actions, distance="manhattan")
    with pytest.raises(ValueError, match="train observations"):
        NearestNeighbourPlanner(obs, actions[:3])
