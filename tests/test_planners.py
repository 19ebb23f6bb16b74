"""The planner interface: a planner defined and registered only here trains with clad-train's
library function, is evaluated by clad-eval's and plans with clad-plan's, none of them edited.

The toy planner is one linear map from (o_s, o_g) to the action logits of every step, trained in
one stage of its own ("toy") on its own loss (cross-entropy), with an EMA; no diffusion, no task.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from materialise_helpers import DATASET
from run_helpers import build_store

from clad import planners
from clad.commands.train import train as train_command
from clad.config import ConfigError, DataDims, RunConfig, SamplerSpec, TrainConfig, build_config
from clad.data.windows import Batch
from clad.evaluation.evaluate import EvalConfig, evaluate
from clad.inference import TrainedPlanner as PlanRunner
from clad.planners.base import Conditions, Planner, PlanSample, Stage, StageLoss
from clad.training.checkpoint import load_checkpoint
from clad.training.loop import train


def plan_loss(net: Callable[..., Any], batch: Batch) -> StageLoss:
    logits = net(batch.obs)  # [B, T, A]
    loss = F.cross_entropy(logits.flatten(0, 1), batch.actions.flatten())
    return StageLoss(loss, {"hits": (logits.argmax(-1) == batch.actions).float().mean()})


class ToyHead(torch.nn.Module):
    def __init__(self, obs_dim: int, horizon: int, n_actions: int):
        super().__init__()
        self.shape = (horizon, n_actions)
        self.linear = torch.nn.Linear(2 * obs_dim, horizon * n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [B, 2, O] -> action logits [B, T, A]."""
        return self.linear(obs.flatten(1)).view(-1, *self.shape)


class ToyPlanner(Planner):
    gt_ends = True  # a baseline: the evaluation must hand it the GT ends

    def __init__(self, config: RunConfig, dims: DataDims):
        super().__init__(config, dims)
        self.head = ToyHead(dims.obs_dim, dims.horizon, dims.n_actions)

    @property
    def label(self) -> str:
        return "toy"

    def stages(self, train: TrainConfig) -> list[Stage]:
        return [Stage("toy", "head", plan_loss, train.diffusion, ema=True, validates=True)]

    @torch.no_grad()
    def sample(
        self, inputs: Conditions, sampler: SamplerSpec, generator: torch.Generator | None
    ) -> PlanSample:
        scores = self.head(inputs.obs).float()
        return PlanSample(scores.argmax(-1), scores)

    def sampler_label(self, sampler: SamplerSpec) -> str:
        return "argmax"


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Iterator[tuple[Path, Path]]:
    planners.register("toy", f"{__name__}:ToyPlanner")  # the registry line, here only
    tmp = tmp_path_factory.mktemp("toy")
    store = build_store(tmp, (3,))
    base = {"data": {"store": str(store), "dataset": DATASET, "horizon": 3},
            "out_dir": str(tmp / "toy_run"), "train": {"device": "cpu"}}  # fmt: skip
    config = planners.run_config("toy", "tiny", base=base)
    assert config.method == "toy" and config.preset == "tiny"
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
    assert isinstance(loaded.planner, ToyPlanner) and loaded.ema_state is not None
    assert set(loaded.raw_state) == {"head.linear.weight", "head.linear.bias"}
    assert not torch.equal(loaded.ema_state["head.linear.weight"], loaded.raw_state[
        "head.linear.weight"])  # fmt: skip


def test_it_resumes_and_extends(toy, tmp_path):
    store, _ = toy
    base = {"data": {"store": str(store), "dataset": DATASET, "horizon": 3},
            "out_dir": str(tmp_path / "r"), "train": {"device": "cpu"}}  # fmt: skip
    train(planners.run_config("toy", "tiny", base=base), report=lambda _: None)
    longer = planners.run_config("toy", "tiny", overrides=["train.diffusion.steps=8"], base=base)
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
    assert planners.run_config(None, None).method == "clad"
    pdpp = planners.run_config("pdpp", None)
    assert pdpp == build_config("pdpp")  # --method pdpp alone: PDPP's paper sizes
    assert planners.run_config(None, "pdpp") == pdpp
    assert planners.run_config("pdpp", "tiny") == build_config("tiny", method="pdpp")
    with pytest.raises(ConfigError, match=r"method: unknown 'nope' \(one of clad, pdpp"):
        planners.run_config(None, "tiny", overrides=["method=nope"])


def test_cli_lists_the_registered_methods():
    result = CliRunner().invoke(train_command, ["--dataset", "x", "--method", "nope"])
    assert result.exit_code == 2 and "'clad', 'pdpp'" in result.output
