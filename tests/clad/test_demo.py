"""clad-demo is clad-exp run demo-quick (--quick) or demo: the shipped spec holds the old quick
world and budget, and the command runs it end to end (here at the tiny preset, for speed)."""

from __future__ import annotations

import json
from dataclasses import replace

from click.testing import CliRunner

import clad.demo
from clad.commands.demo import demo
from clad.experiments.spec import ExperimentSpec, WorldSpec, load_spec

QUICK_BUDGET = ["train.classifier.steps=60", "train.diffusion.steps=120", "train.eval_every=60",
                "train.checkpoint_every=60"]  # fmt: skip
STEPS = ("train.classifier.steps=4", "train.diffusion.steps=6")
TINY = {"clad": ("train.vae.steps=4", *STEPS), "pdpp": STEPS}


def test_demo_quick_is_the_old_quick_world_and_budget():
    spec = load_spec("demo-quick")
    assert spec.simulated and spec.world == WorldSpec(tasks=2, videos_per_task=12)
    assert spec.horizons == (3, 4) and spec.training_seeds == (0,) and spec.sampling_seeds == 3
    methods = {m.name: m for m in spec.methods}
    assert list(methods) == ["clad", "pdpp", "random", "nearest-neighbour"]
    assert methods["clad"].overrides == ("train.vae.steps=60", *QUICK_BUDGET)
    assert methods["pdpp"].overrides == tuple(QUICK_BUDGET)  # PDPP has no VAE stage
    assert {methods[m].preset for m in ("clad", "pdpp")} == {"small"}
    full = clad.demo.demo_spec(clad.demo.DemoConfig(seeds=5))  # no --quick: demo, --seeds 5
    assert full.name == "demo" and full.sampling_seeds == 5


def _tiny(name: str) -> ExperimentSpec:
    """The shipped spec at the tiny preset, a few steps and a smaller 32-dim world."""
    spec = load_spec(name)
    methods = tuple(
        m if m.is_baseline else replace(m, preset="tiny", overrides=TINY[m.method])
        for m in spec.methods
    )
    return replace(spec, methods=methods, world=replace(spec.world, videos_per_task=8, dim=32))


def test_clad_demo_quick_runs_the_spec_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setattr("clad.experiments.spec.load_spec", _tiny)
    out = tmp_path / "demo"
    result = CliRunner().invoke(demo, ["--quick", "--out", str(out), "--seeds", "2"])
    assert result.exit_code == 0, result.output
    tables = json.loads((out / "tables.json").read_text())
    assert tables["spec"] == "demo-quick" and tables["simulated"]
    rows = {row["method"]: row for row in tables["tables"][0]["rows"]}
    assert set(rows) == {"CLAD", "PDPP", "random", "nearest neighbour (cosine)"}
    assert rows["CLAD"]["interval_over"] == "training seeds [0], each the mean of 2 sampling seeds"
    assert set(rows["PDPP"]["values"]) == {"3", "4"}
    assert "| CLAD | no | val |" in result.output and (out / "store" / "features.zarr").is_dir()
    assert (out / "plots" / "sr_per_horizon_crosstask.png").stat().st_size > 0

    again = CliRunner().invoke(demo, ["--quick", "--out", str(out), "--seeds", "2"])
    assert again.exit_code == 0 and "8 cells: 8 done, 0 to run" in again.output
    assert "up to date" in again.output  # the store's stages too
