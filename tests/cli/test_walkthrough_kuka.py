"""The README's "your own robot" walkthrough, run as written on the real KUKA iiwa CSV
(../shared/realdata; skipped when absent): dataset -> train -> export -> calibrate ->
evaluate -> plot, each verb a real subprocess, only the training shortened with --set."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
REALDATA = REPO.parent / "shared" / "realdata"
CSV = REALDATA / "csv" / "kuka_iiwa_tag_multimodal.csv"
pytestmark = pytest.mark.skipif(not CSV.is_file(), reason=f"real recordings not found at {CSV}")


def _fw(*args: str) -> subprocess.CompletedProcess[str]:
    """Run `forcewatch ARGS` from the repository root (the recipe's sources are relative)."""
    cmd = [sys.executable, "-m", "forcewatch", *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)


def test_the_own_robot_walkthrough_runs_on_the_kuka_csv(tmp_path: Path) -> None:
    data, models, bundle = tmp_path / "ds", tmp_path / "models", tmp_path / "bundle"
    res = _fw("info", str(CSV), "--recipe", "datasets/kuka_iiwa.yaml")
    assert res.returncode == 0, res.stderr
    assert "readable" in res.stdout
    res = _fw("dataset", "datasets/kuka_iiwa.yaml", "--out", str(data))
    assert res.returncode == 0, res.stderr
    info = json.loads((data / "info.json").read_text())
    assert info["rate_hz"] == 100
    res = _fw(
        "train",
        "--config",
        "training/configs/default.yaml",
        "--data",
        str(data),
        "--out",
        str(models),
        "--set",
        "trainer.max_epochs=1",
    )
    assert res.returncode == 0, res.stderr
    res = _fw(
        "export",
        str(models / "mixture.json"),
        "--out",
        str(bundle),
        "--data",
        str(data),
        "--score-steps",
        "1",
    )
    assert res.returncode == 0, res.stderr
    # One 30 s recording is too little for the false-alarm guarantee: refused, saying why...
    res = _fw("calibrate", str(bundle), "--normal", str(REALDATA / "csv" / "*.csv"))
    assert res.returncode == 1 and "add" in res.stderr and "normal episode" in res.stderr
    assert not (bundle / "calibration.json").exists()
    # ... calibrated anyway on request, with the warning that it was a training source.
    res = _fw(
        "calibrate",
        str(bundle),
        "--normal",
        str(REALDATA / "csv" / "*.csv"),
        "--allow-few-normal",
        "--reports",
        str(tmp_path / "reports"),
    )
    assert res.returncode == 0, res.stderr
    assert "source of member-000's dataset" in res.stderr
    cal = json.loads((bundle / "calibration.json").read_text())
    assert cal["threshold"] > 0
    out = tmp_path / "eval.json"
    res = _fw("evaluate", str(bundle), str(CSV), "--json", str(out), "--jobs", "1")
    assert res.returncode == 0, res.stderr
    normal = json.loads(out.read_text())["detectors"]["bundle"]["normal"]
    assert normal["episodes"] == 1 and normal["minutes"] > 0.4
    png = tmp_path / "kuka.png"
    res = _fw("plot", str(CSV), "--bundle", str(bundle), "--out", str(png))
    assert res.returncode == 0, res.stderr
    assert png.stat().st_size > 10_000
