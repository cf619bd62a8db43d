"""`forcewatch export`: mixture.json -> detector bundle (ONNX, TorchScript, bundle.json)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer

from forcewatch.commands._common import user_errors


def export(
    mixture: Annotated[Path, typer.Argument(help="mixture.json written by `forcewatch train`.")],
    out: Annotated[Path, typer.Option(help="Bundle folder to write (replaced as a whole).")],
    data: Annotated[
        Path | None,
        typer.Option(help="Window dataset for the parity check (default: the first member's)."),
    ] = None,
    score_steps: Annotated[
        int | None,
        typer.Option(
            help="Score the newest K steps of each window instead of all L (faster onsets)."
        ),
    ] = None,
    gru: Annotated[
        Literal["shared", "per_member"],
        typer.Option(
            help="per_member: one GRU per member, head and density fused (faster for 48-unit "
            "members); shared: members of equal depth share one block-diagonal GRU per layer."
        ),
    ] = "per_member",
) -> None:
    """Export the mixture as one ONNX graph plus TorchScript, check parity, write bundle.json."""
    with user_errors():
        import torch
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        from export.builder.build import EXPORT_STEPS, export_bundle

        torch.set_num_threads(1)
        with Progress(
            TextColumn("export"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.description}"),
            transient=True,
        ) as bar:
            task = bar.add_task("", total=len(EXPORT_STEPS))

            def step(i: int, name: str) -> None:
                bar.update(task, completed=i, description=name)

            manifest = export_bundle(
                mixture, out, data_dir=data, score_steps=score_steps, gru=gru, on_step=step
            )
        facts = manifest["export"]
        parity = manifest["parity"]
        typer.echo(
            f"exporter: {facts['exporter']} (opset {facts['opset']}, "
            f"{facts['gru_nodes']} GRU nodes with linear_before_reset=1)"
        )
        score_graph = facts["score_graph"]
        typer.echo(
            f"fused graph: GRU groups {facts['fused']['gru_groups']}; score graph "
            f"{score_graph['nodes']} nodes, {score_graph['gru_nodes']} GRU"
        )
        command = manifest["inputs"].get("command")
        if command is not None:
            names = ", ".join(c["name"] for c in command["channels"])
            typer.echo(f"inputs: velocity, force and command ({names})")
        for name, entry in parity["files"].items():
            worst = max(b["max_abs_diff"] for b in entry["batches"].values())
            typer.echo(
                f"parity {name}: max |score diff| {worst:.2e} nat on batches 1/2/8, "
                f"{entry['validation_max_abs_diff']:.2e} on "
                f"{parity['validation_windows']} validation windows, "
                f"decision mismatches {sum(d['mismatches'] for d in entry['decisions'])}"
            )
        typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    """Add the `export` verb."""
    app.command("export")(export)
