"""Options shared by the ``clad-data`` commands (errors become one line in ``schemas.cli``)."""

from __future__ import annotations

import click

from schemas.layout import DEFAULT_STORE

IN_PROCESS = ("memory://",)  # fsspec stores that live and die with one process


def _not_in_memory(ctx: click.Context, param: click.Parameter, value: str) -> str:
    """Refuse ``memory://``: each command is its own process, so what it wrote would vanish."""
    if str(value).startswith(IN_PROCESS):
        raise click.ClickException(
            f"{value} [--store]: an in-memory store lives only as long as one process, and "
            "every clad-data command is a new one; use a directory or a remote URL "
            "(memory:// stays available to the Python API)"
        )
    return value


store_option = click.option(
    "--store",
    "store_url",
    default=DEFAULT_STORE,
    show_default=True,
    callback=_not_in_memory,
    help="Store directory or fsspec URL (file://, s3://, ...).",
)

wait_option = click.option(
    "--wait",
    type=click.FloatRange(min=0),
    default=0,
    show_default=True,
    metavar="SECONDS",
    help="Wait up to SECONDS for another writer of this dataset, then refuse.",
)
