"""``clad-data ingest``: raw annotations -> the store's base tables."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.commands.common import store_option, wait_option
from schemas.cli import settings


@click.command()
@click.argument("dataset")
@click.option(
    "--raw",
    type=click.Path(path_type=Path),
    required=True,
    help="The downloaded release: a directory (or, for COIN, COIN.json).",
)
@store_option
@wait_option
@click.option(
    "--split",
    default="pdpp",
    show_default=True,
    help="pdpp, plate (CrossTask), schema (COIN, NIV), official, random[:FRAC[:SEED]], or a "
    "file of 'VIDEO_ID[,SPLIT]' lines.",
)
@click.option(
    "--vocabulary",
    type=click.Choice(["merged", "per-task", "schema"]),
    default=None,
    help="CrossTask only: merge steps by name (105 actions, the default), keep the 133 "
    "task-steps, or keep them in SCHEMA's order (schema).",
)
@click.option(
    "--name",
    default=None,
    help="The dataset's name in the store (default: DATASET): several curations of one "
    "dataset side by side, e.g. crosstask-schema beside crosstask. Later stages take it as "
    "--dataset.",
)
def ingest(
    dataset: str,
    raw: Path,
    store_url: str,
    wait: float,
    split: str,
    vocabulary: str | None,
    name: str | None,
) -> None:
    """Parse DATASET's raw annotations (crosstask, coin, niv, fmb) into the store's tables.

    Writes tasks, actions, videos and steps atomically; re-running with unchanged inputs only
    says the store is up to date. Splits: pdpp (PDPP's published 70/30 lists), plate
    (CrossTask: PlaTe's lists, which SCHEMA uses), schema (COIN, NIV: SCHEMA's lists), official
    (CrossTask videos_val.csv as test, COIN's subset), random[:FRAC[:SEED]] (per task, FRAC to
    train; default 0.7:0), or a file with one VIDEO_ID (test) or VIDEO_ID,SPLIT per line,
    unlisted videos train. The peers' lists are read from --raw or its parent, where
    `clad-data fetch` puts them.

    \b
    Example:
      clad-data ingest crosstask --raw crosstask_release --store features.zarr
      clad-data ingest coin --raw coin --split official
      clad-data ingest crosstask --raw clad-raw/crosstask/crosstask_release \\
          --split plate --vocabulary schema --name crosstask-schema   # SCHEMA's curation
    """
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.ingest import run_ingest
    from pipeline.store import Store

    options = {"vocabulary": vocabulary} if vocabulary else {}
    config = settings(
        IngestConfig, dataset=dataset, raw=raw, split=split, options=options, name=name
    )
    result = run_ingest(Store(store_url, wait=wait), config)
    counts = ", ".join(f"{n} {table}" for table, n in result.counts.items())
    splits = ", ".join(f"{part} {n}" for part, n in result.splits.items())
    if result.up_to_date:
        click.echo(f"{result.dataset}: up to date in {store_url} ({counts}; splits: {splits})")
        return
    click.echo(f"{result.dataset}: ingested {counts} into {store_url} (splits: {splits})")
    for note in result.notes:
        click.echo(f"  note: {note}")
