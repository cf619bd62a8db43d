"""`forcewatch demo`: closed-loop episodes with events, the controller driven by the bundle."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import user_errors


def demo(
    bundle: Annotated[Path, typer.Argument(help="Calibrated bundle folder.")],
    out: Annotated[Path, typer.Option(help="Folder for plots and summary.json.")] = Path(
        "build/reports/demo"
    ),
    scenarios: Annotated[
        str, typer.Option(help="Comma-separated scenarios to run.")
    ] = "collision,dragging,contact_loss,flat",
    duration: Annotated[float, typer.Option(help="Episode length [s].")] = 10.0,
    seed: Annotated[int, typer.Option(help="Seed of the first episode.")] = 7,
) -> None:
    """Run the reference controller with DetectorRuntime; plot force, score, mode, stiffness."""
    with user_errors():
        from export.demo import run_demo

        names = [s.strip() for s in scenarios.split(",") if s.strip()]
        summary = run_demo(bundle, out, scenarios=names, duration_s=duration, seed=seed)
        for ep in summary["episodes"]:
            if "error" in ep:
                typer.echo(f"{ep['episode']}: simulation failed ({ep['error']})")
                continue
            lat = "-" if ep["latency_ms"] is None else f"{ep['latency_ms']:.0f} ms"
            typer.echo(
                f"{ep['episode']}: events {len(ep['events'])}, ADAPTIVE after onset "
                f"{'yes' if ep['detected'] else 'no'} (latency {lat}), false alarms "
                f"{ep['false_alarms']}, min stiffness {ep['min_stiffness_scale']:.2f}, "
                f"final mode {ep['final_mode']}"
            )
            typer.echo(f"  plot {ep['plot']}")
        typer.echo(f"wrote {Path(out) / 'summary.json'}")


def register(app: typer.Typer) -> None:
    """Add the `demo` verb."""
    app.command("demo")(demo)
