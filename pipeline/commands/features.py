"""``clad-data features``: per-video features into the store (``import`` and ``encode``)."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.commands.common import store_option, wait_option
from pipeline.commands.features_encode import encode
from pipeline.distributed import SCHEDULERS, Scheduler
from schemas.cli import settings

SHOW_MISSING = 10  # missing videos named on the terminal; the manifest lists them all


@click.group()
def features() -> None:
    """Put per-video visual features into the store.

    \b
    Example:
      clad-data features import --dataset crosstask --from processed_data
    """


@features.command("import")
@click.option("--dataset", required=True, help="Dataset in the store (ingested first).")
@click.option(
    "--from",
    "source",
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Directory of released feature files, <feature_stem>.npy or .npz per video.",
)
@store_option
@wait_option
@click.option(
    "--dim", type=int, default=None, help="Expected feature dim (default: the first file's)."
)
@click.option(
    "--chunk-frames", type=int, default=128, show_default=True, help="Rows per inner chunk."
)
@click.option("--shard-frames", type=int, default=16384, show_default=True, help="Rows per shard.")
@click.option("--scheduler", type=click.Choice(SCHEDULERS), default="threads", show_default=True)
@click.option("--address", default=None, help="tcp://host:port of a dask scheduler (distributed).")
@click.option("--workers", type=int, default=None, help="Local workers (default: one per core).")
@click.option(
    "--allow-missing",
    is_flag=True,
    help="Import although some videos have no feature file (they get no frames; counted).",
)
@click.option(
    "--force", is_flag=True, help="Rewrite even when up to date (validate found a bad shard)."
)
def import_(
    dataset: str,
    source: Path,
    store_url: str,
    wait: float,
    dim: int | None,
    chunk_frames: int,
    shard_frames: int,
    scheduler: Scheduler,  # one of SCHEDULERS (click.Choice)
    address: str | None,
    workers: int | None,
    allow_missing: bool,
    force: bool,
) -> None:
    """Import released per-video feature files (S3D pickled dicts, .npy, .npz).

    Files are matched to videos by the videos table's feature_stem, checked (shape, dtype,
    dim, no NaN/inf), and written to one concatenated float32 array with offsets. Pickled
    files are read with a restricted unpickler: numpy arrays and plain containers only.
    Re-running an unchanged import does nothing; an interrupted one resumes. A video without a
    file is an error unless --allow-missing. Only one writer per dataset at a time (--wait).

    \b
    Example:
      clad-data features import --dataset crosstask --from processed_data \\
          --store features.zarr --scheduler processes --workers 2
    """
    from pipeline.distributed import SchedulerConfig
    from pipeline.stages.features_import import ImportConfig, import_features
    from pipeline.store import Store

    config = settings(
        ImportConfig,
        dataset,
        source,
        dim=dim,
        chunk_frames=chunk_frames,
        shard_frames=shard_frames,
        scheduler=settings(SchedulerConfig, scheduler, address=address, workers=workers),
        allow_missing=allow_missing,
        force=force,
    )
    result = import_features(Store(store_url, wait=wait), config)
    if result.skipped:
        click.echo(f"{dataset}: features are up to date (nothing written)")
        return
    click.echo(
        f"{dataset}: {result.with_features}/{result.n_videos} videos, {result.total_frames} "
        f"frames x {result.dim} (shards: {result.written_units} written, "
        f"{result.resumed_units} resumed)"
    )
    if result.missing:
        shown = ", ".join(result.missing[:SHOW_MISSING])
        more = (
            f" and {len(result.missing) - SHOW_MISSING} more"
            if len(result.missing) > SHOW_MISSING
            else ""
        )
        click.echo(f"  {len(result.missing)} videos without features: {shown}{more}")
    if result.steps.from_files:
        click.echo(
            f"  steps taken from {result.steps.from_files} files; "
            f"{len(result.steps.disagreements)} disagree with the csvs (listed in the manifest)"
        )


features.add_command(encode)
