"""`forcewatch plot`: episodes to PNG: simulator MCAPs as force vs target, stiffness and mode;
any log the recipe reads, through a bundle, as force with its predicted band, score and A."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import FeedRateOption, RecipeOption, recipe_for, user_errors


def plot(
    episodes: Annotated[
        list[str],
        typer.Argument(
            help="Episode files (with --bundle also folders or globs, any format the recipe "
            "reads); without --bundle simulator MCAPs, one column each."
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            help="PNG file to write (with --bundle and several episodes: OUT_<episode>.png each)."
        ),
    ],
    bundle: Annotated[
        Path | None,
        typer.Option(
            help="Bundle whose model draws the predicted force band and the score (and A "
            "with the threshold, when calibrated)."
        ),
    ] = None,
    recipe: RecipeOption = None,
    rate_hz: FeedRateOption = None,
) -> None:
    """Plot episodes: the controller's view, or with --bundle the detector's view."""
    with user_errors():
        if bundle is None:
            if recipe is not None or rate_hz is not None:
                from forcewatch.base.errors import ForcewatchError

                raise ForcewatchError(
                    "--recipe and --rate-hz need --bundle (its model draws the band)"
                )
            from sim_collect.plotting import plot_episodes, read_series

            series = [read_series(Path(p)) for p in episodes]
            path = plot_episodes(series, out)
            typer.echo(f"wrote {path}")
            return
        from export.calibration.calibration_run import plot_episode_file, resolve_episodes
        from pipeline.recipe import load_recipe

        rec = load_recipe(recipe_for(bundle, recipe))
        files = list(dict.fromkeys(p for spec in episodes for p in resolve_episodes(spec)))
        for f in files:
            target = out if len(files) == 1 else out.with_name(f"{out.stem}_{f.stem}{out.suffix}")
            path = plot_episode_file(bundle, f, rec, rate_hz, target)
            typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add the `plot` verb."""
    app.command("plot")(plot)
