"""`forcewatch train`: fit a Bi-GRU mixture density model, or add a member to a mixture."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import INTERRUPTED_EXIT, user_errors

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "training" / "configs" / "default.yaml"


def train(
    data: Annotated[Path, typer.Option(help="Window dataset folder (holds info.json).")],
    config: Annotated[Path, typer.Option(help="Training config YAML.")] = DEFAULT_CONFIG,
    out: Annotated[
        Path | None,
        typer.Option(
            help="Output folder for a new mixture (mixture.json, member-000/); replaced as a whole."
        ),
    ] = None,
    add_to: Annotated[
        Path | None,
        typer.Option(
            help="mixture.json to extend: train one more member on --data, keep the others."
        ),
    ] = None,
    weight: Annotated[
        float | None,
        typer.Option(
            help="With --add-to: the new member's weight in (0, 1); default: weights by data share."
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(help="Lightning checkpoint to resume from (loaded with weights_only=True)."),
    ] = None,
    overrides: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="SECTION.KEY=VALUE",
            help="Override one config value, typed like the field (repeatable), e.g. "
            "--set trainer.max_epochs=3 --set model.hidden_size=64.",
        ),
    ] = None,
) -> None:
    """Train on a window dataset and print validation NLL and 3-sigma coverage."""
    with user_errors():
        from training.config import load_config
        from training.errors import ConfigError, TrainingInterrupted
        from training.evaluate import format_report
        from training.train_run import add_member, train_new_mixture

        if (out is None) == (add_to is None):
            raise ConfigError("give exactly one of --out (new mixture) or --add-to (mixture.json)")
        if weight is not None and add_to is None:
            raise ConfigError("--weight only applies with --add-to")
        cfg = load_config(config, overrides or ())
        try:
            if add_to is not None:
                report = add_member(add_to, cfg, data, weight=weight, resume=resume)
                where = add_to
            else:
                assert out is not None
                report = train_new_mixture(cfg, data, out, resume=resume)
                where = out / "mixture.json"
        except TrainingInterrupted as stop:
            if stop.checkpoint is None:
                typer.echo("interrupted before the first checkpoint; nothing to resume", err=True)
            else:
                args = ["forcewatch", "train", "--config", str(config), "--data", str(data)]
                args += ["--out", str(out)] if out is not None else ["--add-to", str(add_to)]
                args += ["--weight", str(weight)] if weight is not None else []
                for item in overrides or ():
                    args += ["--set", item]
                args += ["--resume", str(stop.checkpoint)]
                typer.echo(f"interrupted; resume with: {shlex.join(args)}", err=True)
            raise typer.Exit(code=INTERRUPTED_EXIT) from None
        if report is None:  # not global rank zero under DDP
            return
        typer.echo(format_report(report))
        typer.echo(f"wrote {where}")


def register(app: typer.Typer) -> None:
    """Add the `train` verb."""
    app.command("train")(train)
