"""A planner from another package: installed (``pip install --target``) from a tiny separate
project that declares it in the ``clad.planners`` entry-point group, then trained, evaluated,
planned with and run in a ``clad-exp`` grid through the unchanged CLIs, each a subprocess.

The package is ``tests/clad/toy_planner`` renamed ``toyext``, with a ``pyproject.toml`` of its
own; nothing in ``clad/`` names it. Its options (``toyext/options.py``) type its ``model`` and
``train`` sections, which ``--set`` checks and ``config.json`` records.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from builders.toy import DATASET, DIM

ROOT = Path(__file__).resolve().parents[2]
TOY = Path(__file__).resolve().parent / "toy_planner"
PYPROJECT = """[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "toyext"
version = "0.0.1"

[project.entry-points."clad.planners"]
toyext = "toyext.planner:ToyPlanner"

[tool.setuptools]
packages = ["toyext"]
"""
SPEC = """datasets = ["{dataset}"]
horizons = [3]
training_seeds = [0]
sampling_seeds = 1
device = "cpu"

[methods.toyext]
preset = "tiny"

[methods.by-path]
method = "toyext.planner:ToyPlanner"
preset = "tiny"
set = ["train.toy.steps=4"]

[methods.random]
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict[str, str]:
    """The environment of the subprocesses: this checkout, then the package's install target."""
    tmp = tmp_path_factory.mktemp("toyext")
    source = tmp / "src"
    shutil.copytree(TOY, source / "toyext", ignore=shutil.ignore_patterns("__pycache__"))
    planner = source / "toyext" / "planner.py"
    planner.write_text(planner.read_text().replace("toy_planner.options", "toyext.options"))
    (source / "pyproject.toml").write_text(PYPROJECT)
    target = tmp / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--no-index", "--target", str(target), str(source)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    assert (target / "toyext" / "planner.py").is_file()
    path = os.pathsep.join([str(ROOT), str(target)])  # not tests/clad: toy_planner is not there
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}


def cli(env: dict[str, str], command: str, *args: str, cwd: Path) -> str:
    """Run ``clad-<command>`` (its module) with ``args``; its stdout (stderr in the failure)."""
    module = {"train": "train", "eval": "evaluate", "plan": "plan", "exp": "exp"}[command]
    done = subprocess.run(
        [sys.executable, "-m", f"clad.commands.{module}", *args],
        cwd=cwd, env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 0, f"clad-{command} {' '.join(args)}:\n{done.stderr[-3000:]}"
    return done.stdout


def test_every_cli_runs_an_installed_planner(installed, tmp_path, build_store):
    store = build_store(tmp_path, (3,))
    common = ["--store", str(store), "--dataset", DATASET, "--T", "3", "--device", "cpu"]
    out = cli(installed, "train", *common, "--method", "toyext", "--preset", "tiny",
              "--set", "model.bias=false", "--out", "runs/toy", cwd=tmp_path)  # fmt: skip
    assert "run directory: runs/toy" in out
    config = json.loads((tmp_path / "runs/toy/config.json").read_text())
    assert config["method"] == "toyext" and config["model"] == {"bias": False}
    assert config["train"]["toy"]["steps"] == 6  # its own stage, from its own options

    by_path = cli(installed, "train", *common, "--method", "toyext.planner:ToyPlanner",
                  "--preset", "tiny", "--set", "train.toy.steps=2", cwd=tmp_path)  # fmt: skip
    assert "runs/toy_kepp_T3_tiny-toyext-planner-ToyPlanner" in by_path

    report = cli(installed, "eval", "--run", "runs/toy", "--seeds", "1", "--device", "cpu",
                 "--out", "eval", cwd=tmp_path)  # fmt: skip
    assert "| toy | yes | argmax |" in report
    assert (tmp_path / "eval/report.json").is_file()

    np.save(tmp_path / "s.npy", np.zeros(3 * DIM, np.float32))
    np.save(tmp_path / "g.npy", np.ones(3 * DIM, np.float32))
    names = json.loads((tmp_path / "eval/report.json").read_text())["action_names"]
    plan = cli(installed, "plan", "--run", "runs/toy", "--start", "s.npy", "--goal", "g.npy",
               "--start-text", names[0], "--goal-text", names[1], "--device", "cpu", "--json",
               cwd=tmp_path)  # fmt: skip
    assert len(json.loads(plan)["actions"]) == 3

    (tmp_path / "grid.toml").write_text(SPEC.format(dataset=DATASET))
    cli(installed, "exp", "run", "grid.toml", "--store", str(store), "--out", "exp", cwd=tmp_path)
    tables = json.loads((tmp_path / "exp/tables.json").read_text())
    rows = {row["name"]: row for table in tables["tables"] for row in table["rows"]}
    assert set(rows) == {"toyext", "by-path", "random"} and rows["toyext"]["method"] == "toy"


def test_an_unknown_option_of_its_section_is_refused(installed, tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "clad.commands.train", "--dataset", DATASET, "--method", "toyext",
         "--set", "model.width=3", "--dry-run"],
        cwd=tmp_path, env=installed, capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 1 and "model.width: unknown field (one of bias)" in done.stderr


def test_listing_the_methods_imports_no_torch(installed):
    code = (
        "import sys, clad.commands.train as t, clad.planners as p; "
        "assert 'toyext' in p.methods(), p.methods(); "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], env=installed, check=True)
