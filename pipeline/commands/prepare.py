"""``clad-data prepare``: fetch a dataset and run every stage up to the training windows."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.commands.common import store_option, user_errors, wait_option
from pipeline.commands.fetch import DEFAULT_RAW, fetch_settings, source_options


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
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="import: .npz with ids (action index + 1) and emb.",
)
@click.option("--workers", type=int, default=None, help="features import threads (default: cores).")
@source_options
@user_errors
def prepare(
    dataset: str,
    raw_dir: Path,
    store_url: str,
    wait: float,
    text_encoder: str,
    text_embeddings: Path | None,
    workers: int | None,
    **kw: Any,
) -> None:
    """Fetch DATASET (crosstask, coin, niv) if needed and build its store, ready to train.

    Runs fetch -> ingest (PDPP split) -> features import -> text -> windows and their arrays
    for both settings (pdpp, kepp) and the paper's horizons (CrossTask T = 3..6, COIN and NIV
    T = 3..4), then prints the clad-train command. Every stage is a no-op when up to date, so a
    re-run only says so. Only one writer per dataset at a time: --wait SECONDS waits for another.

    \b
    Examples:
      clad-data prepare crosstask --store features.zarr
      clad-data prepare niv --from ~/Downloads --text-encoder s3d
    """
    from pipeline.fetch.prepare import PrepareConfig, prepare_dataset

    config = PrepareConfig(
        dataset,
        raw_dir=raw_dir,
        store=store_url,
        text_encoder=text_encoder,
        text_embeddings=text_embeddings,
        workers=workers,
        wait=wait,
        **fetch_settings(kw),
    )
    result = prepare_dataset(config, say=click.echo)
    click.echo(f"\nnext: {result.next_command}")
