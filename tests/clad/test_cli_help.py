"""Every command of every executable has a --help that explains it with an example.

The walk covers the Click trees of ``clad-data`` and ``clad`` and of each alias (``clad-train``,
..., ``clad-exp`` with its subcommands), from the scripts ``pyproject.toml`` installs.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from clad import cli as clad_cli
from pipeline import cli as data_cli

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS: dict[str, str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
ALIASES = {f"clad-{name}": name for name in clad_cli.COMMANDS}  # clad-train is clad train
ROOTS: dict[str, click.Command] = {"clad-data": data_cli.main, "clad": clad_cli.main}


def _command_of(script: str) -> click.Command:
    """The Click command an executable runs: a group's, or the aliased ``clad`` subcommand."""
    if script in ALIASES:
        command = clad_cli.main.get_command(click.Context(clad_cli.main), ALIASES[script])
        assert command is not None, script
        return command
    return ROOTS[script]


def _walk(
    command: click.Command, path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], click.Command]]:
    """``command`` and every command below it with their paths, groups before their commands."""
    yield path, command
    if isinstance(command, click.Group):
        ctx = click.Context(command)
        for name in command.list_commands(ctx):
            sub = command.get_command(ctx, name)
            assert sub is not None, f"{' '.join(path)} {name}: listed but not found"
            yield from _walk(sub, (*path, name))


CASES = [(script, *case) for script in SCRIPTS for case in _walk(_command_of(script))]


def test_every_script_is_a_root_or_an_alias_of_a_clad_command():
    assert set(SCRIPTS) == set(ROOTS) | set(ALIASES)
    for target in SCRIPTS.values():
        module, function = target.split(":")
        assert callable(getattr(importlib.import_module(module), function)), target


def test_every_registered_clad_data_command_is_importable():
    listed = {path[0] for script, path, _ in CASES if script == "clad-data" and path}
    assert listed == set(data_cli.COMMANDS)


def _spellings(script: str, path: tuple[str, ...]) -> set[str]:
    """How an example may invoke the command: ``clad train`` is also ``clad-train``."""
    names = {" ".join((script, *path))}
    if script == "clad" and path:
        names.add(" ".join((f"clad-{path[0]}", *path[1:])))
    if script in ALIASES:
        names.add(" ".join(("clad", ALIASES[script], *path)))
    return names


@pytest.mark.parametrize(
    ("script", "path", "command"), CASES, ids=[" ".join((s, *p)) for s, p, _ in CASES]
)
def test_help_explains_the_command_with_an_example(script, path, command):
    name = " ".join((script, *path))
    result = CliRunner().invoke(_command_of(script), [*path, "--help"], prog_name=script)
    assert result.exit_code == 0, result.output
    usage, _, body = result.output.partition("\n")
    assert usage.startswith(f"Usage: {name} "), usage
    assert (command.help or "").strip(), f"{name}: no docstring"
    assert "Example" in body or "A typical run" in body, f"{name}: no example in --help"
    assert any(spelled in body for spelled in _spellings(script, path)), f"{name}: no example of it"


def test_clad_lists_its_commands_one_line_each():
    output = CliRunner().invoke(clad_cli.main, ["--help"], prog_name="clad").output
    listed = output.partition("Commands:\n")[2].splitlines()
    assert [line.split()[0] for line in listed] == sorted(clad_cli.COMMANDS)
    assert all(not line.rstrip().endswith("...") for line in listed), listed


@pytest.mark.parametrize("script", SCRIPTS)
def test_version_on_each_group_and_command(script):
    result = CliRunner().invoke(_command_of(script), ["--version"], prog_name=script)
    assert result.exit_code == 0, result.output
    assert result.output == f"{script}, version {importlib.metadata.version('clad')}\n"


def test_the_installed_executables_run_their_command_under_their_own_name():
    bin_dir = Path(sys.executable).parent
    missing = [script for script in SCRIPTS if not (bin_dir / script).exists()]
    if missing:
        pytest.skip(f"not installed ({', '.join(missing)}): pip install -e .")
    path = [str(ROOT), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}  # this checkout's code
    for script in SCRIPTS:
        shown = subprocess.run(
            [str(bin_dir / script), "--help"], capture_output=True, text=True, env=env, check=True
        )
        expected = CliRunner().invoke(_command_of(script), ["--help"], prog_name=script)
        # its own name in Usage, then the help of the command it runs (words: wrapping differs)
        assert shown.stdout.split()[:12] == expected.output.split()[:12], script
