"""SCHEMA's four losses (its ``main.py`` and ``ProcedureModel.forward_loss``), pure functions.

total = CE(actions) + CE(state encoding of the first and last actions) + CE(task)
        + w · MSE(state decoding), w = 0.1 in its code.

The state-decoding target of intermediate state k (1 ≤ k < T) is the mean of the 6 encoded
descriptions around it, the 3 "after" of action k and the 3 "before" of action k+1, detached so
that only the decoder is pulled towards them (the description encoder is trained by the
contrastive state-encoding loss alone).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from clad.planners.schema.net import HALF, SchemaOutputs


@dataclass
class SchemaLosses:
    total: torch.Tensor  # scalar, what is minimised
    action: torch.Tensor  # the parts, unweighted
    state_encode: torch.Tensor
    task: torch.Tensor
    state_decode: torch.Tensor

    def parts(self) -> dict[str, torch.Tensor]:
        """The detached parts, to log."""
        names = ("action", "state_encode", "task", "state_decode")
        return {name: getattr(self, name).detach() for name in names}


def state_targets(descriptions: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """descriptions [A, 6, d], actions [B, T] -> detached targets [B, T-1, d] of the
    intermediate states: the mean of "after" of a_k and "before" of a_(k+1)."""
    picked = descriptions[actions]  # [B, T, 6, d]
    around = torch.cat([picked[:, :-1, HALF:], picked[:, 1:, :HALF]], 2)  # [B, T-1, 6, d]
    return around.mean(2).detach()


def schema_losses(
    out: SchemaOutputs, actions: torch.Tensor, task: torch.Tensor, decode_weight: float
) -> SchemaLosses:
    """The losses of ``out`` for ground-truth ``actions`` [B, T] and ``task`` [B]."""
    n_actions = out.action_logits.shape[-1]
    action = F.cross_entropy(out.action_logits.float().flatten(0, 1), actions.flatten())
    ends = actions[:, [0, -1]].flatten()  # the start state shows a_1 about to start, the end a_T
    state_encode = F.cross_entropy(out.state_logits.float().reshape(-1, n_actions), ends)
    task_loss = F.cross_entropy(out.task_logits.float(), task)
    targets = state_targets(out.descriptions.float(), actions)
    state_decode = F.mse_loss(out.states[:, 1:-1].float(), targets)
    total = action + state_encode + task_loss + decode_weight * state_decode
    return SchemaLosses(total, action, state_encode, task_loss, state_decode)
