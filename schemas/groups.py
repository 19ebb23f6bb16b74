"""The attributes of the store's Zarr groups, as frozen dataclasses parsed at the boundary.

``pipeline.stages.materialise`` writes :class:`WindowsAttrs` with ``to_attrs`` on each
``windows/<setting>_T<N>`` group once its arrays are written; ``clad.data.windows`` reads it back with
``from_attrs``, which names the group and the attribute when one is missing or of the wrong type.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from schemas.errors import StoreError
from schemas.tables import SCHEMA_VERSION


@dataclass(frozen=True)
class WindowsAttrs:
    """What the arrays of one ``windows/<setting>_T<N>`` group hold (``schemas.layout``)."""

    dataset: str
    setting: str  # pdpp, kepp or fmb
    horizon: int  # T
    m_frames: int  # M feature frames per observation
    n_windows: int  # W, the rows of every array
    obs_dim: int  # O = M * D
    text_encoder: str | None  # the text array N_s, N_g came from; None: no text arrays
    text_dim: int | None  # Dt; None without text
    schema_version: str
    digest: str  # the materialise stage's digest: the manifest entry that wrote these arrays

    def to_attrs(self) -> dict[str, Any]:
        """The group's attributes (JSON)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> WindowsAttrs:
        """Parse a group's attributes; ``StoreError`` naming ``where`` and the attribute when the
        schema version differs or an attribute is missing or of the wrong type."""
        version = attrs.get("schema_version")
        if version != SCHEMA_VERSION:
            raise StoreError(
                where, f"schema version {version}, expected {SCHEMA_VERSION}", "schema_version"
            )
        types = typing.get_type_hints(cls)
        values = {}
        for field in dataclasses.fields(cls):
            if field.name not in attrs:
                raise StoreError(where, "missing attribute: rerun clad-data windows", field.name)
            value = attrs[field.name]
            if isinstance(value, bool) or not isinstance(value, types[field.name]):
                raise StoreError(
                    where, f"attribute is {type(value).__name__}: expected {field.type}",
                    field.name,
                )  # fmt: skip
            values[field.name] = value
        return cls(**values)
