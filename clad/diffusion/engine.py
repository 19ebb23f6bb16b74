"""The steps every x0-predicting planner shares: its weighted loss and its projected sampling loop.

CLAD, PDPP, ActionDiffusion and KEPP's two models differ in their network and in what they
project onto a plan (``clad.diffusion.layout``); they all score a projected x0 prediction by the
weighted squared error, and all sample by alternating the network's x0 prediction, a DDPM or
DDIM step (``clad.diffusion.schedule``) and the projection. Written once here so the loop's order of
operations (and so every random draw) is the same for all of them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from clad.diffusion.layout import PlanLayout
from clad.diffusion.schedule import NoiseSchedule
from clad.diffusion.seeds import Generators


@dataclass
class LossOutput:
    loss: torch.Tensor  # scalar: weighted squared error, summed over a plan, mean over the batch
    action_error: torch.Tensor  # scalar, detached: unweighted squared error of the action block


def weighted_loss(
    pred_actions: torch.Tensor, x0: torch.Tensor, weights: torch.Tensor, layout: PlanLayout
) -> LossOutput:
    """pred_actions [B, T, A] (the prediction's action block, projected), x0 [B, T, W],
    weights [T, W] -> the loss and its action error.

    The projected prediction's other blocks are the condition, x0's own bits, so their error is
    zero: the squared error of the action block is the whole plan's.
    """
    actions = layout.action
    error = (pred_actions.float() - x0[..., actions].float()) ** 2
    loss = (error * weights[:, actions]).sum(dim=(1, 2)).mean()
    return LossOutput(loss, error.sum(dim=(1, 2)).mean().detach())


def noised(
    schedule: NoiseSchedule,
    x0: torch.Tensor,
    t: torch.Tensor,
    condition: torch.Tensor,
    layout: PlanLayout,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """x_t [B, T, W], q(x_t | x0) projected, for x0 [B, T, W], t [B], condition [B, T, C + O],
    noise [B, T, W] (None: drawn here, ``randn_like(x0)``).

    The noise is drawn for the whole plan, so every draw is the one it always was, but applied
    to the action block only: the projection writes the condition over the rest. Bitwise the
    plan ``layout.project(schedule.add_noise(x0, noise, t), condition)`` gives.
    """
    noise = torch.randn_like(x0) if noise is None else noise
    actions = layout.action
    return layout.with_action_block(
        schedule.add_noise(x0[..., actions], noise[..., actions], t), condition
    )


def denoise(
    x: torch.Tensor,
    schedule: NoiseSchedule,
    timesteps: Sequence[int],
    predict_x0: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    project: Callable[[torch.Tensor], torch.Tensor],
    kind: str,
    generator: Generators,
) -> torch.Tensor:
    """From noise x [B, T, W]: project, then per timestep predict x0, step, project again.

    ``predict_x0(x_t [B, T, W], t [B] int64)`` is the network; ``kind`` "ddpm" draws from
    ``generator`` (a ``SeedBatch``: each seed's rows from its own), "ddim" is deterministic. Returns the final plan [B, T, W].
    """
    x = project(x)
    for i, t in enumerate(timesteps):
        t_batch = torch.full((x.shape[0],), t, device=x.device, dtype=torch.long)
        x0_pred = project(predict_x0(x, t_batch).to(x.dtype))
        if kind == "ddpm":
            x = schedule.ddpm_step(x0_pred, x, t, generator)
        else:
            t_prev = timesteps[i + 1] if i + 1 < len(timesteps) else -1
            x = schedule.ddim_step(x0_pred, x, t, t_prev)
        x = project(x)
    return x
