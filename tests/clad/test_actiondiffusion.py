"""ActionDiffusion (``--method actiondiffusion``): its size, shapes, the noise its loss sees, and a
tiny run trained, resumed, evaluated with the GT ends and planned with, through the real tools."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from builders.toy import DATASET

import clad.training.loop
from clad.config import ConfigError, DataDims, SamplerSpec, build_config, resolve
from clad.data.meta import RunMeta
from clad.data.windows import WindowStore
from clad.evaluation.evaluate import EvalConfig, evaluate
from clad.inference import TrainedPlanner as PlanRunner
from clad.planners.actiondiffusion.noise import scale_embeddings
from clad.planners.actiondiffusion.options import ActionDiffusionConfig
from clad.planners.actiondiffusion.planner import ActionDiffusionPlanner
from clad.planners.base import PlanInputs
from clad.training.checkpoint import build_planner, load_checkpoint
from clad.training.loop import train

CROSSTASK = DataDims(n_tasks=18, n_actions=105, obs_dim=1536, text_dim=512, horizon=3)
SMALL = DataDims(n_tasks=3, n_actions=7, obs_dim=12, text_dim=6, horizon=3)


def _planner(dims: DataDims, *overrides: str) -> ActionDiffusionPlanner:
    planner = build_planner(
        build_config("tiny", overrides=overrides, method="actiondiffusion"), dims
    )
    assert isinstance(planner, ActionDiffusionPlanner)
    return planner


def _meta(table: torch.Tensor, horizon: int = 3) -> RunMeta:
    return RunMeta("toy", "kepp", horizon, "1.0", "d1g357", "import", tuple("abcdefg"),
                   ("x", "y", "z"), {}, m_frames=3, action_text=table)  # fmt: skip


def test_the_unet_has_its_270_6_m_parameters_at_crosstask_sizes():
    config = build_config(None, method="actiondiffusion")
    assert config.preset == "paper" and config.model.attention_unet.dim == 512
    with torch.device("meta"):  # 270 M parameters, no memory
        planner = build_planner(config, CROSSTASK)
    count = sum(p.numel() for p in planner.model.unet.parameters())
    assert count == pytest.approx(270.6e6, rel=0.01)
    assert "(attention U-Net) 270.54 M" in planner.parameter_summary()


def test_method_and_preset_imply_each_other():
    config = build_config(None, method="actiondiffusion")
    assert build_config("actiondiffusion", method=None) == config
    assert config.model.diffusion.ddim_spacing == "uniform" and config.train.grad_clip == 0
    assert config.train.diffusion.warmup_start == 0 and config.model.diffusion.sampler == "ddpm"


# its code per dataset (train.sh, model/helpers.py, main_distributed_act.py; docs/recipes.md §2):
# N, lr, warm-up, halving period, steps, U-Net widths, the noise's placement, validation period
ITS_CODE = {
    ("crosstask", 3): (200, 5e-4, 4000, 6000, 24000, (512, (1, 2, 4)), "subsample", 1000),
    ("coin", 3): (200, 1e-5, 4000, 10000, 160000, (512, (1, 2, 4)), "slice", 1000),
    ("niv", 3): (50, 1e-4, 4500, 6000, 6500, (256, (1, 2, 4, 8)), "subsample", 250),
    ("niv", 4): (50, 3e-4, 4500, 6000, 6500, (256, (1, 2, 4, 8)), "subsample", 250),
}


@pytest.mark.parametrize(("dataset", "horizon"), list(ITS_CODE))
def test_its_recipe_per_dataset_is_its_codes(dataset, horizon):
    base = {"data": {"dataset": dataset, "horizon": horizon}}
    config = resolve("actiondiffusion", None, base=base).config
    n, lr, warmup, decay, steps, widths, placement, every = ITS_CODE[dataset, horizon]
    stage, model = config.train.diffusion, config.model
    assert config.recipe == f"actiondiffusion-{dataset}" and model.diffusion.n_steps == n
    assert (stage.lr, stage.warmup_steps, stage.decay_every, stage.steps) == (
        lr,
        warmup,
        decay,
        steps,
    )
    assert (model.attention_unet.dim, model.attention_unet.dim_mults) == widths
    assert model.actiondiffusion == ActionDiffusionConfig("multi_add", placement)
    assert (config.train.eval_every, config.train.grad_clip, stage.warmup_start) == (every, 0, 0)
    assert (model.diffusion.ddim_spacing, model.diffusion.sampler) == ("uniform", "ddpm")


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_shapes_for_every_horizon(horizon):
    torch.manual_seed(0)
    dims = DataDims(3, 7, 12, 6, horizon)
    planner = _planner(dims)
    planner.start_from_store(_meta(torch.randn(7, 6), horizon))
    obs, task = torch.randn(4, 2, 12), torch.tensor([0, 1, 2, 0])
    actions = torch.randint(0, 7, (4, horizon))
    out = planner.model(obs, task, actions)
    assert out.loss.shape == () and torch.isfinite(out.loss)
    out.loss.backward()
    planner.eval()
    for sampler in (SamplerSpec("ddim", 4), SamplerSpec("ddpm")):
        plan = planner.sample(PlanInputs(obs, torch.zeros(4, 2, 6)), sampler, None)
        assert plan.actions.shape == (4, horizon) and plan.action_scores.shape == (4, horizon, 7)
        assert plan.task is not None and plan.task.shape == (4,)


def test_the_loss_sees_the_embedding_noise_in_the_action_block():
    """x_t as the U-Net receives it, by hand: sqrt(ā) x0 + sqrt(1 - ā) ε, with ε's action block
    the running sum of the scaled embeddings at the pattern's indices, task and obs projected."""
    torch.manual_seed(0)
    planner = _planner(SMALL)
    table = torch.randn(7, 6) * 3 + 1
    planner.start_from_store(_meta(table))
    scaled = scale_embeddings(table)
    assert torch.equal(planner.model.noise.embeddings, scaled)
    assert scaled.min() == -1 and scaled.max() == 1
    seen = {}
    planner.model.unet.register_forward_pre_hook(lambda _, args: seen.update(x=args[0], t=args[1]))
    obs, task = torch.randn(2, 2, 12), torch.tensor([2, 0])
    actions = torch.tensor([[1, 4, 4], [6, 0, 3]])
    planner.model(obs, task, actions)
    idx = torch.as_tensor(planner.model.noise.pattern(2, 3))  # [B, T, A] indices into Dt
    rows = torch.stack([scaled[actions[b]].gather(1, idx[b]) for b in range(2)])  # [B, T, A]
    eps = rows.cumsum(dim=1)
    a = planner.model.schedule.alphas_cumprod[seen["t"]].float()[:, None, None]
    expected = a.sqrt() * F.one_hot(actions, 7) + (1 - a).sqrt() * eps
    layout = planner.model.layout
    torch.testing.assert_close(seen["x"][..., layout.action], expected)
    assert torch.equal(
        seen["x"][..., layout.task], F.one_hot(task, 3)[:, None].expand(2, 3, 3).float()
    )
    assert torch.equal(seen["x"][:, 0, layout.obs], obs[:, 0])
    assert torch.equal(seen["x"][:, 1, layout.obs], torch.zeros(2, 12))


def test_it_refuses_windows_without_text_and_a_slice_that_does_not_fit():
    with pytest.raises(ConfigError, match="its training noise is made of the actions' text"):
        _planner(DataDims(3, 7, 12, 0, 3))
    with pytest.raises(ConfigError, match=r"model.actiondiffusion.placement: slice placement "
                       r"needs A > Dt \(A 5, Dt 6\)"):  # fmt: skip
        _planner(DataDims(3, 5, 12, 6, 3), "model.actiondiffusion.placement=slice")
    _planner(SMALL, "model.actiondiffusion.placement=slice")  # A 7 > Dt 6, as COIN's 778 > 512


def _config(store: Path, out: Path, *overrides: str):
    base = {"data": {"store": str(store), "dataset": DATASET, "horizon": 3},
            "out_dir": str(out), "train": {"device": "cpu"}}  # fmt: skip
    return build_config("tiny", method="actiondiffusion", overrides=overrides, base=base)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, build_store) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("actiondiffusion")
    store = build_store(tmp, (3,))
    train(_config(store, tmp / "run"), report=lambda _: None)
    return store, tmp / "run"


def test_a_tiny_run_trains_its_stages_and_keeps_the_store_table(trained):
    store, run = trained
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records} == {"classifier", "diffusion", "val"}
    assert all(np.isfinite(r["loss"]) for r in records if "loss" in r)
    summary = json.loads((run / "run.json").read_text())
    assert summary["method"] == "actiondiffusion"
    assert summary["progress"] == {"classifier": 4, "diffusion": 6}
    loaded = load_checkpoint(run / "checkpoints" / "last.pt")  # the checkpoint alone
    assert isinstance(loaded.planner, ActionDiffusionPlanner) and loaded.weights == "ema"
    table = WindowStore.open(str(store), DATASET, "kepp", 3).action_text()
    assert table is not None and table.shape == (5, 6)
    expected = scale_embeddings(torch.from_numpy(table))
    assert torch.equal(loaded.planner.model.noise.embeddings, expected)
    assert torch.equal(loaded.ema_state["model.noise.embeddings"], expected)


def test_it_is_evaluated_with_the_gt_ends_and_plans(trained):
    _, run = trained
    config = EvalConfig(runs=(str(run),), seeds=1, device="cpu", out_dir=None,
                        sampler=SamplerSpec("ddim", 4), baselines=())  # fmt: skip
    (row,) = evaluate(config, report=lambda _: None).results
    assert row.method == "ActionDiffusion" and row.gt_ends and row.sampler == "ddim:4"
    assert row.metrics["acc_first"].mean == 100.0  # its ends are the ground truth's

    planner = PlanRunner.from_checkpoint(run, device="cpu")
    dim = planner.loaded.dims.obs_dim
    texts = planner.loaded.meta.action_descriptions
    result = planner.plan(np.zeros(dim, np.float32), np.ones(dim, np.float32), texts[0],
                          texts[1], seed=0)  # fmt: skip
    assert len(result.actions) == 3 and result.task is not None and result.sampler == "ddim:10"


def _states(path: Path) -> tuple[dict, dict]:
    loaded = load_checkpoint(path, weights="raw")
    return loaded.raw_state, loaded.ema_state


class Crash(Exception):
    pass


def test_a_killed_or_extended_run_resumes_to_the_same_weights(trained, tmp_path, monkeypatch):
    store, run = trained
    after_step = clad.training.loop._after_step

    def crash_after_diffusion_step_5(run_, stage_run, step, *args):
        logged = after_step(run_, stage_run, step, *args)
        if (stage_run.stage.name, step) == ("diffusion", 5):  # checkpointed at 3
            raise Crash
        return logged

    monkeypatch.setattr(clad.training.loop, "_after_step", crash_after_diffusion_step_5)
    with pytest.raises(Crash):
        train(_config(store, tmp_path / "cut"), report=lambda _: None)
    monkeypatch.undo()
    resumed = train(_config(store, tmp_path / "cut"), report=lambda _: None)
    for whole, cut in zip(_states(run / "checkpoints" / "last.pt"),
                          _states(resumed.last_checkpoint), strict=True):  # fmt: skip
        for key, value in whole.items():
            assert torch.equal(value, cut[key]), key
    longer = train(_config(store, tmp_path / "cut", "train.diffusion.steps=8"),
                   report=lambda _: None)  # fmt: skip
    assert longer.progress == {"classifier": 4, "diffusion": 8}
