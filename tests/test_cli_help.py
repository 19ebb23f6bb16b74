"""Every command of every entry point has a --help that explains it with an example."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner

from pipeline.cli import COMMANDS, main


def _leaf_commands(group: click.Group, ctx: click.Context, prefix: tuple[str, ...] = ()):
    for name in group.list_commands(ctx):
        command = group.get_command(ctx, name)
        if isinstance(command, click.Group):
            yield from _leaf_commands(command, ctx, (*prefix, name))
        else:
            yield (*prefix, name), command


def _clad_data_commands():
    ctx = click.Context(main)
    return list(_leaf_commands(main, ctx))


def test_every_registered_command_is_importable():
    assert {path[0] for path, _ in _clad_data_commands()} == set(COMMANDS)


@pytest.mark.parametrize("path", [p for p, _ in _clad_data_commands()], ids=" ".join)
def test_clad_data_command_help_has_an_example(path):
    result = CliRunner().invoke(main, [*path, "--help"])
    assert result.exit_code == 0, result.output
    assert "clad-data" in result.output, f"{' '.join(path)} --help shows no example"


@pytest.mark.parametrize("module", ["train", "evaluate", "plan", "demo"])
def test_clad_command_help_has_an_example(module):
    import importlib

    command = getattr(importlib.import_module(f"clad.commands.{module}"), module)
    result = CliRunner().invoke(command, ["--help"])
    assert result.exit_code == 0, result.output
    assert "clad-" in result.output
