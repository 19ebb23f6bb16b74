"""Visual encoders behind one protocol (``base.VisualEncoder``), built by name.

``efficientnet-lite0`` (image, 1280-d, ImageNet weights that ship on PyPI: the offline default)
and ``s3d`` (the MIL-NCE S3D-G video tower, 16-frame clips -> 512-d, user-supplied weights).
Importing this package loads no network; ``get_encoder`` does.
"""

from pipeline.encoders.visual.base import (
    ENCODERS,
    EncoderOptions,
    VisualEncoder,
    get_encoder,
    known_encoders,
    register_encoder,
)

__all__ = [
    "ENCODERS",
    "EncoderOptions",
    "VisualEncoder",
    "get_encoder",
    "known_encoders",
    "register_encoder",
]
