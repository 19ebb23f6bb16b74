"""SCHEMA's options: its networks' sizes and losses, and its one training stage (in epochs)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from clad.config.fields import at_least, require
from clad.config.run import TrainConfig
from clad.config.sections import EpochStageConfig


@dataclass(frozen=True)
class SchemaConfig:
    """SCHEMA's networks (``clad.planners.schema.net``), at its scripts' sizes for every dataset."""

    states: str = "sim"  # the store's states/<name>: the description features it reads
    d_model: int = 128  # its embed_dim
    heads: int = 32  # its attn_heads (head width 4 at d 128)
    layers: int = 2  # per decoder
    mlp_ratio: int = 2
    dropout: float = 0.2  # decoders, classifier and task head
    encoder_dropout: float = 0.4  # on the state encoder's inputs
    state_task: bool = True  # task logits in the state decoder's queries (NIV's script: false)
    state_decode_weight: float = 0.1  # of the state-decoding MSE in the total loss

    def __post_init__(self) -> None:
        at_least(self, 1, "d_model", "heads", "layers", "mlp_ratio")
        require(self.d_model % self.heads == 0, "heads", f"must divide d_model {self.d_model}")
        require(self.d_model % 2 == 0, "d_model", "must be even (sinusoidal positions)")
        for name in ("dropout", "encoder_dropout"):
            value = getattr(self, name)
            require(0 <= value < 1, name, f"must be in [0, 1), got {value!r}")
        at_least(self, 0, "state_decode_weight")


@dataclass(frozen=True)
class Model:
    schema: SchemaConfig = field(default_factory=SchemaConfig)


@dataclass(frozen=True)
class Train(TrainConfig):
    extendable: ClassVar[tuple[str, ...]] = ("schema",)  # more steps resume a run
    schema: EpochStageConfig = field(default_factory=EpochStageConfig)  # its one stage
