"""The planner interface: a sixth planner in a folder of its own outside ``clad/``
(``tests/clad/toy_planner/``: its planner and its options), added by one registry line, trains with
clad-train's library function, is evaluated by clad-eval's and plans with clad-plan's, none of
them edited."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from builders.toy import DATASET
from click.testing import CliRunner

from clad import planners
from clad.commands.train import train as train_command
from clad.config import ConfigError, build_config, to_dict
from clad.evaluation.evaluate import EvalConfig, evaluate
from clad.inference import TrainedPlanner as PlanRunner
from clad.training.checkpoint import load_checkpoint
from clad.training.loop import train


@pytest.fixture(scope="module")
def toy(tmp_path_factory, build_store) -> Iterator[tuple[Path, Path]]:
    planners.register("toy", "toy_planner.planner:ToyPlanner")  # the registry line, here only
    tmp = tmp_path_factory.mktemp("toy")
    store = build_store(tmp, (3,))
    base = {"data": {"store": str(store), "dataset": DATASET, "horizon": 3},
            "out_dir": str(tmp / "toy_run"), "train": {"device": "cpu"}}  # fmt: skip
    config = build_config("tiny", method="toy", base=base)
    assert config.method == "toy" and config.preset == "tiny"
    assert (
        to_dict(config)["model"] == {"bias": True} and "diffusion" not in to_dict(config)["train"]
    )
    train(config, report=lambda _: None)
    yield store, tmp / "toy_run"
    del planners.PLANNERS["toy"]


def test_a_registered_planner_trains_its_own_stage(toy):
    _, run = toy
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records} == {"toy", "val"}
    assert all("hits" in r for r in records if r["stage"] == "toy")
    assert all("val_task_acc" not in r for r in records)  # it predicts no task
    summary = json.loads((run / "run.json").read_text())
    assert summary["method"] == "toy" and summary["progress"] == {"toy": 6}
    loaded = load_checkpoint(run / "checkpoints" / "last.pt", weights="raw")
    assert type(loaded.planner).__name__ == "ToyPlanner" and loaded.ema_state is not None
    assert set(loaded.raw_state) == {"head.linear.weight", "head.linear.bias"}
    assert not torch.equal(loaded.ema_state["head.linear.weight"], loaded.raw_state[
        "head.linear.weight"])  # fmt: skip


def test_it_resumes_and_extends(toy, tmp_path):
    store, _ = toy
    base = {"data": {"store": str(store), "dataset": DATASET, "horizon": 3},
            "out_dir": str(tmp_path / "r"), "train": {"device": "cpu"}}  # fmt: skip
    train(build_config("tiny", method="toy", base=base), report=lambda _: None)
    longer = build_config("tiny", method="toy", overrides=["train.toy.steps=8"], base=base)
    assert train(longer, report=lambda _: None).progress == {"toy": 8}
    lines = (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines if '"toy"' in line] == [2, 4, 6, 8]


def test_it_is_evaluated_with_the_gt_ends_and_plans(toy, tmp_path):
    store, run = toy
    config = EvalConfig(runs=(str(run),), seeds=1, device="cpu", out_dir=None)
    report = evaluate(config, report=lambda _: None)
    (row,) = [r for r in report.results if r.method == "toy"]
    assert row.gt_ends and row.sampler == "argmax"
    assert row.metrics["acc_first"].mean == 100.0  # its first action is the ground truth's

    planner = PlanRunner.from_checkpoint(run, device="cpu")
    start, goal = np.zeros(planner.loaded.dims.obs_dim, np.float32), np.ones(
        planner.loaded.dims.obs_dim, np.float32)  # fmt: skip
    texts = planner.loaded.meta.action_descriptions
    result = planner.plan(start, goal, texts[0], texts[1], seed=0)
    assert len(result.actions) == 3 and result.task is None and result.sampler == "argmax"


def test_method_and_preset_imply_each_other():
    assert build_config(None, method=None).method == "clad"
    pdpp = build_config(None, method="pdpp")
    assert pdpp == build_config("pdpp")  # --preset pdpp: --method pdpp at the paper sizes
    with pytest.raises(ConfigError, match=r"method: unknown 'nope' \(one of clad, pdpp"):
        build_config("tiny", method=None, overrides=["method=nope"])


def test_cli_lists_the_registered_methods():
    result = CliRunner().invoke(train_command, ["--dataset", "x", "--method", "nope"])
    assert result.exit_code == 2 and "'clad', 'pdpp'" in result.output


def test_a_planner_named_by_its_import_path_needs_no_registry_line():
    config = build_config("tiny", method="toy_planner.planner:ToyPlanner")
    assert config.method == "toy_planner.planner:ToyPlanner" and to_dict(config)["model"] == {
        "bias": True
    }
    assert planners.planner_class(config.method).__name__ == "ToyPlanner"
    with pytest.raises(ConfigError, match=r"method nope\.planner:X: cannot import nope\.options"):
        build_config("tiny", method="nope.planner:X")
    with pytest.raises(ConfigError, match="is not a clad.planners.base.Planner"):
        planners.planner_class("toy_planner.options:Model")
    with pytest.raises(ConfigError, match=r"or package\.module:Class"):
        planners.check_method("toy_planner")
