"""`forcewatch info`: topics, types, counts, rates, time span and readability of one log."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from forcewatch.commands._common import user_errors

if TYPE_CHECKING:
    from pipeline.log_info import LogSummary


def _when(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    stamp = datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")
    return f"{stamp} UTC ({t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d})"


def format_summary(summary: LogSummary) -> list[str]:
    """The text report: a header like `ros2 bag info`, then one line per topic."""
    duration = "-" if summary.duration_s is None else f"{summary.duration_s:.3f} s"
    table = summary.format in ("csv", "parquet")
    counts = [t.messages or 0 for t in summary.topics]
    total = max(counts, default=0) if table else sum(counts)
    lines = [
        f"path:      {summary.path}",
        f"format:    {summary.format}",
        f"duration:  {duration}",
        f"start:     {_when(summary.start_ns)}",
        f"end:       {_when(summary.end_ns)}",
        f"{'rows' if table else 'messages'}:{' ' * (6 if table else 2)}{total}",
    ]
    if summary.metadata:
        lines.append(f"metadata:  {', '.join(summary.metadata)}")
    kind = "columns" if table else "topics"
    lines.append(f"{kind}:    {len(summary.topics)}")
    width = max((len(t.topic) for t in summary.topics), default=0)
    type_width = max((len(t.type) for t in summary.topics), default=0)
    for t in summary.topics:
        count = "?" if t.messages is None else str(t.messages)
        rate = "-" if t.rate_hz is None else f"{t.rate_hz:.1f} Hz"
        state = {True: "readable", False: "NOT readable", None: "not checked"}[t.readable]
        uses = f" [{', '.join(t.channels)}]" if t.channels else ""
        why = f": {t.reason}" if t.reason else ""
        lines.append(
            f"  {t.topic or '(table)':<{width}}  {t.type:<{type_width}}  {count:>8} msgs  "
            f"{rate:>10}  {state}{uses}{why}"
        )
    return lines


def info(
    path: Annotated[
        Path, typer.Argument(help="Log: .mcap, .bag, ROS2 bag folder or .db3, .csv, .parquet.")
    ],
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the summary as JSON instead of text.")
    ] = False,
    recipe: Annotated[
        Path | None,
        typer.Option(
            help="Dataset recipe: read the topics it maps with its fields and stamps, and name "
            "the channels each gives."
        ),
    ] = None,
) -> None:
    """Show topics, types, message counts, rates, time span and whether each topic reads."""
    with user_errors():
        from pipeline.log_info import summarize_log
        from pipeline.recipe import load_recipe

        summary = summarize_log(path, load_recipe(recipe) if recipe is not None else None)
        if json_out:
            typer.echo(json.dumps(summary.to_json(), indent=2))
        else:
            for line in format_summary(summary):
                typer.echo(line)


def register(app: typer.Typer) -> None:
    """Add the `info` verb."""
    app.command("info")(info)
