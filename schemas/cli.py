"""The command-line boundary shared by ``clad-data`` and ``clad`` (``clad-train``, ``clad-eval``, ...).

This is the one place where errors become what a user reads. Every command class here turns
what a user can cause into one line on stderr and exit 1: data and settings errors
(``CladDataError``, ``ConfigError`` among them), OS errors (a read-only store, a full disk, a
path that is a file), memory errors (an absurd shape) and, as a last resort, any other
exception, which prints its type and message plus a hint to re-run with ``--debug`` (or
``CLAD_DEBUG=1``) for the traceback. ``--debug`` is accepted anywhere on the command line.
Options that make no valid settings are a usage error (exit 2) through ``settings``.
"""

from __future__ import annotations

import errno
import importlib
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ParamSpec, TypeVar

import click

from schemas.errors import CladDataError
from schemas.layout import HORIZONS, horizon_message

DEBUG_FLAG = "--debug"
DEBUG_ENV = "CLAD_DEBUG"
HINT = f"run with {DEBUG_FLAG} for the traceback"
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}

# Click's own control flow: never rewrap these
_PASS_THROUGH = (click.exceptions.ClickException, click.exceptions.Abort, click.exceptions.Exit)

P = ParamSpec("P")
T = TypeVar("T")


def one_line_error(exc: BaseException) -> str:
    """The one line a user sees for ``exc`` (no traceback)."""
    if isinstance(exc, CladDataError):
        return str(exc)
    if isinstance(exc, OSError):
        return _os_error_line(exc)
    if isinstance(exc, MemoryError):
        return f"out of memory ({exc or 'an array larger than this machine holds'}); {HINT}"
    text = " ".join(str(exc).split()) or "no message"
    return f"unexpected {type(exc).__name__}: {text}; {HINT}"


def _os_error_line(exc: OSError) -> str:
    where = exc.filename if exc.filename is not None else "?"
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno == errno.ENOSPC:
        return f"{where}: no space left on device; free space, then re-run (the stage resumes)"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{where}: not writable ({reason})"
    return f"{where}: {reason}"


class _Guarded:
    """Mixin: strip ``--debug`` from the arguments and turn errors into one line."""

    debug_traceback = False

    def main(self, args: Sequence[str] | None = None, *a: Any, **kw: Any) -> Any:
        arguments = list(sys.argv[1:] if args is None else args)
        self.debug_traceback = DEBUG_FLAG in arguments or bool(os.environ.get(DEBUG_ENV))
        arguments = [arg for arg in arguments if arg != DEBUG_FLAG]
        return super().main(arguments, *a, **kw)  # type: ignore[misc]

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)  # type: ignore[misc]
        except _PASS_THROUGH:
            raise
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:
            root = ctx.find_root().command
            if getattr(root, "debug_traceback", False):
                raise
            raise click.ClickException(one_line_error(exc)) from exc


class GuardedCommand(_Guarded, click.Command):
    """A ``click.Command`` whose failures are one line (see the module docstring)."""


class GuardedGroup(_Guarded, click.Group):
    """A ``click.Group`` whose subcommands' failures are one line."""


class LazyGroup(GuardedGroup):
    """A guarded group whose subcommands are imported on first use, so ``--help`` stays fast.

    ``lazy_commands`` maps a command name to ``"module:attribute"``.
    """

    def __init__(self, *args: Any, lazy_commands: Mapping[str, str], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lazy_commands = dict(lazy_commands)

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(self.lazy_commands)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.lazy_commands:
            return None
        module_name, attribute = self.lazy_commands[cmd_name].split(":")
        command: click.Command = getattr(importlib.import_module(module_name), attribute)
        return command


def settings(factory: Callable[P, T], /, *args: P.args, **kwargs: P.kwargs) -> T:
    """A command's settings from its options: ``factory(*args, **kwargs)``, usually a frozen
    config validated in ``__post_init__``; its ``ValueError`` is a usage error (exit 2, the
    message after the usage line), as a bad option value is."""
    try:
        return factory(*args, **kwargs)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc


class HorizonType(click.ParamType):
    """``--T``: a plan horizon ``3``, a range ``3-6`` or a list ``3,5``, each in ``HORIZONS``.

    Converts to a tuple of horizons; ``single=True`` (``clad-train``: a run is one model at one
    horizon) accepts exactly one and converts to an int. ``horizons_of`` merges a repeated option.
    """

    def __init__(self, single: bool = False) -> None:
        self.single = single
        self.name = "T" if single else "T|A-B|A,B"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> int | tuple[int, ...]:
        if isinstance(value, int | tuple):  # a default, already converted
            return value
        text = str(value).strip()
        try:
            horizons = parse_horizons(text)
        except ValueError as exc:
            self.fail(str(exc), param, ctx)
        if not self.single:
            return horizons
        if len(horizons) != 1 or not text.isdigit():
            self.fail(f"{text!r}: give one horizon T (a run trains one horizon)", param, ctx)
        return horizons[0]


def parse_horizons(text: str) -> tuple[int, ...]:
    """``"3"``, ``"3-6"``, ``"3,5"`` -> sorted horizons; ValueError names what is wrong."""
    horizons: set[int] = set()
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        if not _digits(low) or (dash and not _digits(high)):
            raise ValueError(f"{text!r} is not a horizon: expected T, a range A-B or a list A,B")
        first, last = int(low), int(high or low)
        if last < first:
            raise ValueError(f"{part.strip()!r} is an empty range")
        for end in (first, last):  # HORIZONS is contiguous: its ends bound the whole range
            if end not in HORIZONS:
                raise ValueError(horizon_message(end))
        horizons.update(range(first, last + 1))
    return tuple(sorted(horizons))


def _digits(text: str) -> bool:
    return text.isascii() and text.isdigit()


def horizons_of(values: Sequence[tuple[int, ...]]) -> tuple[int, ...]:
    """The sorted horizons of a repeated ``--T`` (``--T 3-4 --T 6`` -> ``(3, 4, 6)``)."""
    return tuple(sorted({h for group in values for h in group}))
