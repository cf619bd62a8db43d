"""Threshold calibration: conformal maths, synthetic score streams and logs with known anomalies."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from export.calibration.calibrate import (
    CalibrationSettings,
    ScoredEpisode,
    calibrate_scored,
    choose_calibration,
    conformal_quantile,
    evaluate,
    rising_edges,
)
from export.runtime.bundle import CALIBRATION_FILE, load_bundle
from export.runtime.detector import DetectorRuntime
from export.runtime.threshold import Calibration
from forcewatch.cli import build_app
from pipeline.ingest import write_canonical
from tests.bundle_factory import OracleScorer, make_module_bundle
from tests.synthetic.generator import Anomaly, make_episode
from tests.synthetic.writers import write_mcap_ros2

RATE = 100.0
REPO = Path(__file__).resolve().parents[2]


def _normal_stream(seed: int, duration_s: float = 20.0) -> ScoredEpisode:
    """AR(1) scores around -10 nat with std 2 at the tick rate (no events)."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * RATE)
    e = rng.normal(0.0, 2.0, n)
    s = np.empty(n)
    s[0] = e[0]
    for i in range(1, n):
        s[i] = 0.8 * s[i - 1] + 0.6 * e[i]
    t = np.arange(n) / RATE
    return ScoredEpisode(f"normal_{seed}", t, s - 10.0, np.zeros(n, bool), duration_s)


def _event_stream(seed: int, onset_s: float, drop: float = 200.0) -> ScoredEpisode:
    """A normal stream with the score `drop` nat lower for 0.3 s from onset_s."""
    ep = _normal_stream(seed)
    inside = (ep.tick_s >= onset_s) & (ep.tick_s < onset_s + 0.3)
    ep.score[inside] -= drop
    ep.name = f"event_{seed}"
    ep.events = [("collision", onset_s, onset_s + 0.3)]
    return ep


def test_conformal_quantile_rank_and_fallback() -> None:
    values = np.arange(1.0, 20.0)  # n = 19
    q, a = conformal_quantile(values, 0.1)
    assert q == 18.0 and a == 0.1  # ceil(20 * 0.9) = 18th smallest
    q, a = conformal_quantile(values[:5], 0.01)
    assert q == 5.0 and a == pytest.approx(1 / 6)  # n too small: the max, alpha 1/(n+1)


def test_rising_edges() -> None:
    flag = np.array([1, 1, 0, 0, 1, 0, 1, 1], dtype=bool)
    assert rising_edges(flag).tolist() == [0, 4, 6]


def test_known_anomalies_detected_and_false_alarms_bounded() -> None:
    settings = CalibrationSettings(target_far_per_hour=36.0)  # alpha = 0.2 per 20 s episode
    normal = [_normal_stream(s) for s in range(30)]
    cal = choose_calibration(normal, RATE, settings)
    assert cal.method["alpha_episode_target"] == pytest.approx(0.2)
    assert cal.method["alpha_guaranteed"] == pytest.approx(0.2)
    assert cal.threshold >= cal.method["conformal_q"] * 1.25 - 1e-12
    assert cal.rule.score_reference < -10.0
    events = [_event_stream(100 + i, onset_s=5.0 + i) for i in range(6)]
    fig = evaluate(cal, normal, events, settings.grace_s)
    assert fig["misses"] == 0 and fig["n_events"] == 6
    # A 190 nat shortfall at 0.01 s per tick crosses any threshold of a few nat*s in <= 3 ticks.
    assert fig["detection_latency_ms"]["max"] <= 30.0 + 1e-9
    # Held-out normal episodes: the false-alarm rate stays near the conformal bound.
    held_out = [_normal_stream(1000 + s) for s in range(200)]
    fig_h = evaluate(cal, held_out, [], settings.grace_s)
    episodes_with_alarm = sum(
        bool(evaluate(cal, [ep], [], settings.grace_s)["false_alarms_normal"]) for ep in held_out
    )
    assert episodes_with_alarm / len(held_out) <= 0.2 + 0.08  # alpha plus sampling slack
    assert fig_h["false_alarms_per_hour_normal"] is not None


def test_small_dips_below_reference_are_not_events() -> None:
    normal = [_normal_stream(s) for s in range(10)]
    cal = choose_calibration(normal, RATE, CalibrationSettings())
    weak = [_event_stream(7, onset_s=6.0, drop=0.5)]  # half a nat: indistinguishable
    fig = evaluate(cal, normal, weak, 0.5)
    assert fig["misses"] == 1 and fig["events"][0]["latency_ms"] is None


@pytest.fixture(scope="module")
def oracle_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_module_bundle(tmp_path_factory.mktemp("oracle") / "bundle", OracleScorer())


def _copy(bundle: Path, dest: Path) -> Path:
    dest.mkdir()
    for f in bundle.iterdir():
        (dest / f.name).write_bytes(f.read_bytes())
    return dest


def test_calibrate_scored_writes_a_calibration_the_runtime_loads(
    oracle_bundle: Path, tmp_path: Path
) -> None:
    bundle = _copy(oracle_bundle, tmp_path / "b")
    normal = [_normal_stream(s) for s in range(5)]
    events = [_event_stream(50, onset_s=4.0)]
    cal = calibrate_scored(bundle, RATE, normal, events, CalibrationSettings())
    info = load_bundle(bundle)
    assert CALIBRATION_FILE in info.files
    data = json.loads((bundle / CALIBRATION_FILE).read_text())
    for key in (
        "score_reference",
        "threshold",
        "integration_rule",
        "alpha",
        "beta",
        "k_max",
        "figures",
        "method",
    ):
        assert key in data
    assert "A_k = min(A_cap" in data["integration_rule"]["formula"]
    assert data["alpha"] == 4.0 and data["beta"] == 0.4 and data["k_max"] == 1.0
    rt = DetectorRuntime(bundle)
    assert rt.calibration.threshold == pytest.approx(cal.threshold)
    assert Calibration.load(bundle / CALIBRATION_FILE).rule == cal.rule


def test_cli_calibrate_on_synthetic_logs(oracle_bundle: Path, tmp_path: Path) -> None:
    bundle = _copy(oracle_bundle, tmp_path / "b")
    eps = tmp_path / "episodes"
    eps.mkdir()
    # Normal episodes as canonical Parquet (fast to read), event episodes as ROS 2 MCAP.
    for seed in range(4):
        ep = make_episode(seed, 6.0)
        ep.metadata["rate_hz"] = 1000.0
        write_canonical(eps / f"normal_{seed}.parquet", ep)
    onsets = {"spike": 3.0, "force_step": 2.5}
    for i, (kind, onset) in enumerate(onsets.items()):
        ep = make_episode(10 + i, 5.0, anomalies=[Anomaly(kind, onset)])
        write_mcap_ros2(eps / f"{kind}.mcap", ep)
    reports = tmp_path / "reports"
    res = CliRunner().invoke(
        build_app(),
        [
            "calibrate",
            str(bundle),
            "--normal",
            str(eps),
            "--events",
            str(eps),
            "--reports",
            str(reports),
            "--recipe",
            str(REPO / "datasets" / "sim.yaml"),
            "--allow-few-normal",  # 4 normal episodes: the bound is 1/5 per episode, warned
        ],
    )
    assert res.exit_code == 0, res.output
    assert "warning: 4 normal episodes (0.4 min of normal work) bound false alarms" in res.output
    cal = json.loads((bundle / CALIBRATION_FILE).read_text())
    fig = cal["figures"]
    assert cal["method"]["n_normal_episodes"] == 4 and fig["n_events"] == 2
    assert fig["misses"] == 0, fig["events"]
    assert fig["false_alarms_normal"] == 0
    for ev in fig["events"]:
        # The 20 ms spike of 30 N and the 8 N step are caught within a few dataset periods.
        assert 0.0 <= ev["latency_ms"] <= 60.0, ev
    assert math.isfinite(cal["threshold"]) and cal["threshold"] > 0
    pngs = sorted(p.name for p in reports.glob("*.png"))
    assert len(pngs) == 6 and "spike_force.png" in pngs and "spike_score.png" in pngs
    assert "detection latency median" in res.output


def test_cli_calibrate_without_normal_episodes_fails_in_one_line(
    oracle_bundle: Path, tmp_path: Path
) -> None:
    bundle = _copy(oracle_bundle, tmp_path / "b")
    empty = tmp_path / "none"
    empty.mkdir()
    res = CliRunner().invoke(
        build_app(), ["calibrate", str(bundle), "--normal", str(empty), "--events", str(empty)]
    )
    assert res.exit_code == 1
    assert "no episode files (*.mcap, *.parquet, *.bag, *.db3, *.csv) found" in res.output


def test_cap_factor_must_exceed_one() -> None:
    from export.calibration.calibrate import CalibrationSettings
    from export.errors import CalibrationError

    assert CalibrationSettings(cap_factor=1.25).cap_factor == 1.25
    with pytest.raises(CalibrationError, match=r"cap factor 1\.0 must be > 1"):
        CalibrationSettings(cap_factor=1.0)
