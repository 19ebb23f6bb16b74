"""Metrics on hand-computed cases (repeated actions, ties) and the seed interval."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clad.evaluation import metrics
from clad.evaluation.intervals import mean_interval, t_critical_95

# three windows of T = 3; the hand-computed values are in each test
GT = np.array([[1, 2, 3], [4, 4, 5], [7, 8, 9]])
PRED = np.array([[1, 2, 3], [4, 5, 5], [9, 8, 7]])


def test_success_rate_counts_whole_plans_in_order():
    # window 0 exact; window 1 differs at position 1; window 2 has the right set, wrong order
    assert metrics.success_rate(PRED, GT) == pytest.approx(100 / 3)


def test_mean_accuracy_counts_positions():
    # correct positions: 3 + 2 + 1 = 6 of 9
    assert metrics.mean_accuracy(PRED, GT) == pytest.approx(100 * 6 / 9)


def test_msiou_uses_sets_so_repeats_count_once():
    # window 0: 1; window 1: {4,5} vs {4,5} -> 1; window 2: {7,8,9} vs {7,8,9} -> 1
    assert metrics.msiou(PRED, GT) == pytest.approx(100.0)
    pred = np.array([[1, 1, 1], [2, 3, 4]])
    gt = np.array([[1, 2, 2], [5, 6, 4]])
    # window 0: {1} & {1,2} / {1,2} = 1/2; window 1: {4} / {2,3,4,5,6} = 1/5
    np.testing.assert_allclose(metrics.window_siou(pred, gt), [0.5, 0.2])
    assert metrics.msiou(pred, gt) == pytest.approx(100 * (0.5 + 0.2) / 2)


def test_first_and_last_step_accuracy():
    assert metrics.first_step_accuracy(PRED, GT) == pytest.approx(200 / 3)
    assert metrics.last_step_accuracy(PRED, GT) == pytest.approx(200 / 3)
    assert metrics.step_accuracy(PRED, GT, 1) == pytest.approx(200 / 3)


def test_batch_miou_depends_on_batch_size():
    pred = np.array([[1, 2], [3, 3], [5, 6]])
    gt = np.array([[1, 2], [4, 4], [6, 5]])
    # batch of 1 = per-window IoU: 1, 0, 1
    assert metrics.batch_miou(pred, gt, 1) == pytest.approx(200 / 3)
    # one batch of 3: {1,2,3,5,6} vs {1,2,4,5,6} -> 4/6
    assert metrics.batch_miou(pred, gt, 3) == pytest.approx(400 / 6)
    # batches [0,1] -> {1,2,3} vs {1,2,4}: 2/4, and [2] -> 1; weighted by windows 2 and 1
    assert metrics.batch_miou(pred, gt, 2) == pytest.approx(100 * (0.5 * 2 + 1.0) / 3)


def test_confusion_and_per_task_sr():
    matrix = metrics.confusion(np.array([0, 1, 1]), np.array([0, 0, 2]), n_actions=3)
    np.testing.assert_array_equal(matrix, [[1, 1, 0], [0, 0, 0], [0, 1, 0]])
    sr = metrics.per_task_success_rate(PRED, GT, np.array([0, 0, 2]), n_tasks=3)
    assert sr[0] == pytest.approx(50.0) and math.isnan(sr[1]) and sr[2] == 0.0


def test_plan_metrics_bundle_and_bad_input():
    result = metrics.plan_metrics(PRED, GT, batch_size=2)
    assert result.sr == pytest.approx(100 / 3) and result.n_windows == 3
    assert set(result.to_json()) >= set(metrics.METRIC_NAMES)
    with pytest.raises(ValueError, match="must both be"):
        metrics.success_rate(PRED, GT[:, :2])
    with pytest.raises(ValueError, match="integer"):
        metrics.success_rate(PRED.astype(float), GT)


def test_interval_matches_hand_computation():
    values = [10.0, 12.0, 14.0]
    iv = mean_interval(values)
    # mean 12, sample std 2, t(0.975, 2) = 4.3027
    assert iv.mean == pytest.approx(12.0) and iv.std == pytest.approx(2.0)
    assert iv.half_width == pytest.approx(4.3027 * 2 / math.sqrt(3))
    assert iv.low < 12.0 < iv.high and iv.format(1) == "12.0 ± 5.0"
    single = mean_interval([3.0])
    assert math.isnan(single.half_width) and single.format() == "3.00"
    assert single.to_json()["ci95_low"] is None


def test_t_critical_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 4, 29, 30, 31, 60, 1000):
        assert t_critical_95(df) == pytest.approx(stats.t.ppf(0.975, df), abs=2e-4)
