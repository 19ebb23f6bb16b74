"""Experiment specs are checked whole before any work: through ``clad-exp run``, every bad spec
is one line naming the key, and nothing is written (not even ``--out``); a huge grid is
refused in an instant with its size said first; every output of a run stays under ``--out``."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from builders.toy import DATASET
from click.testing import CliRunner

from clad.commands.exp import exp
from security.cases import assert_refused, digest

BASE = f"""
datasets = ["{DATASET}"]
horizons = [3]
sampling_seeds = 1
device = "cpu"
"""
RANDOM = "[methods.random]\n"

BAD = {  # name -> (the spec's text, what the one line says)
    "method-name-up": (BASE + '[methods."../../evil"]\nmethod = "random"\n',
                       "methods: '../../evil' is not a plain name"),
    "method-name-slash": (BASE + '[methods."a/b"]\nmethod = "random"\n', "'a/b' is not a plain name"),
    "spec-name": ('name = "../x"\n' + BASE + RANDOM, "name: '../x' is not a plain name"),
    "dataset-name": (BASE.replace(f'"{DATASET}"', '"../toy"') + RANDOM, "datasets[0]: '../toy' is not a plain"),
    "dup-horizon": (BASE.replace("[3]", "[3, 4, 3]") + RANDOM, "horizons: 3 listed twice"),
    "dup-dataset": (BASE.replace(f'["{DATASET}"]', f'["{DATASET}", "{DATASET}"]') + RANDOM,
                    f"datasets: '{DATASET}' listed twice"),
    "dup-seed": (BASE + "training_seeds = [0, 1, 0]\n" + RANDOM, "training_seeds: 0 listed twice"),
    "dup-set": (BASE + '[methods.clad]\nset = ["train.seed=1", "train.seed=1"]\n',
                "methods.clad.set: 'train.seed=1' listed twice"),
    "dup-method-dataset": (BASE + f'[methods.random]\ndatasets = ["{DATASET}", "{DATASET}"]\n',
                           "methods.random.datasets: 'toy' listed twice"),
    "gt-ends-no": (BASE + '[methods.random]\ngt_ends = "no"\n',
                   "methods.random.gt_ends: true or false, got 'no'"),
    "gt-ends-int": (BASE + "[methods.random]\ngt_ends = 0\n", "methods.random.gt_ends: true or false, got 0"),
    "bool-seeds": (BASE.replace("sampling_seeds = 1", "sampling_seeds = true") + RANDOM,
                   "sampling_seeds: an integer >= 1, got True"),
    "float-seed": (BASE + "training_seeds = [0, 1.5]\n" + RANDOM, "training_seeds[1]: an integer >= 0, got 1.5"),
    "string-horizon": (BASE.replace("[3]", '["3"]') + RANDOM, "horizons[0]: an integer T, got '3'"),
    "horizon-9": (BASE.replace("[3]", "[3, 9]") + RANDOM, "horizons[1]: horizon T=9 is not supported"),
    "setting": (BASE + 'setting = "nope"\n' + RANDOM, "setting: 'nope' not one of"),
    "checkpoint": (BASE + 'checkpoint = "first"\n' + RANDOM, "checkpoint: 'first' not one of best, last"),
    "device": (BASE.replace('"cpu"', '"tpu"') + RANDOM, "device: 'tpu' not one of"),
    "store": (BASE + 'store = "s3://elsewhere"\n' + RANDOM, "store: 's3://elsewhere' not one of simulate"),
    "sampler-type": (BASE + "sampler = 10\n" + RANDOM, "sampler: a string, got 10"),
    "select": (BASE + "[methods.clad]\nselect = 1\n", "methods.clad.select: a string, got 1"),
    "set-not-list": (BASE + '[methods.clad]\nset = "train.seed=1"\n', "methods.clad.set: a list"),
    "unknown-method": (BASE + "[methods.nope]\n", "methods.nope.method: "),
    "foreign-dataset": (BASE + '[methods.random]\ndatasets = ["coin"]\n',
                        "methods.random.datasets: 'coin' is not one of the spec's datasets"),
}  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory, build_store) -> Path:
    return build_store(tmp_path_factory.mktemp("specs"), (3,))


def run(spec: Path, store: Path, out: Path, *extra: str):
    args = ["run", str(spec), "--store", str(store), "--out", str(out), *extra]
    return CliRunner().invoke(exp, args)


@pytest.mark.parametrize("name", sorted(BAD))
def test_a_bad_spec_is_one_line_and_nothing_is_written(store, tmp_path, name):
    text, message = BAD[name]
    spec = tmp_path / "spec.toml"
    spec.write_text(text)
    before = (digest(store), sorted(tmp_path.iterdir()))
    assert_refused(run(spec, store, tmp_path / "out"), f"Error: spec {spec}: ", message)
    assert (digest(store), sorted(tmp_path.iterdir())) == before


def test_a_shipped_name_cannot_climb_out_of_the_specs_folder(store, tmp_path):
    assert_refused(run(Path("../specs/demo"), store, tmp_path / "out"), "spec: no file")
    assert not (tmp_path / "out").exists()


def test_a_huge_grid_is_refused_at_once_with_its_size_first(store, tmp_path):
    seeds = ", ".join(str(s) for s in range(100_000))
    spec = tmp_path / "huge.toml"
    spec.write_text(BASE + f'training_seeds = [{seeds}]\n[methods.clad]\npreset = "tiny"\n')
    started = time.monotonic()
    result = run(spec, store, tmp_path / "out")
    assert time.monotonic() - started < 30  # counted from the spec: nothing is resolved
    lines = result.output.strip().splitlines()[1:]  # after the torch-threads line
    assert result.exit_code == 1 and len(lines) == 2, result.output
    assert lines[0] == "huge: a grid of 100000 cells"
    assert lines[1] == (
        "Error: spec huge: 100000 cells, more than --max-cells 500: pass --yes to run them all"
    )
    assert not (tmp_path / "out").exists()
    dry = run(spec, store, tmp_path / "out", "--dry-run")  # refused as fast, nothing expanded
    assert dry.exit_code == 1 and "100000 cells, more than --max-cells 500" in dry.output
    assert not (tmp_path / "out").exists()


def test_over_the_limit_runs_with_yes_and_writes_only_under_out(store, tmp_path):
    spec = tmp_path / "grid.toml"
    spec.write_text(BASE + "[methods.random]\n[methods.nearest-neighbour]\n")
    refused = run(spec, store, tmp_path / "out", "--max-cells", "1")
    assert refused.exit_code == 1 and "2 cells, more than --max-cells 1" in refused.output
    before = (digest(store), digest(tmp_path.parent))
    result = run(spec, store, tmp_path / "out", "--max-cells", "1", "--yes")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[1] == "grid: a grid of 2 cells"  # after the threads line
    after = digest(tmp_path.parent)
    changed = {k for k in after if before[1].get(k) != after[k]}
    out = str((tmp_path / "out").relative_to(tmp_path.parent))
    assert changed and all(k.startswith(out + "/") for k in changed), sorted(changed)
    assert digest(store) == before[0]
