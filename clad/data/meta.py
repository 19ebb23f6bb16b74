"""What a trained model keeps of its store: the facts (``RunMeta``) and the normalisation.

Data, not training: the planners read them, checkpoints save them, and neither depends on the
other through this module (``clad.training.checkpoint`` and ``clad.planners`` both import it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from clad.data.windows import WindowStore

NORM_KEYS = ("obs_min", "obs_max", "text_min", "text_max")


@dataclass
class Normalization:
    """Per-dimension train-split min / max of the raw features (float32 tensors)."""

    obs_min: torch.Tensor  # [O]
    obs_max: torch.Tensor
    text_min: torch.Tensor  # [Dt]
    text_max: torch.Tensor


@dataclass(frozen=True)
class RunMeta:
    """Facts about the store a model was trained on."""

    dataset: str
    setting: str
    horizon: int
    schema_version: str
    store_digest: str
    text_encoder: str
    action_descriptions: tuple[str, ...]
    task_names: tuple[str, ...]
    norm: dict[str, list[float]] = field(repr=False)  # obs_min, obs_max, text_min, text_max
    m_frames: int  # M frames per observation (O = M * D)
    # float32 [A, Dt]: the actions' text embeddings (WindowStore.action_text), for planners that
    # read them (ActionDiffusion's training noise); None for windows without text
    action_text: torch.Tensor | None = field(repr=False, compare=False)

    @classmethod
    def from_store(cls, ws: WindowStore) -> RunMeta:
        """From an open ``clad.data.windows.WindowStore``."""
        m = ws.meta
        norm = {k: [float(v) for v in getattr(ws.norm, k)] for k in NORM_KEYS}
        text = ws.action_text()
        return cls(
            dataset=m.dataset,
            setting=m.setting,
            horizon=int(m.horizon),
            schema_version=str(m.schema_version),
            store_digest=str(m.digest),
            text_encoder=str(m.text_encoder),
            action_descriptions=tuple(ws.action_descriptions()),
            task_names=tuple(ws.task_names()),
            norm=norm,
            m_frames=int(m.m_frames),
            action_text=None if text is None else torch.from_numpy(text),
        )

    def normalization(self) -> Normalization:
        tensors = {k: torch.tensor(self.norm[k], dtype=torch.float32) for k in NORM_KEYS}
        return Normalization(**tensors)
