"""``clad-data transitions``: count the train videos' consecutive action pairs."""

from __future__ import annotations

import click

from pipeline.commands.common import store_option, wait_option


@click.command()
@click.option("--dataset", required=True, help="Dataset name in the store.")
@click.option(
    "--videos",
    type=click.Choice(["train", "features", "kept"]),
    default="train",
    show_default=True,
    help="Which train videos count: all; those with features (SCHEMA's matrix); those the "
    "windows rules keep, i.e. that have windows (KEPP's graph). The last two need features.",
)
@store_option
@wait_option
def transitions(dataset: str, videos: str, store_url: str, wait: float) -> None:
    """Count how often each action follows another in DATASET's train videos.

    Writes tables/transitions.parquet (from_action, to_action, count, first_seen; self-loops
    kept): the procedure knowledge graph of KEPP and the transition matrix of SCHEMA's Viterbi
    decoding. Only train videos count. first_seen ranks each pair by its first occurrence in
    the train list's order, the order KEPP's search breaks ties by. `clad-data windows` builds
    the table too.

    \b
    Example:
      clad-data transitions --dataset crosstask
      clad-data transitions --dataset crosstask --videos kept   # KEPP's 1,921 train videos
    """
    from pipeline.stages.transitions import build_transitions
    from pipeline.store import Store

    result = build_transitions(Store(store_url, wait=wait), dataset, videos)
    state = "up to date" if result.skipped else "written"
    click.echo(
        f"transitions: {result.n_pairs} pairs ({result.n_self_loops} self-loops) over "
        f"{result.n_actions} actions from {result.n_videos} train videos "
        f"(videos: {videos}; {state})"
    )
