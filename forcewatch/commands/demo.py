"""`forcewatch demo`: closed-loop episodes with events, the controller driven by the bundle."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import JobsOption, user_errors


def demo(
    bundle: Annotated[Path, typer.Argument(help="Calibrated bundle folder.")],
    out: Annotated[Path, typer.Option(help="Folder for plots and summary.json.")] = Path(
        "build/reports/demo"
    ),
    scenarios: Annotated[
        str, typer.Option(help="Comma-separated scenarios, cycled over the episodes.")
    ] = "collision,blocking,dragging,contact_loss,flat",
    duration: Annotated[float, typer.Option(help="Episode length \\[s].")] = 10.0,
    seed: Annotated[int, typer.Option(help="Seed of the first episode (then seed + 1, ...).")] = 7,
    episodes: Annotated[
        int | None,
        typer.Option(help="Number of episodes (scenarios cycled); default one per scenario."),
    ] = None,
    event_start: Annotated[
        float | None,
        typer.Option(
            help="Event onset \\[s] in every episode; default: the scenario's random one."
        ),
    ] = None,
    record: Annotated[
        Path | None,
        typer.Option(
            help="Also write each episode as MCAP into this folder (stuck/, not_stuck/) "
            "with manifest.json listing the stuck verdicts."
        ),
    ] = None,
    grace: Annotated[
        float | None,
        typer.Option(
            help="Stuck if out of NORMAL later than this after the event ended \\[s]; "
            "default 1/beta + 1 s."
        ),
    ] = None,
    plots: Annotated[bool, typer.Option(help="Draw one plot per episode.")] = True,
    jobs: JobsOption = 1,
) -> None:
    """Run the reference controller with DetectorRuntime; plot force, score, mode, stiffness."""
    with user_errors():
        from sim_collect.closed_loop.demo import run_demo

        names = [s.strip() for s in scenarios.split(",") if s.strip()]
        summary = run_demo(
            bundle,
            out,
            scenarios=names,
            duration_s=duration,
            seed=seed,
            episodes=episodes,
            event_start_s=event_start,
            record_dir=record,
            grace_s=grace,
            plots=plots,
            jobs=jobs if jobs > 0 else (os.cpu_count() or 1),
        )
        for ep in summary["episodes"]:
            if "error" in ep:
                typer.echo(f"{ep['episode']}: simulation failed ({ep['error']})")
                continue
            lat = "-" if ep["latency_ms"] is None else f"{ep['latency_ms']:.0f} ms"
            typer.echo(
                f"{ep['episode']}: events {len(ep['events'])}, ADAPTIVE after onset "
                f"{'yes' if ep['detected'] else 'no'} (latency {lat}), false alarms "
                f"{ep['false_alarms']}, min stiffness {ep['min_stiffness_scale']:.2f}, "
                f"final mode {ep['final_mode']}, "
                f"{'STUCK' if ep['stuck'] else 'not stuck'} ({ep['stuck_check']['reason']})"
            )
            for v in ep.get("event_results", []):
                lat = "-" if v["latency_ms"] is None else f"{v['latency_ms']:.0f} ms"
                back = "-" if v["back_s"] is None else f"{v['back_s']:.2f} s"
                judged = (
                    "not judgeable"
                    if not v["judgeable"]
                    else ("back in NORMAL in time" if v["back_to_normal"] else "NOT back in time")
                )
                typer.echo(
                    f"  {v['kind']} at {v['start_s']:.2f} s: detected "
                    f"{'yes' if v['detected'] else 'no'} ({lat}), {v['adaptive_entries']} "
                    f"ADAPTIVE entries, NORMAL {back} after the release, {judged}"
                )
            for key in ("plot", "fig7"):
                if key in ep:
                    typer.echo(f"  {key} {ep[key]}")
        c = summary["counts"]
        typer.echo(
            f"{c['episodes']} episodes ({c['failed']} failed): {c['with_events']} with events, "
            f"{c['detected']} detected, {c['back_to_normal']} back to NORMAL, "
            f"{c['stuck']} stuck of {c['judgeable']} judgeable, {c['false_alarms']} false alarms"
        )
        typer.echo(
            f"{c['events']} events: {c['events_detected']} detected, "
            f"{c['events_back_to_normal']}/{c['events_judgeable']} judgeable back in NORMAL "
            f"within the grace, {c['adaptive_entries_per_event']:.2f} ADAPTIVE entries per "
            f"event, chatter {c['chatter']} ({c['chatter_after_release']} after the release), "
            f"{c['outside_entries']} entries outside events"
        )
        if "recording" in summary:
            typer.echo(f"wrote {summary['recording']}")
        typer.echo(f"wrote {Path(out) / 'summary.json'}")


def register(app: typer.Typer) -> None:
    """Add the `demo` verb."""
    app.command("demo")(demo)
