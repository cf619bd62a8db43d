"""`forcewatch evaluate`: judge a calibrated bundle on held-out episodes beside simple baselines."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import (
    CacheOption,
    ExecutorOption,
    FeedRateOption,
    JobsOption,
    RecipeOption,
    episode_progress,
    recipe_for,
    user_errors,
)


def evaluate(
    bundle: Annotated[Path, typer.Argument(help="Calibrated bundle folder.")],
    paths: Annotated[
        list[str],
        typer.Argument(help="Episode files, folders or globs to score (never tuned on)."),
    ],
    recipe: RecipeOption = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write the full report as JSON here.")
    ] = None,
    calibration_episodes: Annotated[
        list[str] | None,
        typer.Option(
            help="Normal episodes to set the baselines' thresholds on (default: the files "
            "the bundle's calibration.json records)."
        ),
    ] = None,
    rate_hz: FeedRateOption = None,
    cache: CacheOption = None,
    jobs: JobsOption = 0,
    executor: ExecutorOption = "local",
) -> None:
    """Score episodes with the deployed runtime and baselines; print tables per event kind."""
    with user_errors():
        from export.calibration.calibration_run import resolve_episodes
        from export.calibration.evaluate import (
            evaluate_bundle,
            format_tables,
            load_calibration,
        )
        from forcewatch.base.files import atomic_write_json
        from pipeline.executor import executor_scope

        load_calibration(bundle)  # fail before any work on an uncalibrated bundle
        files = list(dict.fromkeys(p for spec in paths for p in resolve_episodes(spec)))
        recipe = recipe_for(bundle, recipe)
        cal = (
            None
            if not calibration_episodes
            else list(dict.fromkeys(p for s in calibration_episodes for p in resolve_episodes(s)))
        )
        workers = jobs or os.cpu_count() or 1
        with executor_scope(executor, workers) as pool, episode_progress("evaluate") as done:
            result = evaluate_bundle(
                bundle,
                files,
                recipe=recipe,
                calibration_paths=cal,
                rate_hz=rate_hz,
                jobs=workers,
                on_done=done,
                cache_dir=cache,
                executor=pool,
            )
        for line in format_tables(result):
            typer.echo(line)
        if result["overlap_with_calibration"]:
            typer.echo(
                f"warning: {len(result['overlap_with_calibration'])} evaluated episodes are "
                "calibration episodes too; these figures are not on unseen data",
                err=True,
            )
        if "isolation_forest" not in result["detectors"]:
            typer.echo("note: isolation_forest skipped (pip install '.[baselines]')")
        if json_out is not None:
            atomic_write_json(json_out, result)
            typer.echo(f"wrote {json_out}")


def register(app: typer.Typer) -> None:
    """Add the `evaluate` verb."""
    app.command("evaluate")(evaluate)
