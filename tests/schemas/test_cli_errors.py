"""The shared CLI boundary: one line for every failure, the traceback only with --debug."""

from __future__ import annotations

import errno
import re

import click
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from schemas import CladDataError, ConfigError, InputError
from schemas.cli import (
    GuardedCommand,
    HorizonType,
    horizons_of,
    one_line_error,
    parse_horizons,
    settings,
)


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


def test_debug_gives_the_traceback_of_a_data_error_too() -> None:
    result = CliRunner().invoke(_failing(InputError("a.csv", "bad")), ["--debug"])
    assert isinstance(result.exception, InputError)


def test_a_config_error_is_a_data_error_and_still_a_value_error() -> None:
    error = ConfigError("train.lr: must be > 0, got 0")
    assert isinstance(error, CladDataError) and isinstance(error, ValueError)
    result = CliRunner().invoke(_failing(error), [])
    assert result.exit_code == 1
    assert result.output == "Error: train.lr: must be > 0, got 0\n"


def test_settings_that_fail_their_validation_are_a_usage_error() -> None:
    def refuse(seeds: int) -> int:
        raise ValueError(f"seeds: need at least 1, got {seeds}")

    @click.command(cls=GuardedCommand)
    @click.option("--seeds", type=int, default=0)
    def command(seeds: int) -> None:
        settings(refuse, seeds)

    result = CliRunner().invoke(command, [])
    assert result.exit_code == 2 and result.output.startswith("Usage: ")
    assert result.output.endswith("Error: seeds: need at least 1, got 0\n")


def test_unexpected_error_names_the_debug_flag() -> None:
    assert "--debug" in one_line_error(KeyError("steps"))


def test_clad_data_accepts_short_help() -> None:
    result = CliRunner().invoke(main, ["-h"])
    assert result.exit_code == 0 and "ingest" in result.output


@pytest.mark.parametrize(
    ("text", "horizons"),
    [("3", (3,)), ("3-6", (3, 4, 5, 6)), ("5,3", (3, 5)), ("3-4, 6", (3, 4, 6))],
)
def test_horizons_parse_one_a_range_and_a_list(text, horizons):
    assert parse_horizons(text) == horizons


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("7", "horizon T=7 is not supported: the model plans T in 3..6"),
        ("2-4", "T=2 is not supported"),
        ("3-10000000000", "T=10000000000 is not supported"),  # refused before it is expanded
        ("5-3", "'5-3' is an empty range"),
        ("x", "'x' is not a horizon"),
        ("3-", "'3-' is not a horizon"),
        ("\u00b3", "is not a horizon"),  # a superscript digit: isdigit() but not a number here
    ],
)
def test_horizons_outside_the_supported_range_or_malformed_are_refused(text, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        parse_horizons(text)


def test_the_horizon_option_of_each_command():
    from clad.commands.evaluate import evaluate
    from clad.commands.train import train

    windows_args = ["windows", "--dataset", "toy", "--setting", "kepp"]
    windows = CliRunner().invoke(main, [*windows_args, "--T", "3-4", "--T", "9"])
    assert windows.exit_code == 2 and "T=9 is not supported" in windows.output
    evaluated = CliRunner().invoke(evaluate, ["--T", "3,7"])
    assert evaluated.exit_code == 2 and "T=7 is not supported" in evaluated.output
    trained = CliRunner().invoke(train, ["--dataset", "toy", "--T", "3,4"])
    assert trained.exit_code == 2 and "give one horizon T" in trained.output
    assert HorizonType(single=True).convert("4", None, None) == 4
    assert horizons_of([(3, 4), (6,), (4,)]) == (3, 4, 6)
