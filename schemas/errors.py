"""One small error hierarchy: every error a user can cause and fix is a ``CladDataError``.

Every message names the file (or store path) and the field, so a user can fix the input
without reading a traceback. The commands' classes (``schemas.cli``) turn these into one-line
``click.ClickException``s, in one place.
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


class ConfigError(CladDataError, ValueError):
    """A run's settings (a config or recipe file, a ``--set``, a preset or method name) name an
    unknown field or give a value of the wrong type or out of its range.

    The message is the whole line (it starts with the dotted field, and the file when there is
    one). Still a ``ValueError``, as it was before it joined this hierarchy, so code catching
    the settings' validation errors as ``ValueError`` catches it too.
    """

    def __init__(self, message: str):
        Exception.__init__(self, message)
        self.path, self.field, self.problem = "", None, message
