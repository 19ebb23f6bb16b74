"""``clad-train --dry-run``: the resolved config with its sources, the parameters of each module
(the planner built on PyTorch's meta device: no memory, no init), and the engine details in which
the run follows the peers' code or not (:func:`engine_lines`, docs/planners/pdpp.md)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from clad.config.build import Resolved, flatten
from clad.config.fields import to_dict
from clad.config.run import RunConfig


def engine_lines(config: RunConfig) -> list[str]:
    """The engine details that can move numbers, each saying whether the peers' code agrees
    (docs/planners/pdpp.md: PDPP, ActionDiffusion and KEPP share one engine); a planner without
    a diffusion model (SCHEMA) has only its loop's."""
    from clad.diffusion.schedule import NoiseSchedule

    train = config.train
    clip = f"max-norm {train.grad_clip:g}" if train.grad_clip > 0 else "off"
    diffusion = getattr(config.model, "diffusion", None)
    if diffusion is None:
        return [
            f"gradient clipping: {clip}",
            f"bf16 autocast on CUDA: {_yes(train.amp)}",
            f"checkpoint selection: {train.select}",
        ]
    steps = NoiseSchedule(diffusion.n_steps).timesteps(
        "ddim", diffusion.sample_steps, diffusion.ddim_spacing
    )
    shown = ", ".join(map(str, steps[:3])) + f", ..., {steps[-1]}"

    def line(what: str, ours: str, same: bool) -> str:
        return f"{what}: {ours} ({'as' if same else 'unlike'} the peers' code)"

    start = config.train.diffusion.warmup_start
    unet = getattr(config.model, "unet", None)
    zero_final = bool(unet and unet.zero_final)
    vae = getattr(config.model, "vae", None)
    return [
        line(f"DDIM timesteps, {diffusion.ddim_spacing}", shown, diffusion.ddim_spacing == "uniform"),
        *([line("final block's conv zero-initialised", _yes(zero_final), zero_final)] if unet else []),
        line("gradient clipping", clip, train.grad_clip == 0),
        line("bf16 autocast on CUDA", _yes(train.amp), not train.amp),
        line("diffusion warm-up starts at", f"{start:g} x lr", start == 0),
        *([f"VAE latent when planning (CLAD): {vae.test_latent} "
           f"({'the paper Eq. 6' if vae.test_latent == 'sample' else 'not the paper Eq. 6: a draw'})"]
          if vae else []),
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
        "replaced": {k: {"value": v, "source": src} for k, (v, src) in resolved.replaced.items()},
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
    replaced = info.get("replaced", {})
    for key, value in flatten(info["config"]):
        lines.append(f"  {key:<{width}} = {value!r:<24} [{sources.get(key, '?')}]")
        if key in replaced:  # the protocol's value beside what the recipe or options said
            was = replaced[key]
            lines.append(
                f"  {'':<{width}}   {'(was ' + repr(was['value']) + ')':<24} [{was['source']}]"
            )
    lines.append(f"parameters (built on the {info['built_on']} device):")
    for name, n in info["parameters"].items():
        lines.append(f"  {name or 'planner':<{width}}   {format_count(n)} ({n:,})")
    lines += ["engine:", *(f"  {line}" for line in info["engine"])]
    if info["recipe"]:
        lines += ["recipe notes:", *(f"  {n}" for n in info["recipe"]["notes"])]
    lines += [f"warning: {w}" for w in info["warnings"]]
    return "\n".join(lines)
