"""SCHEMA's networks (Niu et al., ICLR 2024), as its code (WenliangGuo/SCHEMA ``models/``) has them.

:class:`StateEncoder`, :class:`StateDecoder` and :class:`ActionDecoder`, composed by
:class:`SchemaNet`, which averages the M frames of the store's observations [B, 2, M·D] into the
start and end states. The unused parameters of its code are not built.
Details: docs/planners/schema.md#its-networks-its-models.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from clad.config import DataDims
from clad.planners.schema.options import SchemaConfig

HALF = 3  # rows of a description entry per side: 0-2 "before", 3-5 "after" (schemas.layout)
LOGIT_SCALE = 1 / 0.07  # CLIP's initial temperature, SCHEMA's too


def sinusoid(length: int, dim: int) -> torch.Tensor:
    """[length, dim] positional encoding: sin on even dims, cos on odd (Vaswani et al.)."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    rate = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * -(math.log(10000.0) / dim))
    pe = torch.zeros(length, dim)
    pe[:, 0::2] = torch.sin(position * rate)
    pe[:, 1::2] = torch.cos(position * rate)
    return pe


@dataclass
class EncodedStates:
    states: torch.Tensor  # [B, 2, d] start and end
    descriptions: torch.Tensor  # [A, 6, d]
    logits: torch.Tensor  # [B, 2, A] start vs "before", end vs "after"


class StateEncoder(nn.Module):
    def __init__(self, obs_dim: int, desc_dim: int, d_model: int, dropout: float):
        super().__init__()
        self.dropout = nn.Dropout(dropout)
        self.visual = nn.Sequential(
            nn.Linear(obs_dim, 2 * obs_dim), nn.Linear(2 * obs_dim, d_model)
        )
        self.describe = nn.Linear(desc_dim, d_model, bias=False)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(LOGIT_SCALE)))

    def forward(self, states: torch.Tensor, descriptions: torch.Tensor) -> EncodedStates:
        """states [B, 2, D], descriptions [A, 6, Dd] -> states [B, 2, d], descriptions
        [A, 6, d], logits [B, 2, A]."""
        desc = self.describe(self.dropout(descriptions))
        vis = self.visual(self.dropout(states))
        unit_desc, unit_vis = F.normalize(desc, dim=-1), F.normalize(vis, dim=-1)
        scale = self.logit_scale.exp()
        start = torch.einsum("bd,ard->bar", unit_vis[:, 0], unit_desc[:, :HALF]).mean(-1)
        end = torch.einsum("bd,ard->bar", unit_vis[:, 1], unit_desc[:, HALF:]).mean(-1)
        return EncodedStates(vis, desc, scale * torch.stack([start, end], 1))


class Attention(nn.Module):
    """Multi-head attention, its output dropped out and layer-normed (SCHEMA's ``Attention``).

    ``nn.MultiheadAttention``'s maths and initialisation (one Xavier-uniform [3d, d] input
    projection, zero biases), written out so that a memory shared by the whole batch (the
    descriptions) is projected once: its code repeats the 6A descriptions per window, and their
    key and value projections were most of a step's time (B times the work for equal results).
    """

    def __init__(self, d_model: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.in_proj = nn.Linear(d_model, 3 * d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        nn.init.xavier_uniform_(self.in_proj.weight)
        nn.init.zeros_(self.in_proj.bias)
        nn.init.zeros_(self.out_proj.bias)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d_model)

    def _heads(self, x: torch.Tensor, part: int) -> torch.Tensor:
        """[..., n, d] -> its query (0), key (1) or value (2) projection [..., h, n, d / h]."""
        d = x.shape[-1]
        weight, bias = self.in_proj.weight[part * d : (part + 1) * d], self.in_proj.bias
        projected = F.linear(x, weight, bias[part * d : (part + 1) * d])
        return projected.unflatten(-1, (self.heads, -1)).transpose(-3, -2)

    def forward(self, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """query [B, L, d], memory [B, S, d] or [S, d] (shared by the batch) -> [B, L, d]."""
        q, k, v = self._heads(query, 0), self._heads(memory, 1), self._heads(memory, 2)
        batch, _, length, width = q.shape
        q = q / math.sqrt(width)  # before the product: B·L·S scores are the big tensor
        if memory.dim() == 2:  # one [h, S, d / h] for all: the batch's queries side by side
            q = q.transpose(0, 1).flatten(1, 2)  # [h, B·L, d / h]
        weights = (q @ k.transpose(-1, -2)).softmax(-1)
        heads = weights @ v  # [B, h, L, d / h], or [h, B·L, d / h] for a shared memory
        if memory.dim() == 2:
            heads = heads.unflatten(1, (batch, length)).transpose(0, 1)
        out = self.out_proj(heads.transpose(1, 2).flatten(2))
        return self.norm(self.dropout(out))


class DecoderLayer(nn.Module):
    """Post-LN: self-attention, cross-attention over the memory, MLP; each a residual + norm."""

    def __init__(self, config: SchemaConfig):
        super().__init__()
        d, p = config.d_model, config.dropout
        self.self_attention = Attention(d, config.heads, p)
        self.cross_attention = Attention(d, config.heads, p)
        self.mlp = nn.Sequential(
            nn.Linear(d, d * config.mlp_ratio),
            nn.GELU(),
            nn.Dropout(p),
            nn.Linear(d * config.mlp_ratio, d),
        )
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(3))
        self.dropouts = nn.ModuleList(nn.Dropout(p) for _ in range(3))

    def forward(self, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """query [B, L, d], memory [S, d] (or [B, S, d]) -> [B, L, d]."""
        parts: tuple[Callable[[torch.Tensor], torch.Tensor], ...] = (
            lambda q: self.self_attention(q, q),
            lambda q: self.cross_attention(q, memory),
            self.mlp,
        )
        for part, drop, norm in zip(parts, self.dropouts, self.norms, strict=True):
            query = norm(query + drop(part(query)))
        return query


class Decoder(nn.Module):
    def __init__(self, config: SchemaConfig):
        super().__init__()
        layer = DecoderLayer(config)
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(config.layers))

    def forward(self, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """query [B, L, d], memory [S, d] (or [B, S, d]) -> [B, L, d]."""
        for layer in self.layers:
            query = layer(query, memory)
        return query


class StateDecoder(nn.Module):
    pe: torch.Tensor  # [T+1, d]

    def __init__(self, config: SchemaConfig, horizon: int, n_tasks: int):
        super().__init__()
        d = config.d_model
        self.embed = nn.Linear(d, d)
        self.register_buffer("pe", sinusoid(horizon + 1, d), persistent=False)
        self.task = nn.Linear(n_tasks, d) if config.state_task else None
        self.decoder = Decoder(config)
        self.project = nn.Linear(d, d, bias=False)
        self.horizon = horizon

    def forward(
        self, states: torch.Tensor, memory: torch.Tensor, task_logits: torch.Tensor
    ) -> torch.Tensor:
        """states [B, 2, d], memory [6A, d], task_logits [B, C] -> states [B, T+1, d]."""
        ends = self.embed(states)
        middle = ends.new_zeros(ends.shape[0], self.horizon - 1, ends.shape[2])
        query = torch.cat([ends[:, :1], middle, ends[:, 1:]], 1) + self.pe
        if self.task is not None:
            query = query + self.task(task_logits.detach())[:, None]
        inner = self.project(self.decoder(query, memory)[:, 1:-1])
        return torch.cat([states[:, :1], inner, states[:, 1:]], 1)


class ActionDecoder(nn.Module):
    pe: torch.Tensor  # [2T+1, d]

    def __init__(self, config: SchemaConfig, horizon: int, n_tasks: int, n_actions: int):
        super().__init__()
        d = config.d_model
        self.register_buffer("pe", sinusoid(2 * horizon + 1, d), persistent=False)
        self.task = nn.Embedding(n_tasks, d)
        self.decoder = Decoder(config)
        self.classifier = nn.Sequential(
            nn.Linear(d, d), nn.ReLU(), nn.Dropout(config.dropout), nn.Linear(d, n_actions)
        )

    def forward(self, states: torch.Tensor, memory: torch.Tensor, task: torch.Tensor):
        """states [B, T+1, d], memory [6A, d], task [B] int64 -> action logits [B, T, A]."""
        actions = torch.zeros_like(states[:, 1:])  # the α queries
        query = torch.stack([states[:, :-1], actions], 2).flatten(1, 2)  # s0, α1, s1, …, αT
        query = torch.cat([query, states[:, -1:]], 1) + self.pe + self.task(task)[:, None]
        return self.classifier(self.decoder(query, memory)[:, 1::2])


@dataclass
class SchemaOutputs:
    state_logits: torch.Tensor  # [B, 2, A] the start and end states against the descriptions
    task_logits: torch.Tensor  # [B, C]
    states: torch.Tensor  # [B, T+1, d] encoded ends around the decoded intermediate states
    action_logits: torch.Tensor  # [B, T, A]
    descriptions: torch.Tensor  # [A, 6, d] the encoded descriptions (the state-decode targets)


class SchemaNet(nn.Module):
    """The whole network, with the store's description features as a buffer [A, 6, Dd]."""

    descriptions: torch.Tensor

    def __init__(self, config: SchemaConfig, dims: DataDims):
        super().__init__()
        d, horizon = config.d_model, dims.horizon
        self.m_frames, frame_dim = dims.m_frames, dims.obs_dim // dims.m_frames
        descriptions = torch.zeros(dims.n_actions, 2 * HALF, dims.states_dim)
        self.register_buffer("descriptions", descriptions)  # clad-data states: states/<name>
        self.encoder = StateEncoder(frame_dim, dims.states_dim, d, config.encoder_dropout)
        self.task_head = nn.Sequential(
            nn.Linear(2 * d, d), nn.ReLU(), nn.Dropout(config.dropout), nn.Linear(d, dims.n_tasks)
        )
        self.state_decoder = StateDecoder(config, horizon, dims.n_tasks)
        self.action_decoder = ActionDecoder(config, horizon, dims.n_tasks, dims.n_actions)

    def forward(self, obs: torch.Tensor, task: torch.Tensor | None = None) -> SchemaOutputs:
        """obs [B, 2, M·D], task [B] (the ground truth in training; None: the predicted)."""
        states = obs.unflatten(2, (self.m_frames, -1)).mean(2)  # [B, 2, D] frame means
        encoded = self.encoder(states, self.descriptions)
        task_logits = self.task_head(encoded.states.flatten(1))
        memory = encoded.descriptions.flatten(0, 1)  # [6A, d], shared by the batch
        decoded = self.state_decoder(encoded.states, memory, task_logits)
        task = task_logits.argmax(-1) if task is None else task
        action_logits = self.action_decoder(decoded, memory, task)
        return SchemaOutputs(
            encoded.logits, task_logits, decoded, action_logits, encoded.descriptions
        )
