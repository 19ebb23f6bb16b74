"""``clad-data validate``: check a whole store against the contract in ``schemas``."""

from __future__ import annotations

import click

from pipeline.commands.common import store_option


@click.command()
@store_option
@click.option("--dataset", "datasets", multiple=True, help="Check only this dataset (repeatable).")
@click.option("--quick", is_flag=True, help="Skip reading every stored object for its checksum.")
def validate(store_url: str, datasets: tuple[str, ...], quick: bool) -> None:
    """Check every table, array and manifest stage of a store; list each problem.

    Tables against their schemas, references between tables, offsets against the videos
    table and n_frames, window arrays against their tables, stale manifest stages (built
    from an upstream stage that has changed since) and, unless --quick, the checksum of every
    feature shard and materialised array (a truncated or altered file). Exits non-zero on any
    problem.

    \b
    Example:
      clad-data validate --store features.zarr
    """
    from pipeline.store import Store
    from pipeline.validate import validate_store

    store = Store(store_url)
    problems = validate_store(store, list(datasets) or None, quick=quick)
    for problem in problems:
        click.echo(str(problem))
    if problems:
        raise click.ClickException(f"{len(problems)} problems in {store_url}")
    click.echo(f"{store_url}: ok ({', '.join(store.datasets())})")
