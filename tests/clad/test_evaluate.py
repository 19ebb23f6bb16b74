"""clad-eval on tiny trained runs: the tables, the GT-ends protocol, the files, the errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from clad.commands.evaluate import evaluate as eval_command
from clad.config import SamplerSpec
from clad.evaluation.evaluate import EvalConfig, EvalWindows, evaluate
from clad.evaluation.metrics import success_rate
from clad.evaluation.untrained import random_plans, with_gt_ends


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, make_tiny_runs):
    return make_tiny_runs(tmp_path_factory.mktemp("eval"))


def _run_args(tiny) -> list[str]:
    return [arg for run in tiny.runs.values() for arg in ("--run", str(run))]


def test_cli_prints_tables_and_writes_report(tiny, tmp_path):
    out = tmp_path / "report"
    args = [*_run_args(tiny), "--seeds", "3", "--out", str(out), "--device", "cpu"]
    result = CliRunner().invoke(eval_command, args)
    assert result.exit_code == 0, result.output
    assert "## T = 3" in result.output and "## T = 4" in result.output
    data = json.loads((out / "report.json").read_text())
    rows = {(r["method"], r["horizon"]): r for r in data["results"]}
    for horizon in (3, 4):
        clad, pdpp = rows["CLAD", horizon], rows["PDPP", horizon]
        random = rows["random", horizon]
        assert not clad["gt_ends"] and pdpp["gt_ends"] and random["gt_ends"]
        assert pdpp["metrics"]["acc_first"]["mean"] == 100.0
        assert random["metrics"]["acc_last"]["mean"] == 100.0
        assert clad["metrics"]["sr"]["n_seeds"] == 3 and clad["sampler"] == "ddim:10"
        assert clad["metrics"]["sr"]["ci95_low"] is not None
        assert rows["nearest neighbour (cosine)", horizon]["seeds"] == [0]
        assert clad["n_windows"] == 12
    assert data["config"]["seeds"] == 3 and set(data["store_digests"]) == {"3", "4"}
    markdown = (out / "report.md").read_text()
    assert markdown.count("| PDPP | yes |") == 2 and markdown.count("| CLAD | no |") == 2
    plots = {p.name for p in (out / "plots").iterdir()}
    assert {"sr_per_horizon.png", "sr_per_task_T3.png", "sr_per_task_T4.png"} <= plots
    assert "confusion_pdpp_gtends_T4.png" in plots and "confusion_clad_T3.png" in plots


def test_random_row_is_the_metric_of_seeded_random_plans(tiny):
    config = EvalConfig(
        runs=(str(tiny.runs["CLAD", 3]),), seeds=4, out_dir=None, device="cpu",
        baselines=("random",),
    )  # fmt: skip
    report = evaluate(config, report=lambda _: None)
    (random,) = [r for r in report.results if r.method == "random"]
    windows = EvalWindows.open(str(tiny.store), "toy", "kepp", 3, "test")
    gt, n_actions = windows.actions, windows.sizes[1]
    expected = [
        success_rate(with_gt_ends(random_plans(len(gt), 3, n_actions, s), gt), gt) for s in range(4)
    ]
    assert random.metrics["sr"].mean == pytest.approx(np.mean(expected))
    assert random.seeds == (0, 1, 2, 3)


def test_same_seeds_give_the_same_numbers_and_no_gt_ends(tiny):
    config = EvalConfig(
        runs=(str(tiny.runs["PDPP", 3]),), seeds=2, gt_ends=False, out_dir=None, device="cpu",
        sampler=SamplerSpec("ddim", 4),
    )  # fmt: skip
    first, second = (evaluate(config, report=lambda _: None) for _ in range(2))
    for a, b in zip(first.results, second.results, strict=True):
        assert not a.gt_ends and a.metrics == b.metrics
    assert first.results[0].method == "PDPP" and first.results[0].sampler == "ddim:4"


def test_horizon_filter_and_baselines_only(tiny, tmp_path):
    args = [*_run_args(tiny), "--T", "4", "--seeds", "1", "--out", str(tmp_path / "a")]
    result = CliRunner().invoke(eval_command, args)
    assert result.exit_code == 0, result.output
    assert "## T = 4" in result.output and "## T = 3" not in result.output
    only = ["--store", str(tiny.store), "--dataset", "toy", "--setting", "kepp", "--T", "3"]
    result = CliRunner().invoke(eval_command, [*only, "--seeds", "2", "--out", str(tmp_path / "b")])
    assert result.exit_code == 0, result.output
    methods = [r["method"] for r in json.loads((tmp_path / "b/report.json").read_text())["results"]]
    assert methods == ["random", "nearest neighbour (cosine)"]


def test_user_errors_are_one_line(tiny, tmp_path):
    result = CliRunner().invoke(eval_command, ["--T", "3"])
    assert result.exit_code == 2 and "--dataset" in result.output
    result = CliRunner().invoke(eval_command, [*_run_args(tiny), "--sampler", "ddpm:7"])
    assert result.exit_code == 2 and "ddpm always takes all N steps" in result.output
    result = CliRunner().invoke(eval_command, ["--run", str(tmp_path)])
    assert result.exit_code == 1 and "no best.pt or last.pt" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "eval").exists()


def test_a_checkpoint_missing_a_tensor_is_one_line(tiny, tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    source = tiny.runs["CLAD", 3] / "checkpoints" / "best.pt"
    payload = torch.load(source, weights_only=True)
    del payload["planner"]["classifier.head.weight"]
    torch.save(payload, run / "checkpoints" / "best.pt")
    result = CliRunner().invoke(eval_command, ["--run", str(run), "--device", "cpu"])
    assert result.exit_code == 1
    assert result.output == (
        f"Error: {run / 'checkpoints' / 'best.pt'} [planner.classifier.head.weight]: missing tensor\n"
    )


def test_parse_sampler():
    assert SamplerSpec.parse("ddpm").label(200) == "ddpm:200"
    assert SamplerSpec.parse("ddim").steps == 10
    with pytest.raises(ValueError):
        SamplerSpec.parse("euler:5")
    assert SamplerSpec.parse("ddim:50").label(20) == "ddim:20"  # DDIM takes at most N steps


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_a_gpu_is_a_one_line_error(tiny, tmp_path):
    out = tmp_path / "eval"
    args = [*_run_args(tiny), "--device", "cuda", "--out", str(out)]
    result = CliRunner().invoke(eval_command, args)
    assert result.exit_code == 1 and not out.exists()
    assert result.output.strip() == "Error: --device: cuda, but no CUDA device is available"


def test_the_nearest_neighbour_plans_are_computed_once_per_windows(tiny, monkeypatch):
    import clad.evaluation.evaluate as evaluation

    windows = EvalWindows.open(str(tiny.store), "toy", "kepp", 3, "test")
    config = EvalConfig(dataset="toy", setting="kepp", horizons=(3,), out_dir=None)
    first = evaluation.nearest_neighbour_plans(windows, config)
    monkeypatch.setattr(evaluation, "NearestNeighbourPlanner", None)  # would fail if called
    again = EvalWindows.open(str(tiny.store), "toy", "kepp", 3, "test")
    np.testing.assert_array_equal(evaluation.nearest_neighbour_plans(again, config), first)
    other = EvalConfig(dataset="toy", setting="kepp", horizons=(3,), nn_distance="l2")
    with pytest.raises(TypeError):  # another distance is another entry: computed again
        evaluation.nearest_neighbour_plans(again, other)
