"""Helpers shared by the verbs: turn a ForcewatchError into one line on stderr and exit 1."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import typer

from forcewatch.errors import ForcewatchError

T = TypeVar("T")


@contextmanager
def user_errors() -> Iterator[None]:
    """Report a ForcewatchError as `error: <message>` and exit with status 1."""
    try:
        yield
    except ForcewatchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None


def run_reporting_errors(fn: Callable[[], T]) -> T:
    """Call fn inside `user_errors`."""
    with user_errors():
        return fn()
    raise AssertionError("unreachable")  # pragma: no cover
