"""`forcewatch bench` finds the benchmark scripts and refuses unknown names."""

from __future__ import annotations

from typer.testing import CliRunner

from forcewatch.cli import build_app


def test_bench_lists_every_script() -> None:
    result = CliRunner().invoke(build_app(), ["bench", "--list"])
    assert result.exit_code == 0, result.output
    names = result.output.split()
    for expected in (
        "sim",
        "readers",
        "dataset",
        "training",
        "detector",
        "detection",
        "closed_loop",
        "mcap_writer",
        "cli",
    ):
        assert expected in names


def test_bench_unknown_name_is_one_line_error() -> None:
    result = CliRunner().invoke(build_app(), ["bench", "nosuch"])
    assert result.exit_code == 1
    assert result.output.strip().startswith("error: unknown benchmark nosuch (have: ")
