"""``clad-data transitions``: count the train videos' consecutive action pairs."""

from __future__ import annotations

import click

from pipeline.commands.common import store_option, wait_option


@click.command()
@click.option("--dataset", required=True, help="Dataset name in the store.")
@store_option
@wait_option
def transitions(dataset: str, store_url: str, wait: float) -> None:
    """Count how often each action follows another in DATASET's train videos.

    Writes tables/transitions.parquet (from_action, to_action, count; self-loops kept): the
    procedure knowledge graph of KEPP and the transition matrix of SCHEMA's Viterbi decoding.
    Only train videos count. `clad-data windows` builds it too.

    \b
    Example:
      clad-data transitions --dataset crosstask
    """
    from pipeline.stages.transitions import build_transitions
    from pipeline.store import Store

    result = build_transitions(Store(store_url, wait=wait), dataset)
    state = "up to date" if result.skipped else "written"
    click.echo(
        f"transitions: {result.n_pairs} pairs ({result.n_self_loops} self-loops) over "
        f"{result.n_actions} actions from {result.n_videos} train videos ({state})"
    )
