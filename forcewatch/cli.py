"""The `forcewatch` command: one typer app whose verbs live in `forcewatch.commands`.

Each module in `forcewatch/commands/` defines `register(app)`, adding one verb. Command modules
import nothing heavy at module level (no torch, no mujoco), so `forcewatch --help` is instant.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from collections.abc import Sequence
from typing import Annotated, Any

import typer
from typer._click.exceptions import ClickException  # typer vendors click and re-exports no base
from typer.core import TyperGroup

import forcewatch
from forcewatch import commands

# The verbs of DESIGN.md in pipeline order; modules not listed here come after them.
VERB_ORDER = (
    "collect",
    "info",
    "dataset",
    "train",
    "export",
    "calibrate",
    "evaluate",
    "demo",
    "adapt",
    "report",
    "plot",
    "bench",
)


class ForcewatchGroup(TyperGroup):
    """The root command: usage errors are one `error: ...` line, like every other error."""

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        """Run the command; with standalone_mode, report click's errors as `error:` lines."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        try:
            code = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except typer.Abort:
            typer.echo("interrupted", err=True)
            sys.exit(130)
        except ClickException as exc:  # usage errors: missing option, bad value, no such verb
            if type(exc).__name__ != "NoArgsIsHelpError":  # its help text is already shown
                ctx = getattr(exc, "ctx", None)
                hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
                message = " ".join(exc.format_message().split())
                typer.echo(f"error: {message}{hint}", err=True)
            sys.exit(exc.exit_code)
        sys.exit(code if isinstance(code, int) else 0)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"forcewatch {forcewatch.__version__}")
        raise typer.Exit()


def build_app() -> typer.Typer:
    """Create the typer app with every verb found in `forcewatch.commands`."""
    app = typer.Typer(
        name="forcewatch",
        cls=ForcewatchGroup,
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
