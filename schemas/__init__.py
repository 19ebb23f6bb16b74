"""The data contract between ``pipeline`` (which writes stores) and ``clad`` (which reads them)."""

from schemas.errors import CladDataError, ConfigError, InputError, SchemaError, StoreError
from schemas.tables import SCHEMA_VERSION, SPLITS

__all__ = [
    "SCHEMA_VERSION",
    "SPLITS",
    "CladDataError",
    "ConfigError",
    "InputError",
    "SchemaError",
    "StoreError",
]
