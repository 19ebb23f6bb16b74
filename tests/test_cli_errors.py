"""The shared CLI boundary: one line for every failure, the traceback only with --debug."""

from __future__ import annotations

import errno

import click
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from schemas import InputError
from schemas.cli import GuardedCommand, one_line_error


def _failing(exc: BaseException) -> click.Command:
    @click.command(cls=GuardedCommand)
    def command() -> None:
        raise exc

    return command


@pytest.mark.parametrize(
    ("exc", "expected"),
    [
        (InputError("a.csv", "not a number", field="start"), "a.csv [start]: not a number"),
        (OSError(errno.EROFS, "Read-only file system", "s.zarr"), "s.zarr: not writable"),
        (OSError(errno.ENOSPC, "No space left", "s.zarr/x"), "no space left on device"),
        (MemoryError(), "out of memory"),
        (ZeroDivisionError("division by zero"), "unexpected ZeroDivisionError"),
    ],
)
def test_failures_are_one_line(exc: BaseException, expected: str) -> None:
    result = CliRunner().invoke(_failing(exc), [])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0]
    assert "Traceback" not in result.output


def test_debug_anywhere_gives_the_traceback() -> None:
    result = CliRunner().invoke(_failing(ZeroDivisionError("x")), ["--debug"])
    assert isinstance(result.exception, ZeroDivisionError)


def test_unexpected_error_names_the_debug_flag() -> None:
    assert "--debug" in one_line_error(KeyError("steps"))


def test_clad_data_accepts_short_help() -> None:
    result = CliRunner().invoke(main, ["-h"])
    assert result.exit_code == 0 and "ingest" in result.output
