"""`forcewatch plot`: plot episodes (MCAP) as force vs target, stiffness and mode, to a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import user_errors


def plot(
    episodes: Annotated[list[Path], typer.Argument(help="Episode MCAP files; one column each.")],
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
) -> None:
    """Plot the normal force against its target, the stiffness scale and the controller mode."""
    with user_errors():
        from sim_collect.plotting import plot_episodes, read_series

        series = [read_series(p) for p in episodes]
        path = plot_episodes(series, out)
        typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add the `plot` verb."""
    app.command("plot")(plot)
