"""The evaluation report: one Markdown table per horizon, a JSON twin, and PNG plots.

``write_report`` writes ``report.md``, ``report.json`` and ``plots/*.png`` into a directory.
Everything is first written into a staging directory beside it and then renamed into place, so
an interrupted run leaves the previous report (or nothing), never half of a new one.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clad.evaluation.intervals import Interval, mean_interval
from clad.evaluation.metrics import METRIC_NAMES, confusion, per_task_success_rate, plan_metrics
from clad.evaluation.render import method_label, plot_sr_per_horizon, pyplot, table_lines


@dataclass(frozen=True, eq=False)
class MethodResult:
    """One planner at one horizon on the test windows, over several sampling seeds."""

    method: str  # "CLAD", "PDPP", "random", "nearest-neighbour", ...
    horizon: int
    gt_ends: bool  # first and last predicted actions replaced by the ground truth
    sampler: str  # "ddim:10", "ddpm:200", or "-" for baselines that do not sample
    n_windows: int
    seeds: tuple[int, ...]
    metrics: Mapping[str, Interval]  # keyed like ``METRIC_NAMES``
    per_task_sr: tuple[float, ...]  # [C] mean SR over seeds, NaN where a task has no windows
    confusion_first: np.ndarray  # int64 [A, A] gt x pred of the first step, summed over seeds
    confusion_last: np.ndarray  # same for the last step
    run: str | None = None  # the run directory a model was loaded from

    @property
    def key(self) -> str:
        """A file-name-safe label, unique within a report."""
        slug = re.sub(r"[^A-Za-z0-9]+", "-", self.method).strip("-").lower()
        return f"{slug}{'_gtends' if self.gt_ends else ''}_T{self.horizon}"

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "horizon": self.horizon,
            "gt_ends": self.gt_ends,
            "sampler": self.sampler,
            "run": self.run,
            "n_windows": self.n_windows,
            "seeds": list(self.seeds),
            "metrics": {name: iv.to_json() for name, iv in self.metrics.items()},
            "per_task_sr": [None if math.isnan(v) else v for v in self.per_task_sr],
        }


def summarize_plans(
    method: str,
    plans: Mapping[int, np.ndarray],
    gt: np.ndarray,
    task: np.ndarray,
    sizes: tuple[int, int],
    miou_batch_size: int,
    *,
    gt_ends: bool,
    sampler: str,
    run: str | None = None,
) -> MethodResult:
    """Metrics of one planner from its plans per seed (``seed -> int [N, T]``).

    ``gt`` int [N, T] and ``task`` int [N] are the windows' ground truth; ``sizes`` is
    ``(n_tasks, n_actions)``.
    """
    n_tasks, n_actions = sizes
    per_seed = {seed: plan_metrics(p, gt, miou_batch_size) for seed, p in plans.items()}
    metrics = {
        name: mean_interval([getattr(m, name) for m in per_seed.values()]) for name in METRIC_NAMES
    }
    task_sr = np.mean([per_task_success_rate(p, gt, task, n_tasks) for p in plans.values()], axis=0)
    return MethodResult(
        method=method,
        horizon=int(gt.shape[1]),
        gt_ends=gt_ends,
        sampler=sampler,
        n_windows=int(gt.shape[0]),
        seeds=tuple(plans),
        metrics=metrics,
        per_task_sr=tuple(float(v) for v in task_sr),
        confusion_first=np.sum(
            [confusion(p[:, 0], gt[:, 0], n_actions) for p in plans.values()], 0
        ),
        confusion_last=np.sum(
            [confusion(p[:, -1], gt[:, -1], n_actions) for p in plans.values()], 0
        ),
        run=run,
    )


@dataclass(frozen=True, eq=False)
class EvalReport:
    """Everything ``clad-eval`` measured, with what it was measured on."""

    dataset: str
    setting: str
    store: str
    split: str
    miou_batch_size: int  # the batch size of the peers' batch-level mIoU column
    task_names: tuple[str, ...]
    results: tuple[MethodResult, ...]
    config: Mapping[str, Any] = field(default_factory=dict)  # the EvalConfig, as JSON
    versions: Mapping[str, str] = field(default_factory=dict)
    store_digests: Mapping[int, str] = field(default_factory=dict)  # T -> windows digest
    notes: tuple[str, ...] = ()  # warnings worth reading beside the numbers
    action_names: tuple[str, ...] = ()  # [A]: the actions' descriptions (confusion matrices)

    @property
    def horizons(self) -> list[int]:
        return sorted({r.horizon for r in self.results})

    def at(self, horizon: int) -> list[MethodResult]:
        return [r for r in self.results if r.horizon == horizon]

    def to_json(self) -> dict[str, Any]:
        return {
            "dataset": self.dataset,
            "setting": self.setting,
            "store": self.store,
            "store_digests": {str(t): d for t, d in sorted(self.store_digests.items())},
            "split": self.split,
            "miou_batch_size": self.miou_batch_size,
            "task_names": list(self.task_names),
            "action_names": list(self.action_names),
            "config": dict(self.config),
            "versions": dict(self.versions),
            "results": [r.to_json() for r in self.results],
            "notes": list(self.notes),
        }


@dataclass(frozen=True)
class ReportFiles:
    """The paths ``write_report`` produced."""

    markdown: Path
    json: Path
    plots: tuple[Path, ...]


def _table(report: EvalReport, horizon: int) -> list[str]:
    headers = [METRIC_NAMES[m] for m in METRIC_NAMES]
    headers[list(METRIC_NAMES).index("miou_batch")] = f"mIoU (batch {report.miou_batch_size})"
    digest = report.store_digests.get(horizon)
    rows = [
        [r.method, "yes" if r.gt_ends else "no", r.sampler,
         *(r.metrics[m].format(2) for m in METRIC_NAMES), str(r.n_windows), str(len(r.seeds))]
        for r in report.at(horizon)
    ]  # fmt: skip
    head = ["method", "GT a1/aT", "sampler", *headers, "windows", "seeds"]
    right = [False] * 3 + [True] * (len(headers) + 2)
    return [
        f"## T = {horizon}",
        "",
        *([f"Windows digest `{digest[:12]}`.", ""] if digest else []),
        *table_lines(head, rows, right),
        "",
    ]


def render_markdown(report: EvalReport) -> str:
    """The report as Markdown: what was evaluated, then one table per horizon."""
    lines = [
        f"# clad-eval: {report.dataset} ({report.setting}), {report.split} split",
        "",
        f"Store `{report.store}`.",
        "Values are percentages: the mean over sampling seeds ± the half-width of a 95 % "
        "t-interval. *GT a1/aT*: the first and last predicted actions were replaced by the "
        "ground truth (the paper's protocol for baselines). mSIoU is per window; "
        f"mIoU (batch {report.miou_batch_size}) is the peers' batch-level IoU, "
        "which depends on the batch size.",
        "",
    ]
    for horizon in report.horizons:
        lines += _table(report, horizon)
    lines += [f"Note: {note}" for note in report.notes] + ([""] if report.notes else [])
    versions = ", ".join(f"{k} {v}" for k, v in sorted(report.versions.items()))
    if versions:
        lines += [f"Versions: {versions}.", ""]
    return "\n".join(lines)


def _label(r: MethodResult) -> str:
    return method_label(r.method, r.gt_ends)


def _plot_sr_per_horizon(report: EvalReport, path: Path) -> None:
    """SR against T, one line per method, error bars = the 95 % interval."""
    lines = {}
    for label in sorted({_label(r) for r in report.results}):
        rs = sorted((r for r in report.results if _label(r) == label), key=lambda r: r.horizon)
        lines[label] = [(r.horizon, r.metrics["sr"].mean, r.metrics["sr"].half_width) for r in rs]
    title = f"{report.dataset}: success rate per horizon"
    plot_sr_per_horizon(lines, report.horizons, title, path)


def plot_sr_per_task(report: EvalReport, horizon: int, path: Path) -> None:
    """Grouped bars: SR of each task, one bar per method."""
    plt = pyplot()
    results = report.at(horizon)
    n_tasks = len(report.task_names)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * n_tasks * max(1, len(results)) / 2), 4.5))
    width = 0.8 / max(1, len(results))
    x = np.arange(n_tasks)
    for i, r in enumerate(results):
        ax.bar(
            x + i * width - 0.4 + width / 2, np.nan_to_num(r.per_task_sr), width, label=_label(r)
        )
    ax.set_xticks(x, report.task_names, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("SR (%)")
    ax.set_title(f"{report.dataset}: success rate per task, T = {horizon}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_confusion(result: MethodResult, path: Path) -> None:
    """Row-normalised confusion matrices of the first and last steps, side by side."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.8))
    for ax, matrix, step in zip(
        axes, (result.confusion_first, result.confusion_last), ("first", "last"), strict=True
    ):
        rows = matrix.sum(axis=1, keepdims=True)
        image = ax.imshow(matrix / np.maximum(rows, 1), vmin=0, vmax=1, cmap="viridis")
        ax.set_xlabel("predicted action")
        ax.set_ylabel("ground-truth action")
        ax.set_title(f"{step} step")
    fig.colorbar(image, ax=axes, fraction=0.025)
    fig.suptitle(f"{_label(result)}, T = {result.horizon}")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _write_all(report: EvalReport, staging: Path) -> list[Path]:
    (staging / "plots").mkdir(parents=True)
    (staging / "report.md").write_text(render_markdown(report))
    (staging / "report.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    plots = [Path("plots/sr_per_horizon.png")]
    _plot_sr_per_horizon(report, staging / plots[0])
    for horizon in report.horizons:
        plots.append(Path(f"plots/sr_per_task_T{horizon}.png"))
        plot_sr_per_task(report, horizon, staging / plots[-1])
    for r in report.results:
        plots.append(Path(f"plots/confusion_{r.key}.png"))
        plot_confusion(r, staging / plots[-1])
    return plots


def write_report(report: EvalReport, out_dir: str | os.PathLike[str]) -> ReportFiles:
    """Write ``report.md``, ``report.json`` and ``plots/`` under ``out_dir`` (replacing them)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    staging = out / f".staging-{uuid.uuid4().hex}"
    try:
        plots = _write_all(report, staging)
        (out / "plots").mkdir(exist_ok=True)
        for rel in [Path("report.json"), *plots, Path("report.md")]:  # the Markdown last
            os.replace(staging / rel, out / rel)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return ReportFiles(out / "report.md", out / "report.json", tuple(out / p for p in plots))
