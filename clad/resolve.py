"""clad-train's config in layers, with the source of every value, and its ``--dry-run``.

Each layer goes over the last: the preset (for the method), the recipe (``clad.recipes``), the
``--config`` file, the command's options (``--store``, ``--T``, ``--seed``, ...), then each
``--set``. A value's source is the last layer that names it, so ``--dry-run`` can say where every
key of ``config.json`` came from. The dry run also builds the planner on PyTorch's meta device
(no memory, no init) to count each module's parameters, and states the engine details in which
the run follows the peers' code or not (:func:`engine_lines`).
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clad.config import ConfigError, RunConfig, merge, parse_override, preset, to_dict
from clad.recipes import NONE, Recipe, load_recipe, pick_recipe


@dataclass(frozen=True)
class Resolved:
    config: RunConfig
    sources: dict[str, str]  # dotted key of config.json -> "preset NAME", "recipe NAME", ...
    recipe: Recipe | None


def flatten(data: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every leaf of nested tables: ``("train.diffusion.lr", 5e-4)``."""
    for key, value in data.items():
        if isinstance(value, Mapping):
            yield from flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def resolve(
    method: str | None,
    preset_name: str | None,
    recipe: str | None = None,
    config_file: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
) -> Resolved:
    """The run's config, layer by layer. ``recipe``: a name or file, ``none``, or None for the
    method's recipe for the dataset (full-size presets only: ``clad.recipes.pick_recipe``).

    ``--method``, a named recipe's method and ``--preset`` imply one another as in
    ``clad.planners.run_config``; a recipe for another method than ``--method`` is refused.
    """
    from clad.planners import planner_class

    data = dict((base or {}).get("data", {}))
    named = load_recipe(recipe) if recipe not in (None, NONE) else None
    if named is not None and method is not None and named.method != method:
        raise ConfigError(f"recipe {named.name}: is {named.method}'s, not --method {method}'s")
    method = method or (named.method if named else None)
    if preset_name is None:
        preset_name = planner_class(method).default_preset if method else "paper"
    config = preset(preset_name, method)
    sources = {key: f"preset {preset_name}" for key, _ in flatten(to_dict(config))}
    chosen = named or pick_recipe(recipe, config.method, preset_name, data.get("dataset", ""))
    for source, layer in _layers(chosen, data.get("horizon", 3), config_file, overrides, base):
        config = merge(config, layer, "" if source in ("option", "--set") else f"{source}: ")
        sources.update((key, source) for key, _ in flatten(layer))
    if chosen is not None and chosen.method != config.method:
        raise ConfigError(f"recipe {chosen.name}: is {chosen.method}'s, not {config.method}'s")
    planner_class(config.method)
    return Resolved(config, sources, chosen)


def _layers(
    recipe: Recipe | None,
    horizon: int,
    config_file: str | Path | None,
    overrides: Iterable[str],
    base: Mapping[str, Any] | None,
) -> Iterator[tuple[str, Mapping[str, Any]]]:
    if recipe is not None:
        yield f"recipe {recipe.name}", {**recipe.for_horizon(horizon), "recipe": recipe.name}
    if config_file is not None:
        path = Path(config_file)
        try:
            yield f"file {path}", tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    if base:
        yield "option", base
    for text in overrides:
        keys, value = parse_override(text)
        layer: Any = value
        for key in reversed(keys):
            layer = {key: layer}
        yield "--set", layer


def engine_lines(config: RunConfig) -> list[str]:
    """The engine details that can move numbers, each saying whether the peers' code agrees
    (PEERS.md section 1: PDPP, ActionDiffusion and KEPP share one engine)."""
    from clad.diffusion.schedule import NoiseSchedule

    diffusion, train = config.model.diffusion, config.train
    steps = NoiseSchedule(diffusion.n_steps).timesteps(
        "ddim", diffusion.sample_steps, diffusion.ddim_spacing
    )
    shown = ", ".join(map(str, steps[:3])) + f", ..., {steps[-1]}"

    def line(what: str, ours: str, same: bool) -> str:
        return f"{what}: {ours} ({'as' if same else 'unlike'} the peers' code)"

    clip = f"max-norm {train.grad_clip:g}" if train.grad_clip > 0 else "off"
    start = config.train.diffusion.warmup_start
    return [
        line(f"DDIM timesteps, {diffusion.ddim_spacing}", shown, diffusion.ddim_spacing == "uniform"),
        line("final block's conv zero-initialised", _yes(config.model.unet.zero_final), config.model.unet.zero_final),
        line("gradient clipping", clip, train.grad_clip == 0),
        line("bf16 autocast on CUDA", _yes(train.amp), not train.amp),
        line("diffusion warm-up starts at", f"{start:g} x lr", start == 0),
        f"VAE latent when planning (CLAD): {config.model.vae.test_latent} "
        f"({'the paper Eq. 6' if config.model.vae.test_latent == 'sample' else 'not the paper Eq. 6: a draw'})",
        f"checkpoint selection: {train.select}",
    ]  # fmt: skip


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def text_warnings(config: RunConfig, text_encoder: str | None, text_dim: int) -> list[str]:
    """The ``paper`` preset is the paper's model on S3D text embeddings (512-d); say so when the
    store's windows carry another text."""
    if config.preset != "paper" or (text_dim == 512 and "s3d" in (text_encoder or "").lower()):
        return []
    return [
        f"the paper preset expects S3D text embeddings (512-d); the windows carry "
        f"{text_encoder or 'no text'} ({text_dim}-d)"
    ]


def dry_run(resolved: Resolved) -> dict[str, Any]:
    """Everything ``clad-train --dry-run`` prints: the config with its sources, the recipe, the
    store's sizes, the parameters of each module, the engine details and warnings."""
    import dataclasses

    import torch

    from clad.data.splits import data_dims, open_windows
    from clad.planners import planner_class

    config = resolved.config
    ws = open_windows(config.data)
    cls, built_on = planner_class(config.method), "meta"
    dims = cls.store_dims(config, data_dims(ws), ws)  # SCHEMA: its descriptions' Dd too
    try:  # the meta device allocates nothing: the paper's 165 M parameters cost no memory
        with torch.device("meta"):
            planner = cls(config, dims)
    except (RuntimeError, NotImplementedError):  # a constructor that reads tensor values
        planner, built_on = cls(config, dims), "cpu"
    warnings = text_warnings(config, ws.meta.text_encoder, dims.text_dim)
    warnings += [f"the store is stale (training needs --allow-stale): {line}" for line in ws.stale]
    return {
        "config": to_dict(config),
        "sources": resolved.sources,
        "recipe": resolved.recipe.to_json() if resolved.recipe else None,
        "dims": dataclasses.asdict(dims),
        "parameters": module_parameters(planner),
        "built_on": built_on,
        "engine": engine_lines(config),
        "warnings": warnings,
    }


def module_parameters(planner: Any) -> dict[str, int]:
    """Parameters of the planner ("") and of its modules two levels down that have any."""
    counts = {"": sum(p.numel() for p in planner.parameters())}
    for name, module in planner.named_modules():
        if name and name.count(".") <= 1:
            n = sum(p.numel() for p in module.parameters())
            if n:
                counts[name] = n
    return counts


def render_dry_run(info: Mapping[str, Any]) -> str:
    """The dry run as text: ``key = value  [source]`` lines, then parameters and engine."""
    from clad.planners.base import format_count

    sources = info["sources"]
    recipe = info["recipe"]["name"] if info["recipe"] else "none"
    lines = [f"config (recipe: {recipe}), each value with its source:"]
    width = max(len(key) for key in sources)
    for key, value in flatten(info["config"]):
        lines.append(f"  {key:<{width}} = {value!r:<24} [{sources.get(key, '?')}]")
    lines.append(f"parameters (built on the {info['built_on']} device):")
    for name, n in info["parameters"].items():
        lines.append(f"  {name or 'planner':<{width}}   {format_count(n)} ({n:,})")
    lines += ["engine:", *(f"  {line}" for line in info["engine"])]
    if info["recipe"]:
        lines += ["recipe notes:", *(f"  {n}" for n in info["recipe"]["notes"])]
    lines += [f"warning: {w}" for w in info["warnings"]]
    return "\n".join(lines)
