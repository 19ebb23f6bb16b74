"""Text encoders: one embedding per action description (``clad-data text --encoder``)."""

from pipeline.encoders.text.base import TextConfig, TextEncoder, build_encoder, known_encoders

__all__ = ["TextConfig", "TextEncoder", "build_encoder", "known_encoders"]
