"""`forcewatch adapt`: the incremental-mixture loop's checks and reports (`make adapt`).

Four sub-verbs, all on files the earlier verbs wrote (no simulation, no torch):
`check` (the old members are byte-identical in the grown mixture), `compare` (1 vs M members
in closed loop on the same seeds), `share` (each member's likelihood share on dataset windows,
with ONNX Runtime) and `show` (print a comparison).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import user_errors

app = typer.Typer(
    name="adapt",
    help="Check and compare the incremental mixture (the paper's Fig. 4 loop).",
    no_args_is_help=True,
)


@app.command("check")
def check(
    old: Annotated[Path, typer.Argument(help="mixture.json before the member was added.")],
    new: Annotated[Path, typer.Argument(help="mixture.json after `train --add-to`.")],
) -> None:
    """Fail unless every old member's files are byte-identical in the new mixture."""
    with user_errors():
        from forcewatch.incremental import check_members_unchanged

        for c in check_members_unchanged(old, new):
            typer.echo(f"unchanged {c['member']}/{c['file']} sha256 {c['sha256']}")


@app.command("compare")
def compare(
    recording: Annotated[
        Path, typer.Argument(help="manifest.json of the recording that trained the new member.")
    ],
    runs: Annotated[
        list[str],
        typer.Argument(help="BUNDLE DEMO_DIR pairs: each bundle and its `demo` folder."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Comparison JSON to write.")],
) -> None:
    """Compare bundles run in closed loop on the same episodes: recovery, stuck, latency."""
    with user_errors():
        from forcewatch.base.files import atomic_write_json
        from forcewatch.incremental import compare as compare_runs

        if len(runs) < 2 or len(runs) % 2:
            raise typer.BadParameter(
                f"needs BUNDLE DEMO_DIR pairs, got {len(runs)} path(s)", param_hint="RUNS"
            )
        pairs = [(Path(runs[i]), Path(runs[i + 1])) for i in range(0, len(runs), 2)]
        comparison = compare_runs(recording, pairs)
        atomic_write_json(out, comparison)
        typer.echo(f"wrote {out} (print it with `forcewatch adapt show`)")


@app.command("share")
def share(
    bundle: Annotated[Path, typer.Argument(help="Bundle folder with two or more members.")],
    datasets: Annotated[
        list[str],
        typer.Argument(help="Window datasets as DATASET[:SPLIT] (split default: val)."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Share JSON to write.")],
) -> None:
    """Each member's likelihood share on the windows of each dataset split."""
    with user_errors():
        from forcewatch.base.files import atomic_write_json
        from forcewatch.incremental import member_share, share_lines

        shares = []
        for spec in datasets:
            path, _, split = spec.partition(":")
            shares.append(member_share(bundle, Path(path), split or "val"))
        atomic_write_json(out, {"shares": shares})
        for line in share_lines(shares):
            typer.echo(line)
        typer.echo(f"wrote {out}")


@app.command("show")
def show(
    comparison: Annotated[Path, typer.Argument(help="JSON written by `adapt compare`.")],
    share_json: Annotated[
        Path | None, typer.Option("--share", help="JSON written by `adapt share`.")
    ] = None,
) -> None:
    """Print a comparison (and member shares) side by side."""
    with user_errors():
        from export.runtime.bundle import read_json
        from forcewatch.incremental import report_lines, share_lines

        for line in report_lines(read_json(comparison, "adapt comparison")):
            typer.echo(line)
        if share_json is not None:
            for line in share_lines(read_json(share_json, "member shares")["shares"]):
                typer.echo(line)


def register(root: typer.Typer) -> None:
    """Add the `adapt` verb group."""
    root.add_typer(app)
