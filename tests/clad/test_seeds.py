"""Every seed of a batch in one call (``clad.diffusion.seeds``, ``Planner.sample_seeds``): the
plans, scores and tasks each planner gives are bitwise those of one ``sample`` call per seed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from test_actiondiffusion import SMALL, _meta
from test_kepp import hand_planner

from clad.config import SamplerSpec, build_config
from clad.diffusion.seeds import ALIGN, SeedBatch, randn
from clad.planners.base import PlanInputs, Planner
from clad.training.checkpoint import build_planner


def _generators(n: int = 3) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(s) for s in range(n)]


def test_randn_draws_each_block_from_its_own_generator():
    seeds = SeedBatch(tuple(_generators()))
    drawn = randn((3 * 5, 4), seeds, torch.device("cpu"), torch.float32)
    for s, block in enumerate(seeds.split(drawn)):
        assert torch.equal(block, torch.randn((5, 4), generator=torch.Generator().manual_seed(s)))
    assert torch.equal(seeds.repeat(torch.arange(2)), torch.tensor([0, 1, 0, 1, 0, 1]))


def _planner(method: str, *overrides: str) -> Planner:
    torch.manual_seed(0)
    if method == "kepp":
        return hand_planner(3, n_actions=SMALL.n_actions).eval()
    config = build_config("tiny", overrides=overrides, method=method)
    planner = build_planner(config, SMALL)
    if method == "actiondiffusion":
        planner.start_from_store(_meta(torch.randn(SMALL.n_actions, SMALL.text_dim)))
    return planner.eval()


CASES = [
    ("clad", ()),
    ("clad", ("model.vae.test_latent=sample",)),  # z_s, z_g drawn per seed, before x
    ("pdpp", ()),
    ("actiondiffusion", ()),
    ("kepp", ()),
]


@pytest.mark.parametrize(("method", "overrides"), CASES)
@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
@pytest.mark.parametrize("rows", [2 * ALIGN, 5])  # 5: not aligned, one call per seed
def test_one_call_for_every_seed_gives_the_plans_of_one_call_per_seed(
    method, overrides, kind, rows
):
    planner = _planner(method, *overrides)
    obs_dim = 10 if method == "kepp" else SMALL.obs_dim
    torch.manual_seed(1)
    inputs = PlanInputs(torch.randn(rows, 2, obs_dim), torch.randn(rows, 2, SMALL.text_dim))
    sampler = SamplerSpec(kind, 4) if kind == "ddim" else SamplerSpec("ddpm")
    batched, alone = _generators(), _generators()
    for _ in range(2):  # the second batch: each generator goes on where the first left it
        together = planner.sample_seeds(inputs, sampler, batched)
        for generator, sample in zip(alone, together, strict=True):
            one = planner.sample(inputs, sampler, generator)
            assert torch.equal(one.actions, sample.actions)
            assert torch.equal(one.action_scores, sample.action_scores)
            assert (one.task is None and sample.task is None) or torch.equal(one.task, sample.task)
            assert one.variants.keys() == sample.variants.keys()


def test_a_planner_that_draws_nothing_computes_once(monkeypatch):
    from test_schema_planner import dims, run_config

    from clad.planners.schema.planner import SchemaPlanner

    planner = SchemaPlanner(run_config(Path("s"), Path("o")), dims(3)).eval()
    planner.net.descriptions.normal_()
    calls = []
    real = SchemaPlanner.sample
    monkeypatch.setattr(SchemaPlanner, "sample", lambda *a: calls.append(1) or real(*a))
    inputs = PlanInputs(torch.randn(16, 2, 30), torch.zeros(16, 2, 0))
    samples = planner.sample_seeds(inputs, SamplerSpec(), _generators(5))
    assert len(samples) == 5 and len(calls) == 1
    np.testing.assert_array_equal(samples[0].actions, samples[4].actions)


def test_clad_eval_plans_are_those_of_one_call_per_seed(
    tmp_path, monkeypatch, build_store, train_tiny
):
    from clad.evaluation.evaluate import EvalConfig, EvalWindows, labelled_plans, load_runs
    from clad.planners.clad.planner import CladPlanner

    store = build_store(tmp_path, (3,))
    run_dir = train_tiny(store, tmp_path / "run", 3)
    config = EvalConfig(runs=(str(run_dir),), seeds=3, batch_size=2 * ALIGN, out_dir=None)
    (run,) = load_runs(config, "cpu")
    windows = EvalWindows.open(str(store), "toy", "kepp", 3, "train")  # more than the 12 test
    assert len(windows) > config.batch_size
    batched = labelled_plans(run, windows, config, "cpu")
    monkeypatch.setattr(CladPlanner, "batches_seeds", False)
    alone = labelled_plans(run, windows, config, "cpu")
    for seed in range(3):
        np.testing.assert_array_equal(batched[""][seed], alone[""][seed])
