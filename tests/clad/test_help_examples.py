"""Every ``Example:`` line of the ``clad`` commands' ``--help`` runs when pasted, on a fresh
simulated store (``features.zarr`` in the working directory, as the examples assume).

Training examples run as written with a tiny budget appended (``--set train.<stage>.steps=2``
for each of the method's stages: a later ``--set`` wins); a full-size (``paper``) example, which
would train for days on a CPU, runs with ``--dry-run`` appended (the config resolved, the
planner built, the store read). The examples that need what no test machine has are listed in
``NOT_RUN`` with the reason, and the test checks that list against the help, so it cannot rot.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import fields
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from clad import cli as clad_cli
from clad.demo import build_store
from clad.planners import option_types

COMMANDS = {"train", "eval", "plan", "exp"}  # demo: every example of it takes minutes
WORLD = {"tasks": 2, "videos_per_task": 12, "dim": 32}
GRID = """datasets = ["crosstask"]
horizons = [3]
sampling_seeds = 1
device = "cpu"
[methods.clad]
preset = "tiny"
[methods.random]
"""
NOT_RUN = {
    "torchrun --nproc_per_node 4 -m clad.commands.train --dataset crosstask --T 4": "4 GPUs",
    "clad-plan --run runs/fmb_fmb_T3_small --start first.png --goal last.png "
    '--start-text "grasp the round peg" --goal-text "insert the round peg"': "an FMB store",
    "clad-exp run demo": "minutes of training (./dev.sh demo runs it)",
    "clad-train --dataset crosstask --method schema --protocol schema --dry-run": (
        "a store with SCHEMA's curation (crosstask-schema: clad-data prepare --curation schema)"
    ),
    "clad-exp run ablations --store features.zarr --scheduler distributed "
    "--address tcp://h:8786": "a dask cluster",
    "clad-exp compare experiments/demo experiments/demo-lr --json": (
        "a second experiment (minutes of training); tests/clad/test_exp_compare.py compares two"
    ),
}


def examples(command: click.Command) -> list[str]:
    """The example lines of a command's help, continuations joined, comments cut."""
    text = (command.help or "").split("Example", 1)[-1].split(":", 1)[-1]
    text = re.sub(r"\s*\\\s*\n\s*", " ", text)
    lines = [line.split("  #")[0].strip() for line in text.splitlines()]
    return [line for line in lines if line.startswith(("clad", "torchrun"))]


def leaf_commands() -> dict[str, click.Command]:
    """``clad-train``, ``clad-exp run``, ...: every leaf of the commands in ``COMMANDS``."""
    found = {}
    for name in sorted(COMMANDS):
        command = clad_cli.main.get_command(click.Context(clad_cli.main), name)
        assert command is not None
        subs = command.commands if isinstance(command, click.Group) else {"": command}
        found |= {f"clad-{name} {sub}".strip(): c for sub, c in subs.items()}
    return found


# in the order a user would paste them: training before the runs are evaluated and planned with
ORDER = (
    "clad-train",
    "clad-eval",
    "clad-plan",
    "clad-exp status",
    "clad-exp report",
    "clad-exp compare",
    "clad-exp run",
)


def budget(args: list[str]) -> list[str]:
    """What is appended to a training example: a dry run at full size, else 2 steps a stage."""
    if "--dry-run" in args:
        return []
    preset = args[args.index("--preset") + 1] if "--preset" in args else "paper"
    if preset == "paper" and "--run" not in args:  # --run: the saved run's preset
        return ["--dry-run"]
    method = args[args.index("--method") + 1] if "--method" in args else "clad"
    _, train = option_types(method)
    stages = [f.name for f in fields(train) if f.name in getattr(train, "extendable", ())]
    return [arg for stage in stages for arg in ("--set", f"train.{stage}.steps=2")]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A directory with the simulated store as ``features.zarr``, start and goal features, and
    a finished tiny experiment as ``experiments/demo`` (what status and report read)."""
    from clad.experiments.report import run_experiment

    tmp = tmp_path_factory.mktemp("examples")
    build_store(tmp, WORLD, say=lambda _: None)
    o = 3 * WORLD["dim"]  # M frames of D features
    np.save(tmp / "s.npy", np.zeros(o, np.float32))
    np.save(tmp / "g.npy", np.ones(o, np.float32))
    (tmp / "grid.toml").write_text(GRID)
    store = str(tmp / "features.zarr")
    run_experiment(str(tmp / "grid.toml"), store, str(tmp / "experiments/demo"), say=lambda _: None)
    return tmp


def test_the_list_of_examples_not_run_is_current():
    every = {line for c in leaf_commands().values() for line in examples(c)}
    assert set(NOT_RUN) <= every, set(NOT_RUN) - every


@pytest.mark.slow  # about two minutes on 2 cores: 16 examples, 6 of them training
def test_every_example_runs_when_pasted(workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    runner = CliRunner()
    commands = leaf_commands()
    ran = []
    for name in sorted(commands, key=lambda n: [n.startswith(o) for o in ORDER].index(True)):
        for line in examples(commands[name]):
            if line in NOT_RUN:
                continue
            args = shlex.split(line)
            redirect = args.index(">") if ">" in args else None
            target = args[redirect + 1] if redirect is not None else None
            args = args[:redirect]
            words = name.split()
            assert args[: len(words)] == words, f"{name}: an example of another command: {line}"
            args = args[len(words) :]
            if name == "clad-train":
                args += budget(args)
            root = clad_cli.main.get_command(click.Context(clad_cli.main), words[0][5:])
            assert root is not None
            result = runner.invoke(root, [*words[1:], *args], prog_name=words[0])
            assert result.exit_code == 0, f"{line}\n{result.output}"
            if target:
                Path(target).write_text(result.output)
            ran.append(line)
    assert len(ran) >= 15, ran
    assert (workdir / "runs/visual/run.json").is_file() and (workdir / "table.tex").is_file()
