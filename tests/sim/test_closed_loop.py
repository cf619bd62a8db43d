"""Closed loop: the reference controller in MuJoCo driven by DetectorRuntime on a real bundle.

The bundle's graph is a hand-set Gaussian band over the tangential force
(tests.bundle_factory.BandScorer: force.x/y ~ N(0, 2.5^2) per step, force.z nearly ignored)
exported with the real exporter, with a hand-set calibration. It is not a trained model: the
test checks the loop (runtime inside the 1 kHz controller, mode machine, recovery), not the
model's quality. A person dragging the wrist (a ramped pull of 25-45 N) is the event.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from export.runtime.detector import DetectorRuntime
from forcewatch.cli import build_app
from pipeline.schema import Mode
from sim_collect.closed_loop.demo import RecordingDetector, summarize
from sim_collect.runner import run_episode
from tests.bundle_factory import BandScorer, calibrate_by_hand, make_module_bundle

ONSET_S = 3.0
DURATION_S = 9.0


@pytest.fixture(scope="module")
def band_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bundle = make_module_bundle(
        tmp_path_factory.mktemp("band") / "bundle", BandScorer(scale=(2.5, 2.5, 100.0))
    )
    # Normal flat wiping scores above about -50 nat per window; a reference of -100 leaves
    # room, and 0.5 nat*s is a shortfall of 50 nat during one 10 ms tick.
    calibrate_by_hand(bundle, reference=-100.0, threshold=0.5)
    return bundle


def test_dragging_drives_adaptive_and_back_to_normal(band_bundle: Path) -> None:
    detector = RecordingDetector(DetectorRuntime(band_bundle))
    # On the flat table: the band scorer was set by hand for flat wiping.
    ep = run_episode(
        "dragging", 1, DURATION_S, detector=detector, event_start_s=ONSET_S, surface="flat"
    )
    assert ep.events and ep.events[0].kind == "dragging"
    onset, end = ep.events[0].start_ns / 1e9, ep.events[0].end_ns / 1e9
    t = ep.t_ns / 1e9
    mode = ep.columns["mode"]
    assert np.all(mode[t < onset] == Mode.NORMAL)  # no false alarm before the event
    adaptive = np.flatnonzero(mode == Mode.ADAPTIVE)
    assert adaptive.size > 0
    latency = t[adaptive[0]] - onset
    assert 0.0 <= latency <= 0.6, latency  # the pull ramps up over 0.4-0.8 s
    assert t[adaptive[-1]] <= end + 0.5  # no ADAPTIVE long after the person let go
    # Gains fall in ADAPTIVE, then RECOVERY brings them back and the mode returns to NORMAL.
    assert ep.columns["stiffness_scale"].min() < 0.9
    after = mode[adaptive[0] :]
    assert (after == Mode.RECOVERY).any()
    assert mode[-1] == Mode.NORMAL and ep.columns["stiffness_scale"][-1] == 1.0
    summary = summarize(ep, "dragging")
    assert summary["detected"] and summary["back_to_normal"] and summary["false_alarms"] == 0
    assert len(detector.scores) > 0 and detector.runtime.faults == 0
    # The abnormal score the controller logged is the runtime's integral, above threshold.
    assert np.nanmax(ep.columns["abnormal_score"]) >= 0.5


def test_demo_cli_writes_plots_and_summary(band_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "demo"
    res = CliRunner().invoke(
        build_app(),
        [
            "demo",
            str(band_bundle),
            "--out",
            str(out),
            "--scenarios",
            "dragging",
            "--duration",
            "9",  # the pull (about 2.8 s) and the stuck check's grace (3.5 s) fit
            "--event-start",
            "2",
        ],
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    (entry,) = summary["episodes"]
    assert entry["scenario"] == "dragging" and Path(entry["plot"]).is_file()
    # The pull is detected, the loop recovers and ends stiff in NORMAL.
    assert entry["onset_s"] == pytest.approx(2.0)
    assert entry["detected"] and 0.0 <= entry["latency_ms"] <= 600.0, entry
    assert entry["judgeable"] and entry["back_to_normal"], json.dumps(entry)
    assert entry["false_alarms"] == 0 and not entry["stuck"]
    assert entry["final_mode"] == Mode.NORMAL.name
    assert "final mode" in res.output


def test_the_simulator_hash_covers_the_controller_contract_in_the_runtime() -> None:
    """The gain law and Detection moved to export.runtime; the controller still follows them,
    so a change there must change the hash `adapt compare` checks (same simulator or not)."""
    from sim_collect.closed_loop.demo import simulator_sources

    names = {p.name for p in simulator_sources()}
    assert {"controller.py", "runner.py", "gain_law.py", "detection.py"} <= names
    assert "demo.py" not in names  # closed-loop bookkeeping does not change the physics
