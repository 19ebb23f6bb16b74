"""``clad-data states``: import SCHEMA's state descriptions into states/<name>."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.commands.common import store_option, wait_option

existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)


@click.command()
@click.option("--dataset", required=True, help="Dataset name in the store.")
@click.option(
    "--from",
    "descriptors",
    type=existing_file,
    required=True,
    help="The descriptors JSON: task -> step -> {description, before [3], after [3]}.",
)
@click.option(
    "--features",
    type=existing_file,
    help="import: the embedded descriptions, .npy float [R, 6, D] (rows 0-2 before, 3-5 after).",
)
@click.option(
    "--indices",
    type=existing_file,
    help="import: rows by '<Task>_<step>' (crosstask_idices.json); without it, action order.",
)
@click.option(
    "--encoder",
    type=click.Choice(["import", "minilm"]),
    help="import (the default with --features) or minilm (384-d, the text extra).",
)
@click.option("--name", help="Store the array as states/NAME (default: the encoder's name).")
@click.option(
    "--vocabulary",
    type=click.Choice(["merged", "per-task"]),
    help="merged: average the task-steps of an action; per-task: one each, unchanged "
    "(default: what the store's actions are).",
)
@click.option("--batch-size", default=64, show_default=True, help="minilm: texts per call.")
@click.option("--device", default="cpu", show_default=True, help="minilm: torch device.")
@store_option
@wait_option
def states(
    dataset: str,
    descriptors: Path,
    features: Path | None,
    indices: Path | None,
    encoder: str | None,
    name: str | None,
    vocabulary: str | None,
    batch_size: int,
    device: str,
    store_url: str,
    wait: float,
) -> None:
    """Import per-action "before"/"after" state descriptions (SCHEMA's) into states/<name>.

    Writes float32 [A, 6, D] (3 before, 3 after, in the store's action order) and their texts
    as the table state_descriptions_<name>. Task-steps that merged into one action (CrossTask's
    133 into 105) are averaged. Without --features the texts are embedded with MiniLM.

    \b
    Examples:
      clad-data states --dataset crosstask --from data/crosstask_cot_description.json \\
          --features data/state_description_features/crosstask_state_prompt_features.npy \\
          --indices data/crosstask_idices.json --name clip
      clad-data states --dataset crosstask --from sim/descriptors_sim.json --encoder minilm
    """
    from pipeline.stages.states import StatesConfig, import_states
    from pipeline.store import Store

    config = StatesConfig(
        dataset=dataset,
        descriptors=descriptors,
        features=features,
        indices=indices,
        name=name,
        encoder=encoder,
        vocabulary=vocabulary,
        batch_size=batch_size,
        device=device,
    )
    result = import_states(Store(store_url, wait=wait), config)
    state = "up to date" if result.skipped else "written"
    unnamed = f", {len(result.unnamed)} used by no task" if result.unnamed else ""
    click.echo(
        f"states/{result.name}: {result.n_actions} actions x 6 x {result.dim} from "
        f"{result.n_task_steps} task-steps (vocabulary {result.vocabulary}: {result.n_merged} "
        f"actions of several{unnamed}; {result.source}; {state})"
    )
