"""`forcewatch report`: the short summary `make all` ends with (reads JSON only)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import user_errors


def report(
    bundle: Annotated[Path, typer.Argument(help="Calibrated bundle folder.")],
    demo: Annotated[Path, typer.Argument(help="Folder `forcewatch demo` wrote.")],
    evaluate: Annotated[
        list[Path] | None,
        typer.Option(help="JSON of `forcewatch evaluate --json` to add (repeatable)."),
    ] = None,
    adapt: Annotated[
        Path | None, typer.Option(help="Comparison JSON of `forcewatch adapt compare`.")
    ] = None,
    share: Annotated[
        Path | None, typer.Option(help="Member shares JSON of `forcewatch adapt share`.")
    ] = None,
    sequence: Annotated[
        list[Path] | None,
        typer.Option(help="summary.json of a `demo --scenarios sequence` run (repeatable)."),
    ] = None,
    calibration_plots: Annotated[
        Path | None, typer.Option(help="Folder `calibrate --reports` drew its plots into.")
    ] = None,
) -> None:
    """Calibration figures, demo outcomes and plot paths, plus the reports given."""
    with user_errors():
        from forcewatch.summary import SummaryInputs, summary_lines

        inputs = SummaryInputs(
            evaluate=tuple(evaluate or ()),
            adapt=adapt,
            share=share,
            sequence=tuple(sequence or ()),
            calibration_plots=calibration_plots,
        )
        for line in summary_lines(bundle, demo, inputs):
            typer.echo(line)


def register(app: typer.Typer) -> None:
    """Add the `report` verb."""
    app.command("report")(report)
