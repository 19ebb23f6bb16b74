"""The evaluation report: one Markdown table per horizon, a JSON twin, and plots (PNG, PDF, SVG).

``write_report`` writes ``report.md``, ``report.json`` and ``plots/*.{png,pdf,svg}`` into a
directory.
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
from clad.evaluation.metrics import (
    METRIC_NAMES,
    PEER_METRICS,
    confusion,
    per_task_success_rate,
    plan_metrics,
)
from clad.evaluation.render import (
    dataset_title,
    method_colour,
    method_label,
    plot_sr_per_horizon,
    pyplot,
    save_figure,
    table_lines,
)

CONFUSION_ACTIONS = 30  # the most frequent ground-truth actions a confusion plot names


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
    # the same over the middle steps 2..T-1, the ones a planner given the GT ends predicts
    confusion_middle: np.ndarray | None = None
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
        confusion_middle=np.sum(
            [confusion(p[:, 1:-1], gt[:, 1:-1], n_actions) for p in plans.values()], 0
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
    plots: tuple[Path, ...]  # PNGs
    vectors: tuple[Path, ...] = ()  # their PDF and SVG twins, for papers


def _table(report: EvalReport, horizon: int, peer: bool) -> list[str]:
    shown = [m for m in METRIC_NAMES if peer or m not in PEER_METRICS]
    names = {**METRIC_NAMES, "miou_batch": f"mIoU (batch {report.miou_batch_size})"}
    headers = [names[m] for m in shown]
    digest = report.store_digests.get(horizon)
    rows = [
        [r.method, "yes" if r.gt_ends else "no", r.sampler,
         *(r.metrics[m].format(2) for m in shown), str(r.n_windows), str(len(r.seeds))]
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


def render_markdown(report: EvalReport, peer_metrics: bool | None = None) -> str:
    """The report as Markdown: what was evaluated, then one table per horizon; the peers' mIoUs
    only with ``peer_metrics`` (default: as the evaluation was asked, ``--peer-metrics``)."""
    peer = bool(report.config.get("peer_metrics", False)) if peer_metrics is None else peer_metrics
    about = (
        f"mSIoU is per window; mIoU (batch {report.miou_batch_size}) is the PDPP family's "
        "batch-level IoU, which depends on the batch size, and mIoU (SCHEMA) SCHEMA's bitwise "
        "IoU of the action ids."
        if peer
        else "mSIoU is per window (report.json also holds the peers' mIoUs: --peer-metrics)."
    )
    lines = [
        f"# clad-eval: {report.dataset} ({report.setting}), {report.split} split",
        "",
        f"Store `{report.store}`.",
        "Values are percentages: the mean over sampling seeds ± the half-width of a 95 % "
        "t-interval. *GT a1/aT*: the first and last predicted actions were replaced by the "
        f"ground truth (the paper's protocol for baselines). {about}",
        "",
    ]
    for horizon in report.horizons:
        lines += _table(report, horizon, peer)
    lines += [f"Note: {note}" for note in report.notes] + ([""] if report.notes else [])
    versions = ", ".join(f"{k} {v}" for k, v in sorted(report.versions.items()))
    if versions:
        lines += [f"Versions: {versions}.", ""]
    return "\n".join(lines)


def _label(r: MethodResult) -> str:
    return method_label(r.method, r.gt_ends)


def _plot_sr_per_horizon(report: EvalReport, path: Path) -> list[Path]:
    """SR against T, one line per method, error bars = the 95 % interval."""
    lines = {}
    for label in sorted({_label(r) for r in report.results}):
        rs = sorted((r for r in report.results if _label(r) == label), key=lambda r: r.horizon)
        lines[label] = [(r.horizon, r.metrics["sr"].mean, r.metrics["sr"].half_width) for r in rs]
    title = f"{dataset_title(report.dataset)}: success rate per horizon"
    return plot_sr_per_horizon(lines, report.horizons, title, path)


def plot_sr_per_task(report: EvalReport, horizon: int, path: Path) -> list[Path]:
    """Grouped bars: SR of each task, one bar per method in its colour (hatched: GT ends)."""
    plt = pyplot()
    results = report.at(horizon)
    n_tasks = len(report.task_names)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * n_tasks * max(1, len(results)) / 2), 4.5))
    width = 0.8 / max(1, len(results))
    x = np.arange(n_tasks)
    for i, r in enumerate(results):
        ax.bar(
            x + i * width - 0.4 + width / 2, np.nan_to_num(r.per_task_sr), width, label=_label(r),
            color=method_colour(r.method), hatch="//" if r.gt_ends else None,
        )  # fmt: skip
    ax.set_xticks(x, report.task_names, rotation=60, ha="right", fontsize=7)
    ax.set_ylim(0, 100)
    ax.set_ylabel("SR (%)")
    ax.set_title(f"{dataset_title(report.dataset)}: success rate per task, T = {horizon}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_confusion(
    result: MethodResult, path: Path, action_names: tuple[str, ...] = ()
) -> list[Path]:
    """Row-normalised confusion of the middle steps (2..T-1: what a planner given the GT ends
    predicts; the first and last steps of those are the ground truth), over the
    ``CONFUSION_ACTIONS`` most frequent ground-truth actions, labelled by their descriptions."""
    matrix = result.confusion_middle
    if matrix is None or matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise ValueError(f"{result.method}: no [A, A] confusion of the middle steps")
    shown = np.argsort(-matrix.sum(axis=1), kind="stable")[:CONFUSION_ACTIONS]
    shown = np.sort(shown[matrix.sum(axis=1)[shown] > 0])
    part = matrix[np.ix_(shown, shown)]
    names = [_short(action_names[a]) if a < len(action_names) else str(a) for a in shown]
    plt = pyplot()
    size = max(5.0, 0.28 * len(shown) + 2.5)
    fig, ax = plt.subplots(figsize=(size + 1.0, size))
    image = ax.imshow(part / np.maximum(part.sum(axis=1, keepdims=True), 1), vmin=0, vmax=1)
    ticks = np.arange(len(shown))
    ax.set_xticks(ticks, names, rotation=70, ha="right", fontsize=6)
    ax.set_yticks(ticks, names, fontsize=6)
    ax.set(xlabel="predicted action", ylabel="ground-truth action")
    fig.colorbar(image, ax=ax, fraction=0.04)
    steps = "step 2" if result.horizon == 3 else f"steps 2-{result.horizon - 1}"
    ax.set_title(f"{_label(result)}, T = {result.horizon}: {steps}", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def _short(name: str, width: int = 28) -> str:
    return name if len(name) <= width else name[: width - 1] + "…"


def _write_all(report: EvalReport, staging: Path) -> tuple[list[Path], list[Path]]:
    """The files under ``staging``: (PNG plots, every other file), relative to it."""
    (staging / "plots").mkdir(parents=True)
    (staging / "report.md").write_text(render_markdown(report))
    (staging / "report.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    written = _plot_sr_per_horizon(report, staging / "plots/sr_per_horizon.png")
    for horizon in report.horizons:
        written += plot_sr_per_task(report, horizon, staging / f"plots/sr_per_task_T{horizon}.png")
    for r in report.results:
        written += plot_confusion(r, staging / f"plots/confusion_{r.key}.png", report.action_names)
    relative = [p.relative_to(staging) for p in written]
    return [p for p in relative if p.suffix == ".png"], [p for p in relative if p.suffix != ".png"]


def write_report(report: EvalReport, out_dir: str | os.PathLike[str]) -> ReportFiles:
    """Write ``report.md``, ``report.json`` and ``plots/`` under ``out_dir`` (replacing them)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    staging = out / f".staging-{uuid.uuid4().hex}"
    try:
        plots, vectors = _write_all(report, staging)
        (out / "plots").mkdir(exist_ok=True)
        for rel in [Path("report.json"), *plots, *vectors, Path("report.md")]:  # Markdown last
            os.replace(staging / rel, out / rel)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return ReportFiles(
        out / "report.md",
        out / "report.json",
        tuple(out / p for p in plots),
        tuple(out / p for p in vectors),
    )
