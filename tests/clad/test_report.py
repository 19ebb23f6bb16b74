"""The report: summaries from real plans, the Markdown/JSON pair, the plots, atomic writes; the
one renderer that clad-eval's report and clad-exp's tables share."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from matplotlib.image import imread

from clad.evaluation.intervals import Interval
from clad.evaluation.render import format_interval, plot_sr_per_horizon, table_lines
from clad.evaluation.report import EvalReport, render_markdown, summarize_plans, write_report
from clad.evaluation.untrained import random_plans, with_gt_ends

N_TASKS, N_ACTIONS = 3, 6


def _windows(horizon: int):
    rng = np.random.default_rng(horizon)
    gt = rng.integers(0, N_ACTIONS, size=(40, horizon))
    task = np.arange(40) % 2  # task 2 has no test windows
    return gt, task


def _report() -> EvalReport:
    results = []
    for horizon in (3, 4):
        gt, task = _windows(horizon)
        exact = {0: gt.copy()}  # one seed: no interval
        noisy = {s: random_plans(40, horizon, N_ACTIONS, seed=s) for s in range(3)}
        ends = {s: with_gt_ends(p, gt) for s, p in noisy.items()}
        sizes = (N_TASKS, N_ACTIONS)
        results += [
            summarize_plans("oracle", exact, gt, task, sizes, 8, gt_ends=False, sampler="ddim:10"),
            summarize_plans("random", ends, gt, task, sizes, 8, gt_ends=True, sampler="-"),
        ]
    return EvalReport(
        dataset="sim",
        setting="pdpp",
        store="features.zarr",
        split="test",
        miou_batch_size=8,
        task_names=("make tea", "fix bike", "plant"),
        results=tuple(results),
        config={"seeds": 3},
        versions={"clad": "0.1.0"},
        store_digests={3: "abcdef0123456789", 4: "0123456789abcdef"},
        notes=("a note",),
    )


def test_summary_of_exact_and_random_plans():
    report = _report()
    oracle, random = report.at(3)
    assert oracle.metrics["sr"].mean == 100.0 and oracle.metrics["msiou"].mean == 100.0
    assert oracle.per_task_sr[:2] == (100.0, 100.0) and np.isnan(oracle.per_task_sr[2])
    assert random.metrics["acc_first"].mean == 100.0 and random.metrics["acc_last"].mean == 100.0
    assert random.metrics["sr"].n == 3 and random.metrics["sr"].mean < 50.0
    assert random.confusion_first.sum() == 3 * 40  # summed over seeds
    np.testing.assert_array_equal(np.diag(random.confusion_last), random.confusion_last.sum(1))


def test_markdown_has_one_table_per_horizon():
    text = render_markdown(_report())
    assert "## T = 3" in text and "## T = 4" in text
    assert "abcdef012345" in text and "Note: a note" in text
    # the peers' mIoUs (a batch IoU near 100 on most batches) only on request
    assert "mIoU (batch 8)" not in text and "--peer-metrics" in text
    peer = render_markdown(_report(), peer_metrics=True)
    assert "| mIoU (batch 8) | mIoU (SCHEMA) |" in peer
    rows = [line for line in text.splitlines() if line.startswith("| random")]
    assert len(rows) == 2 and all("| yes |" in row and "±" in row for row in rows)
    oracle = next(line for line in text.splitlines() if line.startswith("| oracle"))
    assert "| no | ddim:10 | 100.00 |" in oracle


def test_write_report_files(tmp_path):
    report = _report()
    files = write_report(report, tmp_path / "out")
    data = json.loads(files.json.read_text())
    assert [r["method"] for r in data["results"]] == ["oracle", "random", "oracle", "random"]
    assert data["results"][1]["metrics"]["sr"]["n_seeds"] == 3
    assert data["results"][0]["metrics"]["sr"]["ci95_low"] is None
    assert data["results"][0]["per_task_sr"][2] is None
    assert data["config"] == {"seeds": 3} and data["miou_batch_size"] == 8
    names = sorted(p.name for p in files.plots)
    assert "sr_per_horizon.png" in names and "sr_per_task_T4.png" in names
    assert "confusion_random_gtends_T3.png" in names and len(names) == 1 + 2 + 4
    for plot in files.plots:
        image = imread(plot)
        assert image.ndim == 3 and image.shape[0] > 100
    assert files.markdown.read_text() == render_markdown(report)
    assert not list((tmp_path / "out").glob(".staging-*"))


def test_failed_write_leaves_the_previous_report(tmp_path):
    out = tmp_path / "out"
    write_report(_report(), out)
    before = (out / "report.md").read_text()
    good = _report()
    broken = replace(good.results[0], confusion_middle=np.zeros(3))  # not a matrix: plot fails
    with pytest.raises(ValueError):
        write_report(replace(good, results=(broken,), dataset="other"), out)
    assert (out / "report.md").read_text() == before
    assert not list(out.glob(".staging-*"))


def test_the_renderer_formats_intervals_and_tables_for_both_reports(tmp_path):
    assert (
        format_interval(12.345, 0.5, 2) == "12.35 ± 0.50" == Interval(12.345, 0.5, 3, 1.0).format()
    )
    assert format_interval(12.345, None, 1) == "12.3" == format_interval(12.345, float("nan"), 1)
    lines = table_lines(["method", "SR"], [["CLAD", "1.0"]], [False, True])
    assert lines == ["| method | SR |", "|---|---:|", "| CLAD | 1.0 |"]
    with pytest.raises(ValueError, match="2 columns"):
        table_lines(["method", "SR"], [["CLAD"]], [False, True])
    path = tmp_path / "sr.png"
    plot_sr_per_horizon({"CLAD": [(3, 40.0, 2.0), (4, 30.0, None)]}, [3, 4], "sim", path)
    assert imread(path).shape[0] > 100
