"""Presets: sizes only (``tiny``, ``small``, ``paper``), as tables over a planner's defaults.

A preset names the sizes of every planner's sections; each planner takes the ones it has (CLAD
no ``schema``, SCHEMA no ``unet``). A method's schedule is never here: it lives in its recipes
(``clad.recipes``). ``paper`` is every planner's defaults, the paper's sizes.
"""

from __future__ import annotations

from typing import Any

from clad.config.fields import ConfigError

_SMALL_STAGE = {"steps": 600, "lr": 1e-3, "warmup_steps": 50}
_TINY_STAGE = {"steps": 4, "lr": 1e-3, "warmup_steps": 2}

# Trains on a CPU in minutes on the simulated default. Two U-Net levels instead of three: about
# 2.4x faster a step at T = 3, SR as good. The KL weight is 0.1: in a few hundred VAE steps a
# weight of 1 keeps the posterior near the prior, so the reparameterised z_s, z_g of training
# name the state about half the time and the diffusion model learns to ignore z_c.
SMALL: dict[str, Any] = {
    "model": {
        "constraint_hidden": 256,
        "unet": {"dim": 64, "dim_mults": [1, 2]},
        "vae": {"hidden": 256, "latent": 32, "kl_weight": 0.1},
        "classifier": {"hidden": 128, "wide": 256},
        "attention_unet": {"dim": 64, "dim_mults": [1, 2]},
    },
    "train": {
        "batch_size": 64,
        "vae": {**_SMALL_STAGE, "steps": 400},
        "classifier": {**_SMALL_STAGE, "steps": 400},
        "diffusion": {**_SMALL_STAGE, "steps": 1500, "decay_every": 1000},
        "step": {**_SMALL_STAGE, "steps": 1500, "decay_every": 1000},
        "ema_start": 200,
        "checkpoint_every": 500,
        "eval_every": 500,
        "val_windows": 256,
    },
}

# A few steps in seconds, for tests.
TINY: dict[str, Any] = {
    "model": {
        "constraint_hidden": 32,
        "unet": {"dim": 16, "dim_mults": [1, 2], "n_groups": 8},
        "vae": {"hidden": 32, "latent": 8},
        "classifier": {"hidden": 16, "wide": 32},
        "diffusion": {"n_steps": 20, "sample_steps": 4},
        "schema": {"d_model": 16, "heads": 4, "layers": 1},
        "attention_unet": {"dim": 16, "dim_mults": [1, 2], "n_groups": 8},
    },
    "train": {
        "batch_size": 8,
        "schema": {"epochs": 2, "decay_epochs": 1},
        "vae": _TINY_STAGE,
        "classifier": _TINY_STAGE,
        "diffusion": {**_TINY_STAGE, "steps": 6, "decay_every": 0},
        "step": {**_TINY_STAGE, "decay_every": 0},
        "ema_every": 2,
        "ema_start": 2,
        "checkpoint_every": 3,
        "eval_every": 3,
        "val_windows": 16,
        "log_every": 2,
    },
}

PRESETS: dict[str, dict[str, Any]] = {"tiny": TINY, "small": SMALL, "paper": {}}
PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)
CPU_PRESETS = ("tiny", "small")  # sized for a CPU: they take no recipe unless one is named


def preset_table(name: str) -> dict[str, Any]:
    """The preset's tables; an unknown name lists the known."""
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown {name!r} (one of {', '.join(PRESETS)})")
    return PRESETS[name]
