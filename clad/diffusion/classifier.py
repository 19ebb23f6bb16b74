"""The task classifier: ĉ from (o_s, o_g), PDPP's head.

Each observation goes through the same MLP (O -> O/3 -> 4·O -> O/3); the two are averaged and a
linear layer gives the C task logits. The planner is conditioned on its argmax at test time.
"""

from __future__ import annotations

import torch
from torch import nn

from clad.config import ClassifierConfig


class TaskClassifier(nn.Module):
    def __init__(self, cfg: ClassifierConfig, obs_dim: int, n_tasks: int):
        super().__init__()
        hidden = cfg.hidden or obs_dim // 3
        wide = cfg.wide or 4 * obs_dim
        self.body = nn.Sequential(
            nn.Linear(obs_dim, hidden),
            nn.Linear(hidden, wide),
            nn.ReLU(),
            nn.Linear(wide, hidden),
            nn.ReLU(),
        )
        self.head = nn.Linear(hidden, n_tasks)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [B, 2, O] (o_s, o_g) -> logits [B, C]."""
        return self.head(self.body(obs).mean(dim=1))

    @torch.no_grad()
    def predict(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [B, 2, O] -> task index [B] int64 (ties go to the lowest index)."""
        return self(obs).argmax(dim=-1)
