"""One small error hierarchy for the data contract.

Every message names the file (or store path) and the field, so a user can fix the input
without reading a traceback. The CLI turns these into one-line ``click.ClickException``s.
"""

from __future__ import annotations


class CladDataError(Exception):
    """Base class: something about the data on disk is wrong."""

    def __init__(self, path: object, problem: str, field: str | None = None):
        self.path = str(path)
        self.field = field
        self.problem = problem
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {problem}")


class InputError(CladDataError):
    """A raw input file (annotation, feature file, split list) is missing or malformed."""


class SchemaError(CladDataError):
    """A table or array does not match the contract in ``schemas``."""


class StoreError(CladDataError):
    """The store is missing a part, or its parts disagree with each other."""
