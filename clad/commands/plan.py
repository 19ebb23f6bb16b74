"""``clad-plan``: a plan from a start and a goal observation and their descriptions."""

from __future__ import annotations

import json

import click

from clad.config import DEVICES
from schemas.cli import CONTEXT_SETTINGS, GuardedCommand, settings


@click.command(
    cls=GuardedCommand,
    context_settings=CONTEXT_SETTINGS,
    short_help="Plan the actions from a start to a goal observation.",
)
@click.version_option(package_name="clad")
@click.option(
    "--run",
    "run_path",
    required=True,
    type=click.Path(exists=True),
    help="A clad-train run directory (its best.pt, else last.pt) or a checkpoint file.",
)
@click.option(
    "--start",
    multiple=True,
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="Start observation: a .npy of [O] or [M, D], M images, or one video clip.",
)
@click.option(
    "--goal",
    multiple=True,
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="Goal observation, as --start (a clip gives its last M seconds).",
)
@click.option("--start-text", required=True, help="Description of the start state (N_s).")
@click.option("--goal-text", required=True, help="Description of the goal state (N_g).")
@click.option("--sampler", default="ddim:10", show_default=True, help="ddim:STEPS or ddpm.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the noise.")
@click.option("--store", "store_url", default=None, help="Store [default: the run's].")
@click.option(
    "--encoder",
    default=None,
    help="Visual encoder for images/videos [default: the store's features encoder].",
)
@click.option(
    "--encoder-weights",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Weights file for an encoder without packaged weights (s3d).",
)
@click.option("--device", type=click.Choice(DEVICES), default="auto")
@click.option("--json", "as_json", is_flag=True, help="Print the plan as one JSON object.")
def plan(
    run_path: str,
    start: tuple[str, ...],
    goal: tuple[str, ...],
    start_text: str,
    goal_text: str,
    sampler: str,
    seed: int,
    store_url: str | None,
    encoder: str | None,
    encoder_weights: str | None,
    device: str,
    as_json: bool,
) -> None:
    """Plan the T actions that lead from a start observation to a goal observation.

    Observations are feature vectors (.npy) like those in the store, or pixels (M images, one
    image held for M frames, or a video clip) through a visual encoder: the one the store's
    features stage used, at its input size, unless --encoder names another. Descriptions are
    embedded as the store embedded its action texts; a store with imported embeddings accepts
    only its own action descriptions (the simulated store's: "stir mixture", "add cheese", ...).

    \b
    Example:
      clad-plan --run runs/crosstask_kepp_T3_small --start s.npy --goal g.npy \\
        --start-text "stir mixture" --goal-text "add cheese"
      clad-plan --run runs/crosstask_kepp_T3_small --start s.npy --goal g.npy \\
        --start-text "stir mixture" --goal-text "add cheese" --json
      clad-plan --run runs/fmb_fmb_T3_small --start first.png --goal last.png \\
        --start-text "grasp the round peg" --goal-text "insert the round peg"
    """
    from clad.config import SamplerSpec
    from clad.inference import TrainedPlanner

    settings(SamplerSpec.parse, sampler)  # a bad --sampler is refused before anything loads
    planner = TrainedPlanner.from_checkpoint(
        run_path,
        device=device,
        store=store_url,
        visual_encoder=encoder,
        encoder_weights=encoder_weights,
    )
    start_obs = start[0] if len(start) == 1 else list(start)
    goal_obs = goal[0] if len(goal) == 1 else list(goal)
    result = planner.plan(start_obs, goal_obs, start_text, goal_text, sampler, seed)
    if as_json:
        click.echo(json.dumps(result.to_json()))
        return
    click.echo(f"task: {result.task_name or '-'} ({result.sampler}, seed {result.seed})")
    for step, (action, text) in enumerate(zip(result.actions, result.descriptions, strict=True)):
        click.echo(f"{step + 1}. {text} [{action}]")


if __name__ == "__main__":
    plan()
