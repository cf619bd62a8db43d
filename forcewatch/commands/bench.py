"""`forcewatch bench`: run the benchmark scripts of a checkout (tests/bench/bench_*.py).

Each script prints its own figures and the ratios it measures side by side in one run; this
verb only finds them, runs them one after the other with this interpreter, and stops at the
first that fails. `make bench` calls it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Annotated

import typer

from forcewatch.base.errors import ForcewatchError
from forcewatch.commands._common import user_errors


def bench_dir() -> Path:
    """tests/bench of the checkout this forcewatch runs from (an editable install)."""
    return Path(__file__).resolve().parents[2] / "tests" / "bench"


def find_benchmarks(names: list[str]) -> list[Path]:
    """Benchmark scripts by short name (`sim` -> bench_sim.py); all of them when names is empty."""
    folder = bench_dir()
    available = sorted(folder.glob("bench_*.py"))
    if not available:
        raise ForcewatchError(f"{folder}: no bench_*.py scripts (benchmarks need a checkout)")
    if not names:
        return available
    by_name = {p.stem.removeprefix("bench_"): p for p in available}
    unknown = [n for n in names if n.removeprefix("bench_") not in by_name]
    if unknown:
        raise ForcewatchError(
            f"unknown benchmark {', '.join(unknown)} (have: {', '.join(sorted(by_name))})"
        )
    return [by_name[n.removeprefix("bench_")] for n in names]


def bench(
    names: Annotated[
        list[str] | None, typer.Argument(help="Benchmarks to run (e.g. sim detector); all if none.")
    ] = None,
    list_only: Annotated[
        bool, typer.Option("--list", help="List the benchmarks and exit.")
    ] = False,
) -> None:
    """Run the benchmarks in tests/bench/ and print their figures."""
    with user_errors():
        scripts = find_benchmarks(list(names or []))
        if list_only:
            for script in scripts:
                typer.echo(script.stem.removeprefix("bench_"))
            return
        for script in scripts:
            typer.echo(f"== {script.name}")
            code = subprocess.run([sys.executable, str(script)], check=False).returncode
            if code != 0:
                raise ForcewatchError(f"{script}: benchmark failed with exit status {code}")


def register(app: typer.Typer) -> None:
    """Add the `bench` verb."""
    app.command("bench")(bench)
