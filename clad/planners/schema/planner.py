"""SCHEMA: state changes matter (Niu et al., ICLR 2024), the one non-diffusion baseline.

The networks are ``clad.planners.schema.net``, the losses ``clad.planners.schema.loss``; this
module composes them with what SCHEMA reads besides the windows (``read_store``: the description
features ``states/<model.schema.states>``, the row-normalised train transitions, the number of
train windows, all into buffers) and decodes: Viterbi over the transitions with a uniform prior,
the argmax beside it as the ``argmax`` variant. One stage, ``schema``, counted in epochs. FMB has
no state descriptions: refused. Observations, training and planning as its code has them:
docs/planners/schema.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from clad.config import ConfigError, DataDims, RunConfig, SamplerSpec
from clad.data.windows import Batch
from clad.diffusion.seeds import Generators
from clad.planners.base import (
    Conditions,
    Planner,
    PlanSample,
    Stage,
    StageLoss,
    format_count,
    parameter_count,
)
from clad.planners.schema.loss import schema_losses
from clad.planners.schema.net import SchemaNet
from clad.planners.schema.options import Train as TrainConfig
from clad.planners.schema.viterbi import row_normalise, viterbi
from clad.protocols import epoch_steps

if TYPE_CHECKING:
    from clad.data.splits import TrainSplits
    from clad.data.windows import WindowStore

GREEDY = "argmax"  # the variant without Viterbi


def schema_loss(net: Any, batch: Batch, decode_weight: float) -> StageLoss:
    out = net(batch.obs, batch.task)
    losses = schema_losses(out, batch.actions, batch.task, decode_weight)
    hits = (out.action_logits.argmax(-1) == batch.actions).float().mean()
    return StageLoss(losses.total, {**losses.parts(), "action_accuracy": hits})


class SchemaPlanner(Planner):
    gt_ends = True
    transitions: torch.Tensor  # float64 [A, A], row-normalised train transitions
    train_windows: torch.Tensor  # int64 [], how many windows train (the epoch's length)

    def __init__(self, config: RunConfig, dims: DataDims):
        super().__init__(config, dims)
        if dims.horizon < 2:
            raise ConfigError(f"data.horizon: SCHEMA plans T >= 2 actions, got {dims.horizon}")
        self.net = SchemaNet(config.model.schema, dims)
        n = dims.n_actions
        self.register_buffer("transitions", torch.zeros(n, n, dtype=torch.float64))
        self.register_buffer("train_windows", torch.zeros((), dtype=torch.int64))

    @property
    def label(self) -> str:
        return "SCHEMA"

    @classmethod
    def store_dims(cls, config: RunConfig, dims: DataDims, ws: WindowStore) -> DataDims:
        if ws.meta.setting == "fmb":
            raise ConfigError(
                "method: schema reads state descriptions, which FMB has not (the paper leaves "
                "SCHEMA out of FMB)"
            )
        states = ws.states(config.model.schema.states)
        return replace(dims, states_dim=int(states.shape[2]))

    def read_store(self, splits: TrainSplits) -> None:
        ws = splits.ws
        states = torch.from_numpy(ws.states(self.config.model.schema.states))
        self.net.descriptions.copy_(states)
        self.transitions.copy_(torch.from_numpy(row_normalise(ws.transitions())))
        self.train_windows.fill_(len(splits.train))

    def stages(self, train: TrainConfig) -> list[Stage]:
        per_epoch = epoch_steps(int(self.train_windows), train.batch_size)
        loss = partial(schema_loss, decode_weight=self.config.model.schema.state_decode_weight)
        return [Stage("schema", "net", loss, train.schema.stage(per_epoch), validates=True)]

    def sample_seeds(
        self,
        inputs: Conditions,
        sampler: SamplerSpec,
        generators: Sequence[torch.Generator],
        max_rows: int = 0,
    ) -> list[PlanSample]:
        """It draws nothing: every seed's plans are the one computed once."""
        return [self.sample(inputs, sampler, None)] * len(generators)

    @torch.no_grad()
    def sample(self, inputs: Conditions, sampler: SamplerSpec, generator: Generators) -> PlanSample:
        """Deterministic: Viterbi over the softmax, its argmax as the ``argmax`` variant."""
        out = self.net(inputs.obs)
        probs = out.action_logits.float().softmax(-1)  # [B, T, A]
        transitions = self.transitions.cpu().numpy()
        plans = viterbi(probs.cpu().numpy().astype(np.float64), transitions)
        return PlanSample(
            actions=torch.from_numpy(plans).to(probs.device),
            action_scores=probs,
            task=out.task_logits.argmax(-1),
            variants={GREEDY: probs.argmax(-1)},
        )

    def sampler_label(self, sampler: SamplerSpec) -> str:
        return "viterbi"

    def parameter_summary(self) -> str:
        net = self.net
        parts = {
            "state encoder": net.encoder,
            "task head": net.task_head,
            "state decoder": net.state_decoder,
            "action decoder": net.action_decoder,
        }
        counts = ", ".join(f"{k} {format_count(parameter_count(m))}" for k, m in parts.items())
        return f"parameters: SCHEMA {format_count(parameter_count(net))} ({counts})"
