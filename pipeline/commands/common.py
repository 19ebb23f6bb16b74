"""Options and error handling shared by the ``clad-data`` commands."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import click

from schemas import CladDataError
from schemas.layout import DEFAULT_STORE

store_option = click.option(
    "--store",
    "store_url",
    default=DEFAULT_STORE,
    show_default=True,
    help="Store directory or fsspec URL (file://, memory://, s3://).",
)


def user_errors(func: Callable[..., Any]) -> Callable[..., Any]:
    """Turn data errors into one-line ``ClickException``s (non-zero exit, no traceback)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except CladDataError as exc:
            raise click.ClickException(str(exc)) from exc

    return wrapper
