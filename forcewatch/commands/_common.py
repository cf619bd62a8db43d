"""Helpers shared by the verbs: turn a ForcewatchError into one line on stderr and exit 1."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from forcewatch.base.errors import ForcewatchError

# Options of the verbs that feed episodes to the runtime (calibrate, evaluate, plot).
RecipeOption = Annotated[
    Path | None,
    typer.Option(
        help="Dataset recipe that maps the episodes' topics to channels (default: the recipe "
        "the bundle's dataset was built from)."
    ),
]
FeedRateOption = Annotated[
    float | None,
    typer.Option(
        help="Rate at which episodes are fed to the runtime \\[Hz] (default: 1000 for MCAP/bag "
        "logs with a measured twist; the bundle's rate for CSV/Parquet tables and pose-derived "
        "velocity, so the runtime gets exactly the dataset's preprocessing; a canonical "
        "episode's own rate)."
    ),
]
CacheOption = Annotated[
    Path | None,
    typer.Option(help="Folder to keep decoded episodes in, for later runs on the same files."),
]
JobsOption = Annotated[int, typer.Option(help="Worker processes (0: one per CPU).")]
# Where the per-file tasks of collect, dataset and evaluate run (pipeline.executor).
ExecutorOption = Annotated[
    str,
    typer.Option(
        help="local: this machine's process pool; ray: one Ray task per file on the cluster at "
        "RAY_ADDRESS, else on a local Ray instance with --jobs CPUs (pip install '.\\[ray]'; "
        "files and --out on storage every machine sees)."
    ),
]


INTERRUPTED_EXIT = 130
"""Exit status after Ctrl-C (128 + SIGINT), as shells report it."""


def recipe_for(bundle: Path, recipe: Path | None) -> Path:
    """The recipe given, else the one calibration.json records, else the one the bundle's
    dataset was built from; ForcewatchError (one line) when none is found."""
    if recipe is not None:
        return recipe
    from export.errors import BundleError
    from export.runtime.bundle import load_bundle
    from export.runtime.provenance import bundle_recipe

    found = bundle_recipe(load_bundle(bundle))
    if found is None:
        raise BundleError(
            f"{bundle}: neither calibration.json nor the bundle's dataset names a recipe that "
            "is still there; pass --recipe"
        )
    return found


@contextmanager
def user_errors() -> Iterator[None]:
    """Report a ForcewatchError as `error: <message>` and exit with status 1; Ctrl-C: 130."""
    try:
        yield
    except ForcewatchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(code=INTERRUPTED_EXIT) from None


@contextmanager
def episode_progress(label: str) -> Iterator[Callable[[Any, int, int], None]]:
    """A progress bar over scored episodes; yields `done(episode, n_done, total)` to call.

    Once every episode is scored the bar says so and keeps spinning while the verb finishes
    (thresholds, tables, plots), so a long tail does not look like a hang.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn

    with Progress(
        SpinnerColumn(),
        TextColumn(label),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
    ) as bar:
        task = bar.add_task("scoring episodes", total=None)

        def done(episode: Any, n_done: int, total: int) -> None:
            last = n_done >= total
            text = "all scored; finishing (thresholds, reports)" if last else str(episode.name)
            bar.update(task, completed=n_done, total=total, description=text)

        yield done
