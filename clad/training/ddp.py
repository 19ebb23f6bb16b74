"""Multi-process training helpers: torchrun / DDP, gloo on CPU, NCCL on CUDA.

Under ``torchrun`` the environment names the rank and world size; without it the run is a single
process and every helper here is a no-op, so the training loop has one code path. Each rank draws
its own noise, so a checkpoint keeps every rank's RNG state (``gather_rng_states``) and a resumed
rank takes back its own (``restore_rng_state``).
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from clad.config import ConfigError


@dataclass(frozen=True)
class DistContext:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(name: str, local_rank: int = 0, option: str = "train.device") -> torch.device:
    """``auto`` picks CUDA when available; ``cuda`` under torchrun picks the local GPU.

    ``cuda`` without a GPU is a ``ConfigError`` naming ``option``.
    """
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{option}: cuda, but no CUDA device is available")
        return torch.device("cuda", local_rank)
    return torch.device(name)


def setup(device_name: str) -> DistContext:
    """Join the torchrun process group when launched by torchrun; otherwise a single process."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_name, local_rank)
    if world_size > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return DistContext(rank, world_size, local_rank, device)


def teardown(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def wrap(module: nn.Module, ctx: DistContext) -> nn.Module:
    """DDP around ``module`` in a distributed run (it broadcasts rank 0's weights), else itself."""
    if not ctx.distributed:
        return module
    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids)


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def mean_across(value: float, ctx: DistContext) -> float:
    """The mean of a per-rank scalar over all ranks (for logging)."""
    if not ctx.distributed:
        return value
    tensor = torch.tensor([value], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(tensor)
    return float(tensor.item()) / ctx.world_size


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy's and python's global RNGs: a run draws from no
    unseeded source, so its checkpointed RNG states are reproducible too."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def rng_state(device: torch.device) -> dict[str, Any]:
    """This process's RNG states (torch, CUDA, numpy, python) as tensors and plain lists, which
    ``torch.load(weights_only=True)`` reads back."""
    legacy = cast(tuple[str, np.ndarray, int, int, float], np.random.get_state(legacy=True))
    _, keys, pos, has_gauss, gauss = legacy
    version, internal, gauss_next = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss],
        "python": [version, list(internal), gauss_next],
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    """Undo ``rng_state`` (its tensors may come back on the GPU: ``map_location``)."""
    torch.set_rng_state(state["torch"].cpu())
    keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state(("MT19937", keys.cpu().numpy().astype(np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


def gather_rng_states(ctx: DistContext) -> list[dict[str, Any]] | None:
    """Every rank's RNG state, in rank order, on rank 0 (None on the others). All ranks call it."""
    mine = rng_state(ctx.device)
    if not ctx.distributed:
        return [mine]
    states: list[Any] | None = [None] * ctx.world_size if ctx.is_main else None
    dist.gather_object(mine, states, dst=0)
    return states


def restore_rng_state(states: list[dict[str, Any]] | None, ctx: DistContext) -> bool:
    """Take back this rank's saved state; False when there is none for this world size."""
    if not states or len(states) != ctx.world_size:
        return False
    set_rng_state(states[ctx.rank], ctx.device)
    return True
