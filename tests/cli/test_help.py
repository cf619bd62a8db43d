"""`forcewatch --help` lists the verbs and imports neither torch nor mujoco."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import json, sys
from forcewatch.cli import build_app
from typer.testing import CliRunner
result = CliRunner().invoke(build_app(), ["--help"])
heavy = sorted(m for m in ("torch", "mujoco", "onnxruntime", "lightning", "pandas", "mcap",
                           "rosbags", "onnx", "ray") if m in sys.modules)
print(json.dumps({"code": result.exit_code, "out": result.output, "heavy": heavy}))
"""


def _probe() -> dict[str, object]:
    proc = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=ROOT, check=True
    )
    result: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def test_help_is_light_and_lists_verbs() -> None:
    result = _probe()
    assert result["code"] == 0
    assert result["heavy"] == [], f"--help imported {result['heavy']}"
    out = str(result["out"])
    assert "Usage" in out
    verbs = [p.stem for p in (ROOT / "forcewatch" / "commands").glob("[!_]*.py")]
    for verb in verbs:
        assert verb in out, f"verb {verb} missing from --help"


def test_console_script_runs() -> None:
    # How long it takes is a figure of tests/bench/bench_cli.py, not a bound here.
    exe = Path(sys.executable).with_name("forcewatch")
    proc = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("forcewatch ")


def test_datasets_folder_does_not_shadow() -> None:
    assert not (ROOT / "datasets" / "__init__.py").exists()
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "import importlib.util as u; s = u.find_spec('datasets');"
            "print(s.origin if s else None)",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    origin = proc.stdout.strip()
    assert origin == "None" or "site-packages" in origin, origin


def test_unit_brackets_in_help_texts_are_escaped_for_rich() -> None:
    """Rich reads "[s]" as markup and drops it ("Episode length ."): every unit in a help
    text must be written "\\[s]"."""
    unit = re.compile(r"(?<!\\)\[(s|ms|N|N/s|Hz|m|rad|m/s)\]")
    bad = [
        f"{path.name}:{i}"
        for path in sorted((ROOT / "forcewatch" / "commands").glob("*.py"))
        for i, line in enumerate(path.read_text().splitlines(), start=1)
        if unit.search(line)
    ]
    assert bad == []
