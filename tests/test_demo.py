"""The demo end to end on a tiny world: every stage runs and the report holds every method."""

from __future__ import annotations

import json

from clad.demo import DemoConfig, run_demo
from pipeline.simulate.crosstask import SimulateConfig

TINY_TRAINING = (
    "train.vae.steps=4",
    "train.classifier.steps=4",
    "train.diffusion.steps=6",
)


def test_demo_trains_and_evaluates_clad_pdpp_and_baselines(tmp_path):
    world = SimulateConfig(out=tmp_path / "unused", tasks=2, videos_per_task=8, dim=32)
    config = DemoConfig(
        out=tmp_path / "demo", simulate=world, seeds=2, preset="tiny", train_overrides=TINY_TRAINING
    )
    lines: list[str] = []
    result = run_demo(config, say=lines.append)
    assert set(result.windows) == {3, 4}
    for name in ("clad_T3", "pdpp_T3", "clad_T4", "pdpp_T4"):
        assert (config.out / "runs" / name / "checkpoints" / "last.pt").is_file()
    report = json.loads((config.out / "eval" / "report.json").read_text())
    markdown = (config.out / "eval" / "report.md").read_text()
    for method in ("CLAD", "PDPP", "random", "nearest neighbour"):
        assert f"| {method}" in markdown
    assert "## T = 3" in markdown and "## T = 4" in markdown
    assert (config.out / "eval" / "plots" / "sr_per_horizon.png").stat().st_size > 0
    assert report  # the machine-readable twin of the table

    again: list[str] = []
    run_demo(config, say=again.append)  # a re-run resumes: the store stages are up to date
    assert any("up to date" in line for line in again)
