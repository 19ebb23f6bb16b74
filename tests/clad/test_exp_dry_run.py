"""clad-exp run SPEC --dry-run on a tiny grid of the toy store: every cell listed with its state
(done, would resume, would run again, would run), protocol, curation and steps, a probed time
for the tiny cells, the grid's size, and nothing written (the directory's files unchanged)."""

from __future__ import annotations

import json
from pathlib import Path

from builders.toy import DATASET
from click.testing import CliRunner

from clad.commands.exp import exp
from clad.experiments.plan import plan_experiment

GRID = f"""
datasets = ["{DATASET}"]
horizons = [3, 4]
training_seeds = [0, 1]
sampling_seeds = 2
device = "cpu"
[methods.clad]
preset = "tiny"
[methods.random]
"""


def _files(root: Path) -> dict[str, float]:
    return {str(p.relative_to(root)): p.stat().st_mtime for p in root.rglob("*")}


def test_the_dry_run_lists_each_cells_state_and_writes_nothing(tmp_path, build_store):
    store = str(build_store(tmp_path))
    spec = tmp_path / "grid.toml"
    spec.write_text(GRID)
    out = tmp_path / "exp"
    first = plan_experiment(str(spec), store, str(out))
    assert not out.exists()  # not even the directory
    assert [c.cell.key for c in first.cells] == [
        f"{DATASET}_kepp_T{t}_{m}" for t in (3, 4) for m in ("clad_s0", "clad_s1", "random")
    ]
    assert {c.state for c in first.cells} == {"would run"}
    clad = first.cells[0]
    assert clad.steps == 14 and clad.seconds is not None and clad.seconds > 0  # 4 + 4 + 6 steps
    assert first.cells[2].steps is None and "baseline" in first.cells[2].note
    assert (
        first.grid == "1 datasets x 2 horizons x 1 trained methods x 2 training seeds + 1 baselines"
    )

    done, resumed, failed = (c.cell.path(out) for c in first.cells[:3])
    (done / "result.json").parent.mkdir(parents=True)
    (done / "result.json").write_text("{}")
    (resumed / "run" / "checkpoints").mkdir(parents=True)
    (resumed / "run" / "checkpoints" / "last.pt").write_bytes(b"")
    failed.mkdir(parents=True)
    (failed / "cell.json").write_text(json.dumps({"state": "failed", "error": "Boom: no"}))
    before = _files(tmp_path)
    result = CliRunner().invoke(
        exp, ["run", str(spec), "--store", store, "--out", str(out), "--dry-run"]
    )
    assert result.exit_code == 0, result.output
    assert _files(tmp_path) == before  # nothing written, nothing touched
    lines = result.output.splitlines()
    assert lines[0] == f"spec grid: 6 cells ({first.grid}) into {out}"

    def line(key: str) -> str:
        return next(x for x in lines if f" {key} " in x)

    assert line(f"{DATASET}_kepp_T3_clad_s0").split()[0] == "done"
    assert line(f"{DATASET}_kepp_T3_clad_s1").startswith("  would resume ")
    assert "failed before: Boom: no" in line(f"{DATASET}_kepp_T3_random")
    assert line(f"{DATASET}_kepp_T4_clad_s0").startswith("  would run ")
    assert f"{DATASET}/kepp" in line(f"{DATASET}_kepp_T4_clad_s0")
    assert "total: 1 done, 1 would resume, 1 would run again, 3 would run" in lines
    assert any(x.startswith("estimated training time of 3 of the 3 cells") for x in lines)
    assert lines[-1] == "dry run: nothing trained, evaluated or written"


def test_a_simulate_spec_before_its_store_is_built(tmp_path):
    spec = tmp_path / "sim.toml"
    spec.write_text('store = "simulate"\ndatasets = ["crosstask"]\nhorizons = [3]\n'
                    '[methods.clad]\npreset = "tiny"\n')  # fmt: skip
    plan = plan_experiment(str(spec), None, str(tmp_path / "exp"))
    assert "would be built first" in plan.store_note and not (tmp_path / "exp").exists()
    assert [c.state for c in plan.cells] == ["would run"] and plan.cells[0].seconds is None
