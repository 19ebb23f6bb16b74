"""Procedure-planning metrics (docs/design.md §6): pure functions on integer plans.

Every metric takes ``pred`` and ``gt`` as integer arrays ``[N, T]`` (N windows, horizon T) and
returns a percentage in [0, 100]. Metrics are computed per window and then averaged over
windows, except ``batch_miou``: the PDPP family's "mIoU", an IoU over the action sets of a whole
batch, which depends on the batch size it is given; ``schema_miou`` is SCHEMA's, a bitwise IoU of
the integer ids. Both are kept only for comparison with published numbers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# the names of PlanMetrics' fields, in report order, with their table headers
METRIC_NAMES = {
    "sr": "SR",
    "macc": "mAcc",
    "msiou": "mSIoU",
    "miou_batch": "mIoU (batch)",
    "miou_schema": "mIoU (SCHEMA)",
    "acc_first": "Acc a1",
    "acc_last": "Acc aT",
}


# the peers' own "mIoU"s: kept for comparison with published numbers, shown only on request
# (a batch IoU is near 100 whenever a batch holds most actions; SCHEMA's compares bit patterns)
PEER_METRICS = ("miou_batch", "miou_schema")


def _check(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must both be [N, T]")
    if pred.shape[0] == 0 or pred.shape[1] == 0:
        raise ValueError("metrics need at least one window and one step")
    if not (np.issubdtype(pred.dtype, np.integer) and np.issubdtype(gt.dtype, np.integer)):
        raise ValueError(f"plans must be integer actions, got {pred.dtype} and {gt.dtype}")
    return pred, gt


def window_success(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """bool ``[N]``: the whole plan equals the ground truth, in order."""
    pred, gt = _check(pred, gt)
    return np.all(pred == gt, axis=1)


def success_rate(pred: np.ndarray, gt: np.ndarray) -> float:
    """SR: 100 x the fraction of windows whose plan equals the ground truth in order."""
    return 100.0 * float(window_success(pred, gt).mean())


def mean_accuracy(pred: np.ndarray, gt: np.ndarray) -> float:
    """mAcc: 100 x the fraction of plan positions predicted correctly."""
    pred, gt = _check(pred, gt)
    return 100.0 * float((pred == gt).mean())


def step_accuracy(pred: np.ndarray, gt: np.ndarray, step: int) -> float:
    """100 x the fraction of windows whose action at position ``step`` is right (0: first, -1: last)."""
    pred, gt = _check(pred, gt)
    return 100.0 * float((pred[:, step] == gt[:, step]).mean())


def first_step_accuracy(pred: np.ndarray, gt: np.ndarray) -> float:
    return step_accuracy(pred, gt, 0)


def last_step_accuracy(pred: np.ndarray, gt: np.ndarray) -> float:
    return step_accuracy(pred, gt, -1)


def _set_iou(a: np.ndarray, b: np.ndarray) -> float:
    sa, sb = set(a.tolist()), set(b.tolist())
    return len(sa & sb) / len(sa | sb)


def window_siou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """float ``[N]``: per window, |set(pred) & set(gt)| / |set(pred) | set(gt)| (repeats count once)."""
    pred, gt = _check(pred, gt)
    return np.array([_set_iou(p, g) for p, g in zip(pred, gt, strict=True)], dtype=np.float64)


def msiou(pred: np.ndarray, gt: np.ndarray) -> float:
    """mSIoU: the per-window set IoU, averaged over windows, x 100."""
    return 100.0 * float(window_siou(pred, gt).mean())


def batch_miou(pred: np.ndarray, gt: np.ndarray, batch_size: int) -> float:
    """The peers' mIoU: IoU of the action sets of consecutive batches of ``batch_size`` windows.

    Each batch's IoU is weighted by its number of windows (a running average over batches, as
    the peers' meters do), so a short last batch counts less. The number changes with
    ``batch_size`` and with the window order: state both wherever it is reported.
    """
    pred, gt = _check(pred, gt)
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    total = 0.0
    for start in range(0, len(pred), batch_size):
        p, g = pred[start : start + batch_size], gt[start : start + batch_size]
        total += _set_iou(p.ravel(), g.ravel()) * len(p)
    return 100.0 * total / len(pred)


def schema_miou(pred: np.ndarray, gt: np.ndarray) -> float:
    """SCHEMA's "MIoU" (its ``metrics.acc_iou(aggregate=False)``, averaged over windows): per
    window, the popcount-free ratio ``sum(pred & gt) / sum(pred | gt)`` of the ids' bitwise AND
    and OR, with its 1e-6 in both. It measures the ids' bit patterns, not the plans' sets, so it
    means something only on SCHEMA's own numbering (its curation's vocabulary)."""
    pred, gt = _check(pred, gt)
    eps = 1e-6
    inter = (pred & gt).sum(axis=1).astype(np.float64)
    union = (pred | gt).sum(axis=1).astype(np.float64)
    return float(((inter + eps) / (union + eps) * 100.0).mean())


def confusion(pred_step: np.ndarray, gt_step: np.ndarray, n_actions: int) -> np.ndarray:
    """int64 ``[A, A]``: row = ground-truth action, column = predicted action, entries = counts."""
    pred_step, gt_step = np.asarray(pred_step).ravel(), np.asarray(gt_step).ravel()
    matrix = np.zeros((n_actions, n_actions), dtype=np.int64)
    np.add.at(matrix, (gt_step, pred_step), 1)
    return matrix


def per_task_success_rate(
    pred: np.ndarray, gt: np.ndarray, task: np.ndarray, n_tasks: int
) -> np.ndarray:
    """float ``[C]``: SR over the windows of each task; NaN for a task without windows."""
    success = window_success(pred, gt).astype(np.float64)
    task = np.asarray(task).ravel()
    counts = np.bincount(task, minlength=n_tasks).astype(np.float64)
    hits = np.bincount(task, weights=success, minlength=n_tasks)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, 100.0 * hits / counts, np.nan)


@dataclass(frozen=True)
class PlanMetrics:
    """All window metrics of one set of plans, in percent."""

    sr: float  # success rate
    macc: float  # mean accuracy over plan positions
    msiou: float  # per-window set IoU, averaged
    miou_batch: float  # the peers' batch-level IoU at ``batch_size``
    miou_schema: float  # SCHEMA's bitwise IoU of the ids
    acc_first: float  # accuracy of the first action
    acc_last: float  # accuracy of the last action
    n_windows: int
    batch_size: int  # the batch size of ``miou_batch``

    def to_json(self) -> dict[str, float | int]:
        return asdict(self)


def plan_metrics(pred: np.ndarray, gt: np.ndarray, batch_size: int) -> PlanMetrics:
    """Every metric of section 6 for one set of plans ``[N, T]``."""
    return PlanMetrics(
        sr=success_rate(pred, gt),
        macc=mean_accuracy(pred, gt),
        msiou=msiou(pred, gt),
        miou_batch=batch_miou(pred, gt, batch_size),
        miou_schema=schema_miou(pred, gt),
        acc_first=first_step_accuracy(pred, gt),
        acc_last=last_step_accuracy(pred, gt),
        n_windows=int(np.asarray(pred).shape[0]),
        batch_size=batch_size,
    )
