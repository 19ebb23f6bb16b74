"""``clad-data simulate-fmb``: write FMB-format robot episodes (FMB cannot be downloaded here)."""

from __future__ import annotations

from pathlib import Path

import click

from schemas.cli import settings


@click.command("simulate-fmb")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Directory to create.")
@click.option("--episodes", default=12, show_default=True, help="Episodes, over 3 episode types.")
@click.option("--seed", default=0, show_default=True, help="Same seed, byte-identical files.")
@click.option("--image-size", default=64, show_default=True, help="H = W of every camera.")
@click.option(
    "--camera",
    "cameras",
    multiple=True,
    help="Camera streams to write (repeatable); default all: side_1 side_2 wrist_1 wrist_2.",
)
@click.option("--no-depth", is_flag=True, help="Leave out the obs/<camera>_depth streams.")
@click.option(
    "--run-steps",
    nargs=2,
    type=int,
    default=(3, 7),
    show_default=True,
    help="Timesteps per primitive run, MIN MAX (10 Hz).",
)
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists and is not empty.")
def simulate_fmb(
    out: Path,
    episodes: int,
    seed: int,
    image_size: int,
    cameras: tuple[str, ...],
    no_depth: bool,
    run_steps: tuple[int, int],
    overwrite: bool,
) -> None:
    """Write FMB-format episodes: one .npy dict per episode, as the raw release has them.

    Each OUT/<episode type>/episode_NNNN.npy holds camera streams obs/<camera> uint8
    [T, H, W, 3], depth, proprioception, a 'primitive' string per timestep (10 Hz) and
    object_info; OUT/generation.json records the settings. Read by 'ingest fmb' and
    'features encode'. Frames are drawn scenes, not photographs.

    \b
    Example:
      clad-data simulate-fmb --out fmb_raw --episodes 30
      clad-data ingest fmb --raw fmb_raw --store features.zarr
      clad-data features encode --dataset fmb --from fmb_raw --camera side_1
    """
    from pipeline.simulate.fmb import CAMERAS, FmbGenerateConfig, generate_fmb

    config = settings(
        FmbGenerateConfig,
        out=out,
        seed=seed,
        episodes=episodes,
        image_size=image_size,
        cameras=cameras or CAMERAS,
        depth=not no_depth,
        run_steps=run_steps,
        overwrite=overwrite,
    )
    result = generate_fmb(config)
    click.echo(
        f"wrote {len(result.episodes)} episodes ({result.timesteps} timesteps at 10 Hz) to {out}"
    )
