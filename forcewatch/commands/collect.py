"""`forcewatch collect`: simulate wiping episodes (a scenario or a suite) into MCAP files."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import INTERRUPTED_EXIT, ExecutorOption, user_errors


def collect(
    out: Annotated[
        Path | None,
        typer.Option(help="Folder for <episode>.mcap files and manifest.json (required)."),
    ] = None,
    scenario: Annotated[
        str | None,
        typer.Option(help="One scenario, e.g. flat, slope, collision (see --list)."),
    ] = None,
    suite: Annotated[
        str | None,
        typer.Option(help="A suite of scenarios: train, eval, events, ... (see --list)."),
    ] = None,
    episodes: Annotated[int, typer.Option(help="Number of episodes.", min=1)] = 1,
    seed: Annotated[int, typer.Option(help="Seed of the first episode (then seed + 1, ...).")] = 0,
    duration: Annotated[float, typer.Option(help="Episode duration in seconds.")] = 12.0,
    jobs: Annotated[int, typer.Option(help="Worker processes; 0: one per core.", min=0)] = 0,
    detector: Annotated[
        str,
        typer.Option(
            help="none: stiff controller (training data); limit: closed loop with the "
            "model-free force-limit detector (shows the mode machine)."
        ),
    ] = "none",
    executor: ExecutorOption = "local",
    list_scenarios: Annotated[
        bool, typer.Option("--list", help="List scenarios and suites, then exit.")
    ] = False,
) -> None:
    """Run --scenario or --suite for --episodes episodes at 1 kHz; write MCAP and a manifest."""
    with user_errors():
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        from pipeline.executor import executor_scope
        from sim_collect.collect import CollectInterrupted, EpisodeJob
        from sim_collect.collect import collect as run_collect
        from sim_collect.errors import ScenarioError
        from sim_collect.scenarios import SCENARIOS, SUITES, suite_episodes

        if list_scenarios:
            typer.echo("scenarios: " + ", ".join(SCENARIOS))
            for name, members in SUITES.items():
                typer.echo(f"suite {name}: " + ", ".join(members))
            return
        if out is None:
            raise ScenarioError("--out DIR is required")
        if (scenario is None) == (suite is None):
            raise ScenarioError("give exactly one of --scenario NAME or --suite NAME")
        if scenario is not None:
            if scenario not in SCENARIOS:
                raise ScenarioError(
                    f"scenario {scenario!r} is unknown (have: {', '.join(SCENARIOS)})"
                )
            pairs = [(scenario, seed + i) for i in range(episodes)]
        else:
            assert suite is not None
            pairs = suite_episodes(suite, episodes, seed)
        if not duration >= 1.0:
            raise ScenarioError(f"--duration {duration} s is too short (at least 1 s)")
        from sim_collect.collect import DETECTORS

        if detector not in DETECTORS:
            raise ScenarioError(f"detector {detector!r} is unknown (have: {', '.join(DETECTORS)})")
        job_list = [EpisodeJob(name, s, duration, detector) for name, s in pairs]
        workers = jobs or os.cpu_count() or 1
        info = {
            "suite": suite,
            "scenario": scenario,
            "seed": seed,
            "duration_s": duration,
            "detector": detector,
        }
        workers = min(workers, len(job_list))
        with (
            executor_scope(executor, workers) as pool,
            Progress(
                TextColumn("collect"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.description}"),
            ) as bar,
        ):
            task = bar.add_task("", total=len(job_list))

            def done(entry: dict[str, object]) -> None:
                bar.update(task, advance=1, description=str(entry["file"]))

            try:
                manifest = run_collect(
                    job_list, out, workers=workers, info=info, on_done=done, executor=pool
                )
            except CollectInterrupted as stop:
                bar.stop()
                typer.echo(
                    f"interrupted: kept {stop.kept} of {stop.requested} episodes (finished ones, "
                    f"listed in manifest.json) in {stop.folder}",
                    err=True,
                )
                raise typer.Exit(code=INTERRUPTED_EXIT) from None
        typer.echo(f"wrote {len(job_list)} episodes and {manifest}")


def register(app: typer.Typer) -> None:
    """Add the `collect` verb."""
    app.command("collect")(collect)
