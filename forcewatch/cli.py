"""The `forcewatch` command: one typer app whose verbs live in `forcewatch.commands`.

Each module in `forcewatch/commands/` defines `register(app)`, adding one verb. Command modules
import nothing heavy at module level (no torch, no mujoco), so `forcewatch --help` is instant.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Annotated

import typer

import forcewatch
from forcewatch import commands

# The verbs of DESIGN.md in pipeline order; modules not listed here come after them.
VERB_ORDER = ("collect", "info", "dataset", "train", "export", "calibrate", "demo", "plot", "bench")


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"forcewatch {forcewatch.__version__}")
        raise typer.Exit()


def build_app() -> typer.Typer:
    """Create the typer app with every verb found in `forcewatch.commands`."""
    app = typer.Typer(
        name="forcewatch",
        help="Learn normal contact forces from robot logs and detect abnormal contact.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    names = [m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_")]
    rank = {name: i for i, name in enumerate(VERB_ORDER)}
    for name in sorted(names, key=lambda n: (rank.get(n, len(rank)), n)):
        module = importlib.import_module(f"forcewatch.commands.{name}")
        module.register(app)

    @app.callback()
    def _root(
        version: Annotated[
            bool,
            typer.Option(
                "--version",
                is_eager=True,
                callback=_print_version,
                help="Print the version and exit.",
            ),
        ] = False,
    ) -> None:
        """Learn normal contact forces from robot logs and detect abnormal contact."""

    return app


def main() -> None:
    """Entry point of the `forcewatch` console script."""
    build_app()()
