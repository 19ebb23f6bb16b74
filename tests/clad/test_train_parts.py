"""The loop's helpers that changed for speed change no bit: the EMA's multi-tensor update, the
foreach AdamW; and a non-finite loss is still one ``FloatingPointError``, found before anything
is saved."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from builders.toy import DATASET

from clad.config import DataDims, build_config
from clad.training.checkpoint import build_planner
from clad.training.loop import train
from clad.training.parts import EMA, LossWatch
from pipeline.stages.materialise import materialise_windows

DIMS = DataDims(n_tasks=3, n_actions=7, obs_dim=12, text_dim=6, horizon=4)


def _planner():
    config = build_config("tiny")
    torch.manual_seed(0)
    return build_planner(config, DIMS)


def _per_tensor_ema(average, model, decay: float, step: int, start: int) -> None:
    """The EMA update as it was, one tensor at a time (the reference)."""
    with torch.no_grad():
        if step < start:
            average.load_state_dict(model.state_dict())
            return
        for avg, new in zip(average.parameters(), model.parameters(), strict=True):
            avg.lerp_(new, 1.0 - decay)
        for buffer, value in zip(average.buffers(), model.buffers(), strict=True):
            buffer.copy_(value)


def test_the_multi_tensor_ema_is_bitwise_the_per_tensor_one():
    planner = _planner()
    ema = EMA(planner, 0.9, 1, 3)
    reference = copy.deepcopy(ema.model)
    generator = torch.Generator().manual_seed(1)
    for step in range(1, 8):  # before and after ema_start
        with torch.no_grad():
            for p in planner.parameters():
                p.add_(torch.randn(p.shape, generator=generator) * 1e-2)
        ema.update(planner, "", step)
        _per_tensor_ema(reference, planner, 0.9, step, 3)
        ours, theirs = ema.model.state_dict(), reference.state_dict()
        assert ours.keys() == theirs.keys()
        assert all(torch.equal(ours[k], theirs[k]) for k in ours), step


def test_foreach_adamw_is_bitwise_the_per_parameter_loop():
    """torch's default on a CPU is the loop; ``train.optimizer = "foreach"`` must not change a
    bit of a run (the fused kernels do: they are opt-in)."""
    weights = {}
    for foreach in (False, True):
        planner = _planner()
        params = [p for p in planner.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-2, foreach=foreach)
        generator = torch.Generator().manual_seed(2)
        for _ in range(5):
            for p in params:
                p.grad = torch.randn(p.shape, generator=generator)
            optimizer.step()
        weights[foreach] = [p.detach().clone() for p in params]
    assert all(torch.equal(a, b) for a, b in zip(*weights.values(), strict=True))


def test_the_watch_names_the_first_non_finite_loss():
    watch = LossWatch("diffusion", torch.device("cpu"))
    watch.check()  # nothing yet
    for step, value in enumerate([1.0, 2.0, float("inf"), float("nan"), 3.0]):
        watch.add(torch.tensor(value), step)
    with pytest.raises(FloatingPointError, match=r"^diffusion step 2: loss is inf$"):
        watch.check()
    fine = LossWatch("vae", torch.device("cpu"))
    fine.add(torch.tensor(0.5), 0)
    fine.check()


def test_a_diverging_run_stops_in_one_line_before_saving_its_weights(
    tmp_path: Path, make_toy_store
):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path, per_video=12)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    base = {
        "data": {"store": str(tmp_path / "s.zarr"), "dataset": DATASET, "horizon": 3},
        "out_dir": str(tmp_path / "run"),
        "train": {"device": "cpu"},
    }
    overrides = ["train.diffusion.lr=1e30", "train.diffusion.steps=40", "train.check_every=4"]
    config = build_config("tiny", overrides=overrides, base=base)
    with pytest.raises(FloatingPointError, match=r"^diffusion step \d+: loss is (nan|inf)") as err:
        train(config, report=lambda _: None)
    step = int(str(err.value).split()[2].rstrip(":"))
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    saved = torch.load(last, weights_only=False)["progress"].get("diffusion", 0)
    assert saved <= step  # no checkpoint after the step whose loss was not finite
