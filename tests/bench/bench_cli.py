"""Benchmark: start-up time of the forcewatch CLI (what a user waits for before any work).

Two figures, best and median of --repeats fresh processes each (a loaded machine only makes
them worse, so the best is the machine's figure):
- `--help` in a fresh interpreter: import of forcewatch.cli, the app built, help rendered (the
  same probe as tests/cli/test_help.py, which checks that it imports nothing heavy);
- `forcewatch --version` through the installed console script, process start to exit.
The test suite checks the behaviour (verbs listed, no heavy imports, the script runs); wall
time bounds there failed on loaded machines, so the timing lives here.

    .venv/bin/python tests/bench/bench_cli.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

HELP_PROBE = """
import json, time
t0 = time.perf_counter()
from forcewatch.cli import build_app
from typer.testing import CliRunner
result = CliRunner().invoke(build_app(), ["--help"])
assert result.exit_code == 0, result.output
print(json.dumps({"seconds": time.perf_counter() - t0}))
"""


def help_seconds() -> float:
    """In-process seconds of importing the CLI and rendering `--help`, in a fresh interpreter."""
    proc = subprocess.run(
        [sys.executable, "-c", HELP_PROBE], capture_output=True, text=True, cwd=ROOT, check=True
    )
    seconds: float = json.loads(proc.stdout.strip().splitlines()[-1])["seconds"]
    return seconds


def version_seconds() -> float:
    """Wall seconds of `forcewatch --version` through the console script, start to exit."""
    exe = Path(sys.executable).with_name("forcewatch")
    t0 = time.perf_counter()
    proc = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0 or not proc.stdout.startswith("forcewatch "):
        raise SystemExit(f"{exe} --version failed ({proc.returncode}): {proc.stderr.strip()}")
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="fresh processes per figure")
    args = parser.parse_args()
    for label, measure in (
        ("--help (import + render, in process)", help_seconds),
        ("forcewatch --version (process wall)", version_seconds),
    ):
        runs = [measure() for _ in range(args.repeats)]
        print(
            f"{label:38s}: best {min(runs):.3f} s, median {statistics.median(runs):.3f} s "
            f"({args.repeats} runs)"
        )


if __name__ == "__main__":
    main()
