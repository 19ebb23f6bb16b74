"""``clad-train``: train a planner (CLAD, PDPP, ...: ``--method``) on a store's windows."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from clad.config import DEVICES, LOGGERS, PRESET_NAMES, SELECTS
from clad.planners import IMPORT_PATH, PLANNERS, methods
from clad.protocols import protocol_names
from schemas.cli import CONTEXT_SETTINGS, GuardedCommand, HorizonType
from schemas.layout import DEFAULT_STORE, HORIZONS, SETTINGS

if TYPE_CHECKING:
    from clad.config import Resolved


class MethodChoice(click.Choice):
    """``--method``: a planner's name (built in, registered, or an installed package's
    ``clad.planners`` entry point), or ``package.module:Class``; listing them imports no torch."""

    def __init__(self) -> None:
        super().__init__(())

    @property  # read when used: a planner registered after this module loaded is a choice too
    def choices(self) -> tuple[str, ...]:
        return tuple(methods())

    @choices.setter
    def choices(self, _: Any) -> None:  # click.Choice.__init__ sets it
        pass

    def get_metavar(self, param: click.Parameter, *args: Any, **kwargs: Any) -> str:
        return "[" + "|".join((*self.choices, "package.module:Class")) + "]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, str) and IMPORT_PATH.fullmatch(value):
            return value
        return super().convert(value, param, ctx)


@click.command(
    cls=GuardedCommand,
    context_settings=CONTEXT_SETTINGS,
    short_help="Train a planner (CLAD, PDPP, ...: --method) on a store's windows.",
)
@click.version_option(package_name="clad")
@click.option(
    "--store",
    "store_url",
    default=DEFAULT_STORE,
    show_default=True,
    help="Store directory or fsspec URL.",
)
@click.option("--dataset", default=None, help="Dataset inside the store (required without --run).")
@click.option("--setting", type=click.Choice(SETTINGS), default="kepp", show_default=True)
@click.option(
    "--T",
    "horizon",
    type=HorizonType(single=True),
    default=3,
    show_default=True,
    help=f"Plan horizon T ({HORIZONS.start}..{HORIZONS.stop - 1}).",
)
@click.option(
    "--method",
    type=MethodChoice(),
    default=None,
    help="The planner: a name, or package.module:Class of a planner outside clad "
    "(docs/adding-a-planner.md) [default: clad; the method of --recipe NAME or of a --preset "
    "that names a method].",
)
@click.option(
    "--preset",
    type=click.Choice((*PRESET_NAMES, *PLANNERS)),
    default=None,
    help="Sizes: paper (the paper's; the method's recipe for the dataset gives its own), small "
    "(minutes on a CPU), tiny (tests). A method's name (pdpp, kepp, ...) is --method NAME at the "
    "paper sizes [default: paper].",
)
@click.option(
    "--recipe",
    default=None,
    metavar="NAME|FILE|none",
    help="The method's training recipe for a dataset (clad/recipes: pdpp-coin, clad-niv, ...) "
    "or a recipe file; none: the preset alone [default: METHOD-DATASET for the full-size "
    "presets when it exists, else METHOD-default; none for tiny and small].",
)
@click.option(
    "--protocol",
    type=click.Choice(protocol_names()),
    default=None,
    help="A published protocol over the options (clad/protocols): its curation (the store's "
    "DATASET or DATASET-schema), window setting and checkpoint selection, each with its source; "
    "--dry-run shows them beside the recipe's values.",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(exists=True, dir_okay=False),
    help="TOML file of config tables over the preset and recipe, or a run's saved config.json.",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override one field, e.g. --set train.diffusion.steps=500 (repeatable).",
)
@click.option(
    "--out",
    "out_dir",
    default=None,
    help="Run directory [default: runs/<dataset>_<setting>_T<T>_<preset>, "
    "_<preset>-<method> for a method other than clad].",
)
@click.option(
    "--device",
    type=click.Choice(DEVICES),
    default=None,
    help="Where to train [default: the config's, auto].",
)
@click.option(
    "--compile/--no-compile",
    "compile_",
    default=None,
    help="torch.compile the networks (compiling takes minutes, even for tiny on a CPU; "
    "worth it for long GPU runs).",
)
@click.option("--seed", type=int, default=None, help="Seed of weights, batches and noise.")
@click.option(
    "--select",
    type=click.Choice(SELECTS),
    default=None,
    help="Checkpoint selection: val (a carved validation split), test-peer (the peers' "
    "protocol: the best test SR every train.eval_every steps; reads the test split), last "
    "[default: the config's, val].",
)
@click.option(
    "--logger",
    "loggers",
    type=click.Choice(LOGGERS),
    multiple=True,
    help="Where the metrics go, repeatable: jsonl (RUN_DIR/metrics.jsonl), csv "
    "(RUN_DIR/metrics.csv), tensorboard, wandb (offline in RUN_DIR), mlflow (a file store in "
    "RUN_DIR); the last three: pip install 'clad[track]' [default: jsonl].",
)
@click.option(
    "--dry-run",
    is_flag=True,
    help="Resolve the config, build the planner, print every value with its source "
    "(preset / recipe / file / option / --set) and each module's parameters; train nothing.",
)
@click.option("--json", "as_json", is_flag=True, help="With --dry-run: print it as JSON.")
@click.option(
    "--resume/--no-resume",
    default=True,
    show_default=True,
    help="Continue from RUN_DIR/checkpoints/last.pt when it exists.",
)
@click.option(
    "--force-resume",
    is_flag=True,
    help="Resume although training fields (seed, lr, ...) differ from the saved run's; "
    "the differences are recorded in run.json.",
)
@click.option(
    "--run",
    "run_dir",
    type=click.Path(exists=True, file_okay=False),
    default=None,
    help="Continue or extend RUN_DIR with its saved config.json: only the options given here "
    "and each --set change it (e.g. --set train.diffusion.steps=30000).",
)
@click.option(
    "--wait",
    type=click.FloatRange(min=0),
    default=0.0,
    show_default=True,
    metavar="SECONDS",
    help="Wait this long for another process writing the run directory (it has one writer "
    "at a time), then refuse naming it.",
)
@click.option(
    "--allow-stale",
    is_flag=True,
    help="Train on windows whose upstream stages changed since (clad-data validate: stale); "
    "recorded as data.allow_stale and in run.json.",
)
@click.option(
    "--threads",
    type=click.IntRange(0),
    default=0,
    help="Torch threads [default: the cores this process may use: affinity and cgroup quota]; "
    "recorded as train.threads.",
)
def train(
    store_url: str,
    dataset: str,
    setting: str,
    horizon: int,
    method: str | None,
    preset: str | None,
    recipe: str | None,
    protocol: str | None,
    config_file: str | None,
    overrides: tuple[str, ...],
    out_dir: str | None,
    device: str | None,
    compile_: bool | None,
    seed: int | None,
    select: str | None,
    loggers: tuple[str, ...],
    dry_run: bool,
    as_json: bool,
    resume: bool,
    force_resume: bool,
    run_dir: str | None,
    wait: float,
    allow_stale: bool,
    threads: int,
) -> None:
    """Train a planner's stages on a store's windows: CLAD's VAE, task classifier and
    diffusion model; PDPP's classifier and diffusion model (--method pdpp, a baseline).

    Sizes (tasks, actions, feature dims) come from the store. A validation split, carved from
    the train videos (10 %, seeded; --set data.val_source=store takes the store's val split),
    picks best.pt; the test split is never read (unless --select test-peer, the peers'
    protocol). Ablations: --set model.vae.inputs=visual (CLAD on visual observations only) or
    =language (the VAE on language only); --method pdpp (or --preset pdpp) is the PDPP
    baseline. The full-size presets take the method's recipe for the dataset
    (clad/recipes/METHOD-DATASET.toml: the peers' schedules); --dry-run shows what resolved.
    Multi-GPU: launch with torchrun (only rank 0 writes and prints). Writes RUN_DIR/{config.json, metrics.jsonl, run.json, checkpoints/{last,best}.pt}
    (--logger: metrics.csv, TensorBoard, W&B or MLflow instead of or beside metrics.jsonl).
    Run again on RUN_DIR, it resumes (more steps extend it; other changes need --force-resume);
    a store that clad-data validate reports stale is refused unless --allow-stale. One run
    writes a RUN_DIR at a time: a second waits --wait SECONDS, then refuses naming the first.

    \b
    Example:
      clad-train --store features.zarr --dataset crosstask --setting kepp --T 3 --preset paper
      clad-train --dataset crosstask --preset small --set train.diffusion.steps=500 --device cpu
      clad-train --dataset crosstask --preset small --method pdpp  # the PDPP baseline
      clad-train --dataset crosstask --preset small --method actiondiffusion  # ActionDiffusion
      clad-train --dataset crosstask --method pdpp --dry-run  # the pdpp-crosstask recipe, resolved
      clad-train --dataset crosstask --method schema --protocol schema --dry-run  # as SCHEMA ran
      clad-train --dataset crosstask --preset small --set model.vae.inputs=visual --out runs/visual
      clad-train --dataset crosstask --preset small --set model.vae.inputs=language --out runs/lang
      clad-train --run runs/visual --set train.diffusion.steps=8  # extend a run
      clad-train --dataset crosstask --preset small --logger jsonl --logger csv --out runs/csv
      torchrun --nproc_per_node 4 -m clad.commands.train --dataset crosstask --T 4
    """
    from dataclasses import replace

    from clad.training import threads as thread_policy

    thread_policy.quiet_waits()  # before torch loads its OpenMP runtime
    from clad.config import resolve

    data = {"store": store_url, "dataset": dataset, "setting": setting, "horizon": horizon}
    if allow_stale:
        data["allow_stale"] = True
    train_options: dict[str, Any] = {"device": device, "compile": compile_, "seed": seed}
    train_options["select"] = select
    if loggers:
        train_options["loggers"] = list(loggers)
    base: dict = {"data": data, "train": {k: v for k, v in train_options.items() if v is not None}}
    if out_dir:
        base["out_dir"] = out_dir
    if threads:
        base["train"]["threads"] = threads
    if run_dir is not None:  # the saved config, with only what this command line names over it
        base = _given(click.get_current_context(), base) | {"out_dir": out_dir or run_dir}
        config_file, recipe = str(Path(run_dir) / "config.json"), "none"
    elif dataset is None:
        raise click.UsageError("Missing option '--dataset' (or --run RUN_DIR).")
    resolved = resolve(method, preset, recipe, config_file, overrides, base, protocol)
    config = resolved.config
    if dry_run:
        _print_dry_run(resolved, as_json)
        return
    if not config.out_dir:
        name = f"runs/{dataset}_{setting}_T{horizon}_{run_name(config.method, config.preset)}"
        config = replace(config, out_dir=name)
    from clad.training.loop import train as run_training

    ranks = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))  # torchrun: the ranks share the cores
    thread_policy.configure(config.train.threads, ranks)  # the first report line names it
    result = run_training(
        config, resume=resume, force_resume=force_resume, report=click.echo, wait=wait
    )
    if result.is_main:  # under torchrun only rank 0 reports
        click.echo(f"run directory: {result.run_dir} (selected: {result.selected})")


# options -> the config field they set, for --run (which keeps every field the user did not give)
_FIELDS = {"store_url": ("data", "store"), "dataset": ("data", "dataset"),
           "setting": ("data", "setting"), "horizon": ("data", "horizon")}  # fmt: skip


def _given(ctx: click.Context, base: dict) -> dict:
    """``base`` without the data fields whose options were left at their defaults."""
    data = {
        key: value
        for name, (_, key) in _FIELDS.items()
        if ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE
        and (value := base["data"].get(key)) is not None
    }
    data |= {k: v for k, v in base["data"].items() if k == "allow_stale"}
    return {**base, "data": data}


def _print_dry_run(resolved: Resolved, as_json: bool) -> None:
    import json

    from clad.config.dry_run import dry_run, render_dry_run

    info = dry_run(resolved)
    click.echo(json.dumps(info, indent=2) if as_json else render_dry_run(info))


def run_name(method: str, preset: str) -> str:
    """The default run directory's last part: the preset, and the method when it is not CLAD
    (``tiny-pdpp``; ``tiny-pkg-planner-Toy`` for ``pkg.planner:Toy``), so the runs of two
    methods do not share a directory."""
    if method == "clad":
        return preset
    return f"{preset}-{re.sub(r'[^A-Za-z0-9_]+', '-', method).strip('-')}"  # pkg.mod:Cls: a name


if __name__ == "__main__":
    train()
