"""``clad-data``: the Click entry point. Commands load lazily so ``--help`` stays fast.

Each command lives in ``pipeline/commands/<name>.py`` as a thin layer: parse options into a
frozen config, call one library function, report. Library errors (``schemas.CladDataError``)
become one-line ``click.ClickException``s in the group (``schemas.cli``), not in the commands.
"""

from __future__ import annotations

import click

from schemas.cli import CONTEXT_SETTINGS, LazyGroup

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


@click.group(cls=LazyGroup, lazy_commands=COMMANDS, context_settings=CONTEXT_SETTINGS)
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
