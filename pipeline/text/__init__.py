"""Language features: one embedding per action description (``clad-data text``)."""

from pipeline.text.encoders import TextConfig, TextEncoder, build_encoder, known_encoders
from pipeline.text.stage import TextResult, embed_actions

__all__ = [
    "TextConfig",
    "TextEncoder",
    "TextResult",
    "build_encoder",
    "embed_actions",
    "known_encoders",
]
