"""Recipes: ``clad-train --dry-run --json`` on a CrossTask / COIN / NIV store shows each method's
recipe values equal to ``docs/recipes.md §2``with the source of every value.

The stores are the toy store of the other tests written under the dataset's name (the recipe is
picked by the store's dataset); only the names matter here, not the sizes.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from builders.toy import DATASET
from click.testing import CliRunner

from clad.commands.train import train as train_command
from clad.config import ConfigError, StageConfig, resolve, to_dict
from clad.recipes import load_recipe, parse_recipe
from clad.training.parts import lr_factor
from pipeline.stages.materialise import materialise_windows

# docs/recipes.md §2as (N, lr, warm-up, halving period, total steps) per (method, dataset, T)
PEERS = {
    ("pdpp", "crosstask", 3): (200, 5e-4, 4000, 6000, 24000),
    ("pdpp", "coin", 3): (200, 1e-5, 26667, 40000, 160000),
    ("pdpp", "niv", 3): (50, 3e-4, 1083, 1625, 6500),
    # CLAD takes ActionDiffusion's rows (its U-Net is ActionDiffusion's without attention)
    ("clad", "crosstask", 3): (200, 5e-4, 4000, 6000, 24000),
    ("clad", "coin", 3): (200, 1e-5, 4000, 10000, 160000),
    ("clad", "niv", 3): (50, 1e-4, 4500, 6000, 6500),
    ("clad", "niv", 4): (50, 3e-4, 4500, 6000, 6500),
}


def named_store(root: Path, dataset: str, horizon: int, make_toy_store: Callable[..., Any]) -> str:
    """The toy store with its dataset named ``dataset``."""
    root.mkdir(parents=True, exist_ok=True)
    toy = make_toy_store(root / "store.zarr", root, per_video=4, horizon=horizon, dataset=dataset)
    materialise_windows(toy.store, dataset, "kepp", horizon)
    return str(root / "store.zarr")


def dry_run(store: str, dataset: str, horizon: int, *args: str) -> dict:
    argv = ["--store", store, "--dataset", dataset, "--T", str(horizon), "--dry-run", "--json"]
    result = CliRunner().invoke(train_command, [*argv, *args])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


@pytest.mark.parametrize("dataset", ["crosstask", "coin", "niv"])
def test_dry_run_shows_the_peers_recipe_per_dataset(tmp_path, make_toy_store, dataset):
    horizons = sorted({t for (_, d, t) in PEERS if d == dataset})
    for horizon in horizons:
        store = named_store(tmp_path / f"T{horizon}", dataset, horizon, make_toy_store)
        for method in ("pdpp", "clad"):
            if (method, dataset, horizon) not in PEERS:
                continue
            info = dry_run(store, dataset, horizon, "--method", method)
            n, lr, warmup, decay, steps = PEERS[method, dataset, horizon]
            config, sources = info["config"], info["sources"]
            stage = config["train"]["diffusion"]
            assert config["recipe"] == f"{method}-{dataset}"
            assert config["model"]["diffusion"]["n_steps"] == n
            assert (stage["lr"], stage["warmup_steps"], stage["steps"]) == (lr, warmup, steps)
            assert (stage["warmup_start"], stage["decay_every"], stage["decay_gamma"]) == (
                0.0,
                decay,
                0.5,
            )
            train = config["train"]
            assert (train["grad_clip"], train["amp"], train["batch_size"]) == (0.0, False, 256)
            assert (train["ema_decay"], train["ema_every"], train["ema_start"]) == (0.995, 10, 400)
            assert config["model"]["unet"]["zero_final"] is True
            assert config["model"]["diffusion"]["ddim_spacing"] == "uniform"
            widths = (256, [1, 2, 4]) if method == "pdpp" else (512, [1, 2, 4])
            assert (config["model"]["unet"]["dim"], config["model"]["unet"]["dim_mults"]) == widths
            assert sources["train.diffusion.lr"] == f"recipe {method}-{dataset}"
            assert sources["data.dataset"] == "option"
            assert sources["model.classifier.hidden"] == f"preset {config['preset']}"
            assert info["parameters"][""] > 0 and info["built_on"] == "meta"


def test_the_warm_up_from_zero_is_pdpps_lambda():
    """PDPP's model/helpers.py: step / warm-up until the warm-up's end, then 0.5 ** (periods)."""
    stage = StageConfig(steps=24000, warmup_steps=4000, warmup_start=0.0, decay_every=6000)
    factor = lr_factor(stage)
    assert [factor(s) for s in (0, 1000, 3999, 4000, 9999, 10000, 16000, 23999)] == [
        0.0,
        0.25,
        3999 / 4000,
        1.0,
        1.0,
        0.5,
        0.25,
        0.125,
    ]
    assert lr_factor(StageConfig(warmup_steps=100))(0) == 0.01  # the presets' default: 1 %


def test_sources_follow_the_layers(tmp_path, make_toy_store):
    """preset < recipe < file < option < --set; the CPU presets take no recipe by themselves."""
    store = named_store(tmp_path, "niv", 3, make_toy_store)
    file = tmp_path / "c.toml"
    file.write_text("[train.diffusion]\nlr = 2e-4\nsteps = 100\n")
    info = dry_run(
        store,
        "niv",
        3,
        "--method",
        "pdpp",
        "--config",
        str(file),
        "--set",
        "train.diffusion.steps=7",
    )
    stage, sources = info["config"]["train"]["diffusion"], info["sources"]
    assert (stage["lr"], stage["steps"], stage["warmup_steps"]) == (2e-4, 7, 1083)
    assert sources["train.diffusion.lr"] == f"file {file}"
    assert sources["train.diffusion.steps"] == "--set"
    assert sources["train.diffusion.warmup_steps"] == "recipe pdpp-niv"
    small = dry_run(store, "niv", 3, "--preset", "small")
    assert small["config"]["recipe"] == "" and small["recipe"] is None
    assert small["config"]["model"]["diffusion"]["n_steps"] == 200  # the preset, unchanged
    named = dry_run(store, "niv", 3, "--preset", "small", "--recipe", "clad-niv")
    assert named["config"]["model"]["diffusion"]["n_steps"] == 50
    none = dry_run(store, "niv", 3, "--method", "pdpp", "--recipe", "none")
    assert none["config"]["train"]["grad_clip"] == 1.0 and none["config"]["recipe"] == ""


def test_a_named_recipe_implies_its_method_and_refuses_another():
    base = {"data": {"dataset": "coin", "horizon": 3}}
    assert resolve(None, None, "pdpp-coin", base=base).config.method == "pdpp"
    assert resolve(None, None, "pdpp-coin", base=base).config.preset == "paper"
    with pytest.raises(ConfigError, match="pdpp-coin: is pdpp's, not --method clad's"):
        resolve("clad", None, "pdpp-coin", base=base)
    with pytest.raises(ConfigError, match="unknown 'pdpp-mars'"):
        resolve(None, None, "pdpp-mars", base=base)


SHIPPED = sorted(p.stem for p in (Path(__file__).parents[2] / "clad/recipes").glob("*.toml"))


def test_every_shipped_recipe_resolves_and_says_where_its_values_come_from():
    for name in SHIPPED:
        recipe = load_recipe(name)
        assert name == f"{recipe.method}-{recipe.dataset}" and recipe.sources
        for horizon in (3, 4):
            base = {"data": {"dataset": recipe.dataset, "horizon": horizon}}
            assert resolve(recipe.method, None, None, base=base).config.recipe == name


def test_a_recipe_file_with_a_wrong_field_is_one_line(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[recipe]\nmethod = "clad"\ndataset = "niv"\n[config.train]\nclip = 1\n')
    base = {"data": {"dataset": "niv", "horizon": 3}}
    with pytest.raises(ConfigError, match=r"recipe .*r.toml: train.clip: unknown field"):
        resolve(None, None, str(path), base=base)
    with pytest.raises(ConfigError, match="recipe.dataset must be"):
        parse_recipe('[recipe]\nmethod = "clad"\n', "x")


@pytest.mark.parametrize("select", ["test-peer", "last"])
def test_select_is_recorded_and_reads_the_test_split_only_under_test_peer(
    tmp_path, monkeypatch, select, make_windows_store
):
    """test-peer: best.pt from the test SR every eval_every steps (train = every train window);
    last: no selection, no best.pt. The protocol is in run.json and in the printed line."""
    store = make_windows_store(tmp_path / "s")
    out = tmp_path / "run"
    argv = ["--store", store, "--dataset", DATASET, "--preset", "tiny",
            "--out", str(out), "--device", "cpu", "--select", select]  # fmt: skip
    result = CliRunner().invoke(train_command, argv)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "run.json").read_text())
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    scored = [r for r in records if r["stage"] == "val"]
    assert summary["select"] == select
    assert json.loads((out / "config.json").read_text())["train"]["select"] == select
    if select == "last":
        assert summary["selected"] == "last" and not scored
        assert not (out / "checkpoints" / "best.pt").exists()
        return
    assert summary["selected"] == "best-test-peer" and "(--select test-peer)" in result.output
    assert scored and all("test_sr" in r and "val_sr" not in r for r in scored)
    assert summary["splits"]["val_source"] == "test (test-peer)"
    assert summary["splits"]["val_subset"] == 40  # the store's one test video: 40 windows
    assert set(summary["best"]) == {"test_sr", "test_macc", "step"}


@pytest.mark.parametrize(
    ("method", "dataset", "horizon", "expected"),
    [  # docs/recipes.md §2: (N, lr, warm-up, halving period, steps, U-Net width and levels)
        ("actiondiffusion", "crosstask", 3, (200, 5e-4, 4000, 6000, 24000, 512, (1, 2, 4))),
        ("actiondiffusion", "coin", 3, (200, 1e-5, 4000, 10000, 160000, 512, (1, 2, 4))),
        ("actiondiffusion", "niv", 3, (50, 1e-4, 4500, 6000, 6500, 256, (1, 2, 4, 8))),
        ("actiondiffusion", "niv", 4, (50, 3e-4, 4500, 6000, 6500, 256, (1, 2, 4, 8))),
        ("kepp", "crosstask", 4, (200, 5e-4, 4000, 6000, 24000, 256, (1, 2, 4))),
    ],
)
def test_the_other_planners_recipes_are_the_peers(method, dataset, horizon, expected):
    base = {"data": {"dataset": dataset, "horizon": horizon}}
    config = resolve(method, None, None, base=base).config
    n, lr, warmup, decay, steps, dim, mults = expected
    unet = config.model.attention_unet if method == "actiondiffusion" else config.model.unet
    stages = [config.train.diffusion] + ([config.train.step] if method == "kepp" else [])
    assert config.recipe == f"{method}-{dataset}" and config.model.diffusion.n_steps == n
    for stage in stages:
        assert (stage.lr, stage.warmup_steps, stage.decay_every, stage.steps) == (
            lr,
            warmup,
            decay,
            steps,
        )
        assert stage.warmup_start == 0.0
    assert (unet.dim, unet.dim_mults) == (dim, mults)
    assert (config.train.grad_clip, config.train.amp) == (0.0, False)


@pytest.mark.parametrize("method", ["pdpp", "actiondiffusion", "kepp", "schema"])
def test_a_dataset_without_a_recipe_takes_the_methods_crosstask_recipe(method):
    """METHOD-default extends METHOD-crosstask: the method's own engine on any dataset (a
    method's schedule lives in its recipes only, not in a preset that disagreed with them)."""
    base = {"data": {"dataset": "fmb", "horizon": 3}}
    config = to_dict(resolve(method, None, base=base).config)
    crosstask = to_dict(resolve(method, None, base={"data": {"dataset": "crosstask"}}).config)
    assert config["recipe"] == f"{method}-default"
    assert {**config, "data": {}, "recipe": ""} == {**crosstask, "data": {}, "recipe": ""}
