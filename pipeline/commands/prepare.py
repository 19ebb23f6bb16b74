"""``clad-data prepare``: fetch a dataset and run every stage up to the training windows."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.commands.common import store_option, wait_option
from pipeline.commands.fetch import DEFAULT_RAW, fetch_settings, source_options
from schemas.cli import HorizonType, horizons_of
from schemas.curations import CURATIONS

existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)


def states_options(func):
    """``--states-from`` and its companions: SCHEMA's descriptions into ``states/<name>``."""
    options = [
        click.option(
            "--states-from",
            "states_from",
            type=existing_file,
            help="SCHEMA's descriptors JSON (task -> step -> before/after): adds the states "
            "stage, as clad-data states --from.",
        ),
        click.option(
            "--states-features",
            type=existing_file,
            help="states: the embedded descriptions, .npy [R, 6, D] (else MiniLM embeds them).",
        ),
        click.option(
            "--states-indices",
            type=existing_file,
            help="states: rows by '<Task>_<step>' (SCHEMA's crosstask_idices.json).",
        ),
        click.option(
            "--states-name",
            help="states: store states/NAME (default: the encoder's name); clad-train "
            "--method schema reads it with --set model.schema.states=NAME.",
        ),
    ]
    for option in reversed(options):
        func = option(func)
    return func


@click.command()
@click.argument("dataset")
@click.option(
    "--raw-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=DEFAULT_RAW,
    show_default=True,
    help="The fetch download directory (fetched into when not there yet).",
)
@store_option
@wait_option
@click.option(
    "--text-encoder",
    type=click.Choice(["minilm", "s3d", "import"]),
    default="minilm",
    show_default=True,
    help="minilm (offline, the text extra), s3d (fetches the S3D weights) or import.",
)
@click.option(
    "--text-embeddings",
    type=existing_file,
    help="import: .npz with ids (action index + 1) and emb.",
)
@click.option(
    "--setting",
    "settings",
    type=click.Choice(["pdpp", "kepp"]),
    multiple=True,
    help="Window setting(s), repeatable (default: both).",
)
@click.option(
    "--curation",
    "curations",
    type=click.Choice(list(CURATIONS)),
    multiple=True,
    help="Curation(s) side by side, repeatable: pdpp (the default: PDPP's split, 105 "
    "CrossTask actions, the pdpp and kepp windows) and schema (DATASET-schema: SCHEMA's lists, "
    "133 task-steps, its window rules). docs/data.md#curations",
)
@click.option(
    "--T",
    "horizons",
    type=HorizonType(),
    multiple=True,
    help="Horizon(s): T, A-B or A,B, repeatable (default: the paper's for DATASET).",
)
@states_options
@click.option(
    "--dry-run",
    is_flag=True,
    help="List what would be fetched and which stages are committed already; fetch and write nothing.",
)
@click.option("--workers", type=int, default=None, help="features import threads (default: cores).")
@source_options
def prepare(
    dataset: str,
    raw_dir: Path,
    store_url: str,
    wait: float,
    text_encoder: str,
    text_embeddings: Path | None,
    settings: tuple[str, ...],
    curations: tuple[str, ...],
    horizons: tuple[tuple[int, ...], ...],
    states_from: Path | None,
    states_features: Path | None,
    states_indices: Path | None,
    states_name: str | None,
    dry_run: bool,
    workers: int | None,
    **kw: Any,
) -> None:
    """Fetch DATASET (crosstask, coin, niv) if needed and build its store, ready to train.

    Runs fetch -> ingest (PDPP split) -> features import -> text -> windows and their arrays
    for both settings (pdpp, kepp) and the paper's horizons (CrossTask T = 3..6, COIN and NIV
    T = 3..4) -> transitions (KEPP's graph, SCHEMA's matrix) and, with --states-from, SCHEMA's
    state descriptions; with --curation schema also SCHEMA's curation as DATASET-schema; then
    prints the clad-train command. Every stage is a no-op when up to
    date, so a re-run only says so. Only one writer per dataset at a time: --wait SECONDS waits
    for another.

    \b
    Examples:
      clad-data prepare crosstask --store features.zarr
      clad-data prepare niv --from ~/Downloads --text-encoder s3d
      clad-data prepare crosstask --curation pdpp --curation schema   # every protocol's store
      clad-data prepare crosstask --dry-run   # what it would fetch and build
      clad-data prepare crosstask --states-from SCHEMA/data/crosstask_cot_description.json \\
          --states-features SCHEMA/data/state_description_features/crosstask_state_prompt_features.npy \\
          --states-indices SCHEMA/data/crosstask_idices.json --states-name clip
    """
    from pipeline.fetch.prepare import SETTINGS, PrepareConfig
    from pipeline.fetch.prepare import prepare_dataset as run
    from pipeline.stages.states import StatesConfig

    states = None
    if states_from is not None:
        states = StatesConfig(
            dataset, states_from, features=states_features, indices=states_indices,
            name=states_name,
        )  # fmt: skip
    elif states_features or states_indices or states_name:
        raise click.UsageError(
            "--states-features, --states-indices and --states-name need --states-from"
        )
    config = PrepareConfig(
        dataset,
        raw_dir=raw_dir,
        store=store_url,
        text_encoder=text_encoder,
        text_embeddings=text_embeddings,
        settings=settings or SETTINGS,
        curations=curations or ("pdpp",),
        horizons=horizons_of(horizons) if horizons else None,
        states=states,
        workers=workers,
        wait=wait,
        **fetch_settings(kw),
    )
    if dry_run:
        from pipeline.fetch.prepare import plan_prepare

        for line in plan_prepare(config):
            click.echo(line)
        return
    result = run(config, say=click.echo)
    click.echo(f"\nnext: {result.next_command}")
