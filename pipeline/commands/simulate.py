"""``clad-data simulate``: write the simulated CrossTask-like release (the demo's dataset)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from pipeline.simulate.crosstask import SimulateConfig
from pipeline.simulate.crosstask import simulate as run_simulate
from schemas.cli import settings

if TYPE_CHECKING:
    from click.decorators import FC

_DEFAULTS = {f.name: f.default for f in fields(SimulateConfig) if f.name != "out"}


def _option(name: str, help_text: str, **kwargs: Any) -> Callable[[FC], FC]:
    """An option named after a ``SimulateConfig`` field, defaulting to that field's default."""
    default = _DEFAULTS[name]
    if isinstance(default, tuple):
        kwargs.setdefault("nargs", 2)
        kwargs.setdefault("type", type(default[0]))
    return click.option(
        "--" + name.replace("_", "-"), name, default=default, show_default=True, help=help_text,
        **kwargs,
    )  # fmt: skip


@click.command()
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Directory to create.")
@_option("seed", "The one seed of everything: same seed, byte-identical files.")
@_option("tasks", "Number of tasks C.")
@_option("videos_per_task", "Videos simulated per task.")
@_option("steps_per_task", "Grammar length range MIN MAX (steps per task).")
@_option("steps_per_video", "Annotated segments per video, MIN MAX.")
@_option("shared_steps", "Step names used by two tasks (merged into one action).")
@_option("p_optional", "Chance that a grammar step is optional.")
@_option("p_skip", "Chance that a video leaves an optional step out.")
@_option("p_swap", "Chance that two adjacent steps trade places.")
@_option("p_repeat", "Chance that a step is done again right after itself.")
@_option("step_seconds", "Range MIN MAX of a task-step's typical duration (seconds).")
@_option("gap_seconds", "Mean pause between steps (seconds).")
@_option("dim", "Feature and text embedding dimension.")
@_option("step_weight", "Weight of the appearance of the step in progress.")
@_option("state_weight", "Weight of the cumulative state of completed actions.")
@_option("scene_weight", "Weight of the task's scene.")
@_option("video_weight", "Weight of the per-video nuisance.")
@_option("frame_noise", "Per-second feature noise (the main difficulty knob).")
@_option("text_noise", "Noise of a text embedding around its step's appearance.")
@_option("val_fraction", "Share of each task's videos listed in videos_val.csv.")
@_option("test_fraction", "Share of each task's videos marked test in split.txt.")
@_option("overwrite", "Replace OUT if it exists and is not empty.", is_flag=True)
def simulate(out: Path, **options: Any) -> None:
    """Write a simulated CrossTask-like release: annotations, S3D-format features, text.

    OUT gets crosstask_release/ (tasks_primary.txt, videos.csv, videos_val.csv,
    annotations/), processed_data/<task>_<vid>.npy, act_lang_emb.npz, split.txt and simulation.json
    (config, grammars, statistics), read unchanged by 'ingest crosstask', 'features import'
    and 'text --encoder import'. Numbers on this data are not comparable with the paper's.

    \b
    Example:
      clad-data simulate --out sim --tasks 6 --videos-per-task 40 --seed 0
      clad-data ingest crosstask --raw sim/crosstask_release --split sim/split.txt
      clad-data features import --dataset crosstask --from sim/processed_data
      clad-data text --dataset crosstask --encoder import --name sim \\
          --embeddings sim/act_lang_emb.npz
      clad-data windows --dataset crosstask --setting kepp --T 3-4 --text-encoder sim
    """
    options = {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in options.items()}
    config = settings(SimulateConfig, out=out, **options)
    result = run_simulate(config)
    low, high, mean = result.steps_per_video
    click.echo(
        f"wrote {result.out}: {result.n_tasks} tasks, {result.n_actions} actions "
        f"({result.n_task_steps} task-steps), {result.n_videos} videos "
        f"({result.n_val_videos} in videos_val.csv), steps per video {low}-{high} "
        f"(mean {mean:.1f}), {result.n_frames} feature seconds"
    )
