"""``clad-data features encode``: compute visual features from videos, images or FMB episodes."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.commands.common import store_option, wait_option
from pipeline.distributed import SCHEDULERS, Scheduler
from schemas.cli import settings

ENCODER_NAMES = ("efficientnet-lite0", "s3d")  # pipeline.encoders.visual.base.ENCODERS (lazy here)


@click.command("encode")
@click.option("--dataset", required=True, help="Dataset in the store (ingested first).")
@click.option(
    "--from",
    "source",
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Directory of <feature_stem>.mp4 (etc.) videos, <feature_stem>/ image folders, "
    "or FMB episodes (the raw directory given to ingest).",
)
@store_option
@wait_option
@click.option(
    "--encoder",
    type=click.Choice(ENCODER_NAMES),
    default="efficientnet-lite0",
    show_default=True,
    help="efficientnet-lite0: images, 1280-d, packaged ImageNet weights; s3d: videos, 512-d.",
)
@click.option(
    "--weights",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Weights file (s3d: s3d_howto100m.pth, required; efficientnet: the packaged one).",
)
@click.option("--camera", default="side_1", show_default=True, help="FMB camera stream.")
@click.option("--image-size", type=int, default=None, help="Input side (default: native 224).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1, ...")
@click.option(
    "--batch-size", type=int, default=64, show_default=True, help="Frames or clips per pass."
)
@click.option(
    "--videos-per-task", type=int, default=4, show_default=True, help="Videos per scheduler task."
)
@click.option(
    "--work-dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Where per-video features wait before the import (default: in the store).",
)
@click.option("--scheduler", type=click.Choice(SCHEDULERS), default="threads", show_default=True)
@click.option("--address", default=None, help="tcp://host:port of a dask scheduler (distributed).")
@click.option("--workers", type=int, default=None, help="Local workers (default: one per core).")
@click.option(
    "--allow-missing", is_flag=True, help="Encode although some videos have no media (counted)."
)
def encode(
    dataset: str,
    source: Path,
    store_url: str,
    wait: float,
    encoder: str,
    weights: Path | None,
    camera: str,
    image_size: int | None,
    device: str,
    batch_size: int,
    videos_per_task: int,
    work_dir: Path | None,
    scheduler: Scheduler,  # one of SCHEDULERS (click.Choice)
    address: str | None,
    workers: int | None,
    allow_missing: bool,
) -> None:
    """Compute per-video visual features and store them as 'features import' does.

    FMB episodes give one feature per timestep of obs/<camera>; image folders one per image;
    video files (decoded with PyAV) one per second: a 16-frame clip for s3d, the frame
    mid-second for an image encoder. Batched, on the GPU when there is one. Re-running an
    unchanged encode does nothing; an interrupted one re-encodes only the missing videos.

    \b
    Example:
      clad-data features encode --dataset fmb --from fmb_raw --camera side_1
      clad-data features encode --dataset crosstask --from videos --encoder s3d \\
          --weights s3d_howto100m.pth --scheduler distributed --workers 2
    """
    from pipeline.distributed import SchedulerConfig
    from pipeline.encoders.visual.base import EncoderOptions
    from pipeline.stages.features_encode import EncodeConfig, encode_features
    from pipeline.store import Store

    config = settings(
        EncodeConfig,
        dataset,
        source,
        encoder=encoder,
        options=settings(EncoderOptions, weights=weights, device=device, image_size=image_size),
        camera=camera,
        batch_size=batch_size,
        videos_per_task=videos_per_task,
        work_dir=work_dir,
        scheduler=settings(SchedulerConfig, scheduler, address=address, workers=workers),
        allow_missing=allow_missing,
    )
    result = encode_features(Store(store_url, wait=wait), config)
    if result.skipped:
        click.echo(f"{dataset}: {encoder} features are up to date (nothing written)")
        return
    click.echo(
        f"{dataset}: {encoder} features for {result.with_features}/{result.n_videos} videos, "
        f"{result.total_frames} frames x {result.dim} ({result.encoded} encoded now)"
    )
    if result.missing:
        click.echo(f"  {len(result.missing)} videos without media, e.g. {result.missing[0]}")
