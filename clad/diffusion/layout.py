"""The x0 layout of a plan: the one place that knows which channels hold what.

A plan is a tensor ``[B, T, W]``: one row per plan step, channels
``[task one-hot C | action one-hot A | obs O]`` (``W = C + A + O``). The obs block holds ``o_s``
in row 0 and ``o_g`` in row T-1 and zeros in between (docs/design.md §5). Every other module
reads and writes plans through :class:`PlanLayout`, never by slice arithmetic of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class PlanLayout:
    """Channel sizes of a plan row; gives the block slices, pack, unpack and the projection."""

    n_tasks: int  # C
    n_actions: int  # A
    obs_dim: int  # O

    @property
    def width(self) -> int:
        """W = C + A + O, the channel count the U-Net sees."""
        return self.n_tasks + self.n_actions + self.obs_dim

    @property
    def task(self) -> slice:
        return slice(0, self.n_tasks)

    @property
    def action(self) -> slice:
        return slice(self.n_tasks, self.n_tasks + self.n_actions)

    @property
    def obs(self) -> slice:
        return slice(self.n_tasks + self.n_actions, self.width)

    def condition(self, obs: torch.Tensor, task: torch.Tensor, horizon: int) -> torch.Tensor:
        """The fixed blocks of a plan: task one-hot on every row, o_s / o_g on the end rows.

        obs [B, 2, O] (o_s, o_g), task [B] int64 -> [B, T, C + O] (the action block left out).
        """
        batch = obs.shape[0]
        task_rows = F.one_hot(task, self.n_tasks).to(obs.dtype)
        return self.condition_rows(obs, task_rows[:, None, :].expand(batch, horizon, self.n_tasks))

    def condition_rows(self, obs: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """The fixed blocks of a plan whose first block is given row by row (KEPP's path blocks
        in place of the task; an empty block for its step model).

        obs [B, 2, O] (o_s, o_g), rows [B, T, C] -> [B, T, C + O] (the action block left out).
        """
        batch, horizon = rows.shape[:2]
        obs_rows = obs.new_zeros(batch, horizon, self.obs_dim)
        obs_rows[:, 0] = obs[:, 0]
        obs_rows[:, -1] = obs[:, 1]
        return torch.cat([rows.to(obs.dtype), obs_rows], dim=-1)

    def project(self, plan: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """Overwrite the task and obs blocks of ``plan`` with ``condition``; actions untouched.

        plan [B, T, W], condition [B, T, C + O] (from :meth:`condition`) -> [B, T, W].
        Not in place, so autograd sees the prediction's action block only.
        """
        return self.with_action_block(plan[..., self.action], condition)

    def with_action_block(self, actions: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """A plan from its action block and its fixed blocks: actions [B, T, A] (scores or
        noise, any float dtype), condition [B, T, C + O] -> [B, T, W]."""
        task = condition[..., : self.n_tasks].to(actions.dtype)
        obs = condition[..., self.n_tasks :].to(actions.dtype)
        return torch.cat([task, actions, obs], dim=-1)

    def pack(self, obs: torch.Tensor, task: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """x0 of a batch: obs [B, 2, O] f32, task [B] i64, actions [B, T] i64 -> [B, T, W]."""
        return self.with_actions(self.condition(obs, task, actions.shape[1]), actions)

    def with_actions(self, condition: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """x0 from its fixed blocks: condition [B, T, C + O], actions [B, T] i64 -> [B, T, W]."""
        action_rows = F.one_hot(actions, self.n_actions).to(condition.dtype)
        return torch.cat(
            [condition[..., : self.n_tasks], action_rows, condition[..., self.n_tasks :]], dim=-1
        )

    def action_scores(self, plan: torch.Tensor) -> torch.Tensor:
        """The action block: plan [B, T, W] -> [B, T, A]."""
        return plan[..., self.action]

    def action_weights(self, horizon: int, end_weight: float) -> torch.Tensor:
        """Per-entry loss weights [T, W]: 1 everywhere, ``end_weight`` on the action entries of
        the first and last rows (the plan's ends are what the observations pin down)."""
        weights = torch.ones(horizon, self.width)
        weights[0, self.action] = end_weight
        weights[-1, self.action] = end_weight
        return weights
