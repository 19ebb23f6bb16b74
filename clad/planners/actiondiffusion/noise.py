"""ActionDiffusion's action-embedding noise: the forward-diffusion noise of its training.

Gaussian everywhere except where it is filled from the text embeddings of the true actions
(``multi_add`` or ``single_add``, placed by ``subsample`` or ``slice``). The pattern is drawn
once from the run's seed and reused, as its code's re-seeding makes it.
Details: docs/planners/actiondiffusion.md#what-it-is.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from clad.diffusion.layout import PlanLayout
from clad.planners.actiondiffusion.options import NoiseMode
from clad.planners.actiondiffusion.options import NoisePlacement as Placement


def scale_embeddings(embeddings: torch.Tensor) -> torch.Tensor:
    """[A, Dt] -> [A, Dt] min-max scaled to [-1, 1] over the whole table."""
    low, high = embeddings.min(), embeddings.max()
    return (embeddings - low) / (high - low).clamp_min(1e-12) * 2 - 1


class ActionNoise(nn.Module):
    """Builds the noise for batches of ground-truth actions; caches the fixed pattern."""

    embeddings: torch.Tensor  # [A, Dt] buffer, already scaled

    def __init__(
        self,
        layout: PlanLayout,
        embeddings: torch.Tensor,
        mode: NoiseMode = "multi_add",
        placement: Placement = "subsample",
        seed: int = 0,
    ):
        super().__init__()
        dim = embeddings.shape[1]
        if placement == "slice" and layout.n_actions <= dim:
            raise ValueError(f"slice placement needs A > Dt (A {layout.n_actions}, Dt {dim})")
        if placement == "subsample" and mode == "single_add" and layout.width <= dim:
            raise ValueError(f"a {dim}-d embedding does not fit a row of {layout.width}")
        self.layout, self.mode, self.placement, self.seed = layout, mode, placement, seed
        self.register_buffer("embeddings", embeddings.clone())
        self._pattern: np.ndarray | None = None

    def set_embeddings(self, embeddings: torch.Tensor) -> None:
        """Take the store's action text table [A, Dt], scaled to [-1, 1] here."""
        if embeddings.shape != self.embeddings.shape:
            raise ValueError(
                f"action text table {list(embeddings.shape)}, expected {list(self.embeddings.shape)}"
            )
        self.embeddings.copy_(scale_embeddings(embeddings.to(self.embeddings)))

    def forward(self, actions: torch.Tensor, gaussian: torch.Tensor) -> torch.Tensor:
        """actions [B, T] int64, gaussian [B, T, W] (the usual noise) -> noise [B, T, W]."""
        batch, horizon = actions.shape
        pattern = torch.as_tensor(self.pattern(batch, horizon), device=actions.device)
        emb = self.embeddings.to(gaussian.dtype)[actions]  # [B, T, Dt]
        noise = gaussian.clone()
        if self.placement == "subsample" and self.mode == "multi_add":
            picked = torch.gather(emb, 2, pattern)  # [B, T, A]
            noise[..., self.layout.action] = picked.cumsum(dim=1)
            return noise
        span = pattern[..., None] + torch.arange(emb.shape[-1], device=noise.device)  # [B, T, Dt]
        for j in range(horizon):
            base = emb[:, j]
            if self.mode == "multi_add" and j > 0:
                base = base + torch.gather(noise[:, j - 1], 1, span[:, j])
            noise[:, j].scatter_(1, span[:, j], base)
        return noise

    def pattern(self, batch: int, horizon: int) -> np.ndarray:
        """int64 [B, T, A] subsample indices, or [B, T] slice offsets, as its code draws them."""
        cached = self._pattern
        if cached is None or cached.shape[0] < batch or cached.shape[1] != horizon:
            cached = self._draw(batch, horizon)
            self._pattern = cached
        return cached[:batch]

    def _draw(self, batch: int, horizon: int) -> np.ndarray:
        rng = np.random.RandomState(self.seed)  # the legacy generator its code seeds per call
        dim, lay = self.embeddings.shape[1], self.layout
        draws: list[np.ndarray] = []
        for _ in range(batch * horizon):  # row-major over (sample, row), as its loops go
            if self.placement == "subsample" and self.mode == "multi_add":
                draws.append(rng.randint(0, dim, lay.n_actions))
            elif self.placement == "subsample":
                draws.append(np.asarray(rng.randint(0, lay.width - dim)))
            else:
                start = lay.n_tasks
                draws.append(np.asarray(rng.randint(start, start + lay.n_actions - dim)))
        return np.asarray(draws, dtype=np.int64).reshape(batch, horizon, *draws[0].shape)
