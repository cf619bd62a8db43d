"""Every verb reports bad command lines as one `error: ...` line, like its own errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from forcewatch.cli import build_app

ROOT = Path(__file__).resolve().parents[2]
VERBS = sorted(p.stem for p in (ROOT / "forcewatch" / "commands").glob("[!_]*.py"))


def _run(*args: str) -> tuple[int, list[str]]:
    result = CliRunner().invoke(build_app(), list(args))
    return result.exit_code, result.output.strip().splitlines()


@pytest.mark.parametrize("verb", VERBS)
def test_unknown_option_is_one_error_line(verb: str) -> None:
    code, lines = _run(verb, "--no-such-option")
    assert code == 2
    assert lines == [f"error: No such option: --no-such-option (see 'forcewatch {verb} --help')"]


def test_usage_errors_name_what_is_wrong() -> None:
    assert _run("nope") == (2, ["error: No such command 'nope'. (see 'forcewatch --help')"])
    assert _run("info") == (2, ["error: Missing argument 'path'. (see 'forcewatch info --help')"])
    code, lines = _run("collect", "--episodes", "x")
    assert code == 2 and len(lines) == 1
    assert lines[0].startswith("error: Invalid value for '--episodes'")
    code, lines = _run("collect", "--episodes", "0", "--scenario", "flat", "--out", "o")
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: Invalid value")


def test_own_errors_and_usage_errors_share_the_form(tmp_path: Path) -> None:
    code, lines = _run("info", str(tmp_path / "missing.mcap"))
    assert (code, lines) == (1, [f"error: file not found: {tmp_path / 'missing.mcap'}"])
    code, lines = _run("collect", "--scenario", "flat")
    assert (code, lines) == (1, ["error: --out DIR is required"])
    assert not any(line.startswith("Error") for line in lines)
