"""clad-exp on a tiny grid of the toy store: cells, skipping, a changed recipe or store, a dask
cluster of two workers equal to the sequential run, status with failed cells, the report's
intervals over training seeds and the selection of every row, a simulated world's size."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from builders.toy import DATASET
from click.testing import CliRunner

from clad.commands.exp import exp
from clad.config import ConfigError
from clad.experiments.cells import expand
from clad.experiments.report import run_experiment
from clad.experiments.spec import WorldSpec, load_spec, parse_spec
from clad.experiments.tables import README_BEGIN, README_END, render_readme, spec_digest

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

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def grid(tmp_path_factory, build_store) -> tuple[Path, str, Path]:
    """The tiny grid (4 CLAD cells, 2 random ones) run once in this process."""
    tmp = tmp_path_factory.mktemp("exp")
    store = str(build_store(tmp))
    spec = tmp / "grid.toml"
    spec.write_text(GRID)
    out = tmp / "seq"
    run_experiment(str(spec), store, str(out), say=lambda _: None, threads=1)
    return spec, store, out


def test_the_report_gives_intervals_over_training_seeds_and_the_selection(grid):
    _, _, out = grid
    tables = json.loads((out / "tables.json").read_text())
    (table,) = tables["tables"]
    clad, random = table["rows"]
    assert clad["method"] == "CLAD" and clad["select"] == "val" and not clad["gt_ends"]
    assert clad["interval_over"] == "training seeds [0, 1], each the mean of 2 sampling seeds"
    assert clad["values"]["3"]["sr"]["n"] == 2 and clad["values"]["4"]["sr"]["half_width"] >= 0
    assert random["interval_over"] == "2 sampling seeds (no training)" and random["gt_ends"]
    assert clad["paper"] == {} and random["paper"] == {}  # the toy dataset is in no paper table
    md = (out / "tables.md").read_text()
    assert "| CLAD | no | val |" in md and (out / f"plots/sr_per_horizon_{DATASET}.png").is_file()


def test_a_second_run_trains_nothing_and_a_changed_recipe_is_a_new_cell(grid, tmp_path):
    spec, store, out = grid
    before = (out / "tables.json").read_text()
    lines: list[str] = []
    run_experiment(str(spec), store, str(out), say=lines.append, threads=1)
    assert "6 cells: 6 done, 0 to run" in lines and (out / "tables.json").read_text() == before
    changed = parse_spec(
        GRID.replace('preset = "tiny"', 'preset = "tiny"\nset = ["train.diffusion.lr=2e-3"]'), "g"
    )
    old, new = expand(load_spec(str(spec)), store), expand(changed, store)
    for a, b in zip(old, new, strict=True):  # the random cells unchanged, CLAD's new
        assert (a.digest == b.digest) == ("random" in a.key)
    other = expand(load_spec(str(spec)), store, windows_of=lambda *_: "another store")
    assert all(a.digest != b.digest for a, b in zip(old, other, strict=True))
    result = CliRunner().invoke(exp, ["status", "--out", str(out)])
    assert result.exit_code == 0 and result.output.count("done") == 6


def test_a_dask_cluster_of_two_workers_equals_the_sequential_run(grid, tmp_path):
    from distributed import LocalCluster

    spec, store, out = grid
    with LocalCluster(n_workers=2, threads_per_worker=1, resources={"GPU": 1}) as cluster:
        run_experiment(str(spec), store, str(tmp_path / "dask"), scheduler="distributed",
                       address=cluster.scheduler_address, say=lambda _: None, threads=1)  # fmt: skip
    ours = json.loads((tmp_path / "dask" / "tables.json").read_text())
    assert ours["tables"] == json.loads((out / "tables.json").read_text())["tables"]


def test_a_failed_cell_is_listed_with_its_error_line(grid, tmp_path):
    spec, store, _ = grid
    bad = tmp_path / "bad.toml"
    bad.write_text(GRID.replace("training_seeds = [0, 1]", "training_seeds = [0]").replace(
        'preset = "tiny"', 'preset = "tiny"\nset = ["train.diffusion.lr=1e30"]'))  # fmt: skip
    out = tmp_path / "bad"
    run_experiment(str(bad), store, str(out), say=lambda _: None, threads=1)
    result = CliRunner().invoke(exp, ["status", "--out", str(out)])
    assert result.exit_code == 0
    lines = result.output.splitlines()
    assert sum(line.startswith("done") for line in lines) == 2  # random
    failed = [line for line in lines if line.startswith("failed")]
    assert len(failed) == 2 and all("FloatingPointError" in line for line in failed)


def test_the_readme_results_are_the_demo_tables():
    """The README section between the markers is render_readme(demo tables.json), and that
    tables.json was made by the current demo spec (its config digest, no store needed)."""
    tables = json.loads((ROOT / "tests/data/demo_tables.json").read_text())
    readme = (ROOT / "README.md").read_text()
    assert README_BEGIN in readme and README_END in readme
    start = readme.index(README_BEGIN)
    section = readme[start : readme.index(README_END) + len(README_END)]
    assert section == render_readme(tables)
    cells = expand(load_spec("demo"), "-", windows_of=lambda *_: "")
    assert tables["spec"] == "demo" and tables["spec_digest"] == spec_digest(cells)
    names = {row["method"] for row in tables["tables"][0]["rows"]}
    assert {"CLAD", "PDPP", "random", "nearest neighbour (cosine)"} <= names


def _record(name: str, method: str, seed: int, sr: float) -> dict:
    metric = {"mean": sr, "half_width": 0.0, "n_seeds": 1}
    result = {"method": method, "gt_ends": True, "sampler": "viterbi", "seeds": [0],
              "metrics": {m: metric for m in ("sr", "macc", "msiou")}}  # fmt: skip
    return {"key": f"{name}_s{seed}", "state": "done", "digest": "d", "name": name,
            "dataset": "crosstask", "setting": "kepp", "horizon": 3, "seed": seed,
            "select": "val", "recipe": "", "engine": [], "result": result}  # fmt: skip


def test_a_planners_variants_are_rows_of_their_own():
    from clad.experiments.tables import build_tables

    records = [_record("schema", "SCHEMA", s, 30.0 + s) for s in (0, 1)]
    for seed, record in enumerate(records):
        record["variants"] = [{**record["result"], "method": "SCHEMA (argmax)",
                               "metrics": {m: {"mean": 10.0 + seed, "half_width": 0.0,
                                               "n_seeds": 1} for m in ("sr", "macc", "msiou")}}]  # fmt: skip
    rows = build_tables("x", True, records, "digest")["tables"][0]["rows"]
    assert [r["method"] for r in rows] == ["SCHEMA", "SCHEMA (argmax)"]
    assert rows[0]["values"]["3"]["sr"]["mean"] == 30.5
    assert rows[1]["values"]["3"]["sr"]["mean"] == 10.5


SIMULATED = """
store = "simulate"
datasets = ["crosstask"]
horizons = [3]
[methods.random]
"""


@pytest.mark.parametrize(
    ("table", "error"),
    [
        ("[simulate]\ntasks = 2\nvideos = 8", "simulate: unknown key 'videos'"),
        ("[simulate]\ntasks = 2.5", "simulate.tasks: an integer, got 2.5"),
        ("[simulate]\nvideos_per_task = true", "simulate.videos_per_task: an integer"),
        ("[simulate]\ntasks = 999", "simulate.tasks: must be 1.."),
        ("simulate = 3", "simulate: a table, only with store = 'simulate'"),
    ],
)
def test_a_simulated_worlds_size_is_checked(table, error):
    with pytest.raises(ConfigError, match=re.escape(f"spec w: {error}")):
        parse_spec(SIMULATED.replace("[methods.random]", f"{table}\n[methods.random]"), "w")
    with pytest.raises(ConfigError, match="only with store = 'simulate'"):
        parse_spec(GRID + "[simulate]\ntasks = 2\n", "g")  # a spec on --store has no world


def test_a_simulated_worlds_size_is_in_the_spec_digest():
    spec = parse_spec(
        SIMULATED.replace("[methods", "[simulate]\ntasks = 2\ndim = 32\n[methods"), "w"
    )
    assert spec.world == WorldSpec(tasks=2, dim=32) and spec.world.settings() == {
        "tasks": 2,
        "dim": 32,
    }
    cells = expand(spec, "-", windows_of=lambda *_: "")
    assert spec_digest(cells) != spec_digest(cells, spec.world.settings())


def test_report_prints_latex_csv_and_markdown(grid):
    _, _, out = grid
    runner = CliRunner()
    latex = runner.invoke(exp, ["report", "--out", str(out), "--format", "latex"])
    assert (
        latex.exit_code == 0 and r"\begin{tabular}" in latex.output and r"\textbf{" in latex.output
    )
    plain = runner.invoke(exp, ["report", "--out", str(out), "--format", "latex", "--no-intervals"])
    assert r"\pm" not in plain.output
    table = runner.invoke(exp, ["report", "--out", str(out), "--format", "csv"]).output
    assert "method,GT a1/aT,selection,SR T=3,SR T=3 ±" in table and "\nCLAD,no,val," in table
    md = runner.invoke(exp, ["report", "--out", str(out), "--bold-best"]).output
    assert "**" in md and "| CLAD | no | val |" in md
    assert {"tables.tex", "tables.csv"} <= {p.name for p in out.iterdir()}
