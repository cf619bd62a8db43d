"""`forcewatch dataset`: build a window dataset from a recipe (ingest, align, window)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import ExecutorOption, user_errors


def dataset(
    recipe: Annotated[Path, typer.Argument(help="Dataset recipe YAML (see datasets/README.md).")],
    out: Annotated[Path, typer.Option(help="Dataset folder to write; replaced atomically.")],
    jobs: Annotated[
        int, typer.Option(help="Worker processes ingesting files in parallel; 0: one per core.")
    ] = 0,
    cache: Annotated[
        Path | None,
        typer.Option(
            help="Folder of ingested episodes reused by later runs "
            "(default: <out>/../.cache/canonical)."
        ),
    ] = None,
    executor: ExecutorOption = "local",
) -> None:
    """Ingest the recipe's sources and write a window dataset with info.json at --out."""
    with user_errors():
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        from pipeline.build import build_dataset, default_jobs
        from pipeline.executor import executor_scope

        workers = jobs or default_jobs()
        with (
            executor_scope(executor, workers) as pool,
            Progress(
                TextColumn("ingest"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.description}"),
                transient=True,
            ) as bar,
        ):
            task = bar.add_task("", total=None)

            def progress(done: int, total: int, name: str, reused: bool) -> None:
                bar.update(
                    task,
                    completed=done,
                    total=total,
                    description=f"{name}{' (cached)' if reused else ''}",
                )

            summary = build_dataset(
                recipe, out, jobs=workers, cache_dir=cache, progress=progress, executor=pool
            )
        q = summary.quality
        for split, n in summary.episodes.items():
            typer.echo(f"{split}: {n} episodes, {summary.windows[split]} windows")
        typer.echo(
            f"sources: {summary.sources} ({summary.reused} reused from cache); "
            f"duplicates dropped {q['duplicates_dropped']}, reordered {q['reordered']}, "
            f"gaps split {q['gaps_split']}, short segments dropped "
            f"{q['short_segments_dropped']}, events outside segments "
            f"{q['events_outside_segments']}"
        )
        for warning in q["warnings"]:
            typer.echo(f"warning: {warning}", err=True)
        typer.echo(f"wrote {summary.out / 'info.json'}")


def register(app: typer.Typer) -> None:
    """Add the `dataset` verb."""
    app.command("dataset")(dataset)
