"""``clad-data``: the Click entry point. Commands load lazily so ``--help`` stays fast.

Each command lives in ``pipeline/commands/<name>.py`` as a thin layer: parse options into a
frozen config, call one library function, report. Library errors (``schemas.CladDataError``)
become one-line ``click.ClickException``s there.
"""

from __future__ import annotations

import importlib

import click

from schemas.cli import CONTEXT_SETTINGS, GuardedGroup

# command name -> "module:attribute"; modules are imported only when the command runs
COMMANDS = {
    "ingest": "pipeline.commands.ingest:ingest",
    "windows": "pipeline.commands.windows:windows",
    "features": "pipeline.commands.features:features",
    "text": "pipeline.commands.text:text",
    "states": "pipeline.commands.states:states",
    "transitions": "pipeline.commands.transitions:transitions",
    "simulate": "pipeline.commands.simulate:simulate",
    "simulate-fmb": "pipeline.commands.fmb:simulate_fmb",
    "validate": "pipeline.commands.validate:validate",
    "info": "pipeline.commands.info:info",
    "fetch": "pipeline.commands.fetch:fetch",
    "prepare": "pipeline.commands.prepare:prepare",
}


class LazyGroup(GuardedGroup):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        module_name, attribute = COMMANDS[cmd_name].split(":")
        return getattr(importlib.import_module(module_name), attribute)


@click.group(cls=LazyGroup, context_settings=CONTEXT_SETTINGS)
@click.version_option(package_name="clad")
def main() -> None:
    """Turn procedure-planning datasets into a versioned feature store.

    \b
    A typical run:
      clad-data ingest crosstask --raw crosstask_release --store features.zarr
      clad-data features import --dataset crosstask --from processed_data
      clad-data text --dataset crosstask --encoder minilm
      clad-data windows --dataset crosstask --setting kepp --T 3-6
      clad-data validate
    """
