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
    score_episode,
)
from export.runtime.bundle import CALIBRATION_FILE, load_bundle
from export.runtime.detector import DetectorRuntime
from export.runtime.threshold import Calibration, IntegrationRule
from forcewatch.cli import build_app
from pipeline.episode import EpisodeLog, Event
from pipeline.ingest import write_canonical
from pipeline.schema import FORCE_NAMES, VELOCITY_NAMES
from tests.bundle_factory import NanAboveScorer, OracleScorer, make_module_bundle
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


def test_conformal_rank_is_ceil_n_plus_one_times_one_minus_alpha() -> None:
    # n = 10, alpha = 0.2: ceil(11 * 0.8) = 9, where ceil(10 * 0.8) would be 8.
    rng = np.random.default_rng(0)
    values = rng.permutation(np.arange(10.0) * 1.5 + 3.0)  # distinct, shuffled
    ordered = np.sort(values)
    q, a = conformal_quantile(values, 0.2)
    assert q == ordered[8] and q != ordered[7]
    assert a == 0.2
    # n = 4, alpha = 0.2: ceil(5 * 0.8) = 4 <= n, the maximum with the target alpha; n = 3
    # needs ceil(4 * 0.8) = 4 > n: the maximum, guaranteeing only 1 / (n + 1).
    assert conformal_quantile(values[:4], 0.2) == (float(np.max(values[:4])), 0.2)
    assert conformal_quantile(values[:3], 0.2) == (float(np.max(values[:3])), 0.25)


def test_threshold_uses_the_conformal_rank_of_the_episode_maxima() -> None:
    # 10 normal episodes of 20 s at 36 alarms/h: alpha = 0.2 per episode, rank 9 of 10.
    normal = [_normal_stream(s) for s in range(10)]
    settings = CalibrationSettings(target_far_per_hour=36.0, margin=0.25, floor_ticks=0.0)
    cal = choose_calibration(normal, RATE, settings)
    ref = cal.rule.score_reference
    maxima = []
    for ep in normal:  # max A per episode, integrated here without a cap
        a, top = 0.0, 0.0
        for s in ep.score.tolist():
            a = max(0.0, a + (ref - s) / RATE)
            top = max(top, a)
        maxima.append(top)
    ordered = np.sort(maxima)
    assert len(set(maxima)) == 10
    assert cal.method["normal_max_A"] == pytest.approx(maxima, rel=1e-12)
    assert cal.method["conformal_q"] == pytest.approx(ordered[8], rel=1e-12)
    assert cal.method["conformal_q"] != pytest.approx(ordered[7], rel=1e-6)
    assert cal.threshold == pytest.approx(1.25 * ordered[8], rel=1e-12)


def _with_fault(ep: ScoredEpisode, at_s: float) -> ScoredEpisode:
    """The episode with the tick at at_s faulted (nan score, as `score_episode` records it)."""
    k = int(np.argmin(np.abs(ep.tick_s - at_s)))
    ep.score[k] = math.nan
    ep.fault[k] = True
    return ep


def test_a_faulted_tick_is_an_alarm_outside_events_and_a_detection_inside() -> None:
    normal = [_normal_stream(s) for s in range(10)]
    cal = choose_calibration(normal, RATE, CalibrationSettings())
    # Events with no score drop at all: only a fault can detect them.
    silent = [_event_stream(60 + i, onset_s=6.0, drop=0.0) for i in range(2)]
    clean = evaluate(cal, normal, silent, 0.5)
    assert clean["misses"] == 2 and clean["false_alarms_outside_events"] == 0
    assert clean["false_alarms_normal"] == 0
    _with_fault(silent[0], 6.1)  # inside the first event: a detection 100 ms after onset
    _with_fault(silent[1], 12.0)  # outside the second: a false alarm
    _with_fault(normal[3], 9.0)  # in a normal episode: a false alarm
    fig = evaluate(cal, normal, silent, 0.5)
    first, second = fig["events"]
    assert first["detected"] and first["latency_ms"] == pytest.approx(100.0)
    assert not second["detected"]
    assert fig["misses"] == 1
    assert fig["false_alarms_outside_events"] == 1
    assert fig["false_alarms_normal"] == 1


def test_score_episode_records_a_nan_score_as_a_fault_and_it_alarms(tmp_path: Path) -> None:
    # The runtime faults the ticks whose window holds force.z above 40 N (a NaN score).
    bundle = make_module_bundle(tmp_path / "b", NanAboveScorer(limit=40.0), L=4, rate_hz=RATE)
    n = 3000  # 3 s at 1 kHz
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    rng = np.random.default_rng(7)
    cols = {name: rng.normal(0.0, 0.01, n) for name in VELOCITY_NAMES}
    cols.update({name: rng.normal(0.0, 0.3, n) for name in FORCE_NAMES})
    cols["force.z"] += 10.0
    cols["force.z"][2000:2030] += 50.0
    event = Event("collision", int(t_ns[2000]), int(t_ns[2100]))
    runtime = DetectorRuntime(bundle, require_calibration=False)
    ep = score_episode(runtime, EpisodeLog(t_ns, cols, [event]), "nan")
    assert ep.fault.any() and np.all(np.isnan(ep.score[ep.fault]))
    assert np.all(np.isfinite(ep.score[~ep.fault]))
    faulted_s = ep.tick_s[ep.fault]
    assert faulted_s.min() >= 2.0 and faulted_s.max() <= 2.1
    # A reference far below every finite score: the fault alone detects the event.
    cal = Calibration(IntegrationRule(-1e9, 1.0 / RATE, 1.0), threshold=0.5)
    fig = evaluate(cal, [], [ep], 0.5)
    assert fig["events"][0]["detected"] and fig["false_alarms_outside_events"] == 0
    assert fig["events"][0]["latency_ms"] == pytest.approx(1000.0 * (faulted_s.min() - 2.0))


def _count_alarms_outside(
    ep: ScoredEpisode, ref: float, dt: float, cap: float, threshold: float, grace_s: float
) -> int:
    """False alarms of an episode counted from its per-tick flags, independently of the
    module: A integrated tick by tick, a fault flags its tick, an alarm is a tick that flags
    after one that did not (or the first tick), outside every [onset, end + grace)."""
    a, was, alarms = 0.0, False, 0
    for k in range(ep.tick_s.shape[0]):
        s = float(ep.score[k])
        if s == s:  # finite scores advance A; a fault's nan leaves it
            a = min(cap, max(0.0, a + (ref - s) * dt))
        flag = a >= threshold or bool(ep.fault[k])
        t = float(ep.tick_s[k])
        inside = any(start <= t < end + grace_s for _, start, end in ep.events)
        if flag and not was and not inside:
            alarms += 1
        was = flag
    return alarms


def test_false_alarm_figures_match_a_count_from_per_tick_flags() -> None:
    normal = [_normal_stream(s) for s in range(10)]
    cal = choose_calibration(normal, RATE, CalibrationSettings())
    rule, thr, grace = cal.rule, cal.threshold, 0.5
    events = [_event_stream(200 + i, onset_s=4.0 + 2 * i) for i in range(3)]
    for i, ep in enumerate(events):
        # Spurious dips away from the event, one of them within its grace, and faults.
        for dip_s in (1.0 + i, 15.0, ep.events[0][2] + 0.2):
            k = (ep.tick_s >= dip_s) & (ep.tick_s < dip_s + 0.05)
            ep.score[k] -= 200.0
        _with_fault(ep, 18.0 + 0.5 * i)
    held = [_with_fault(_normal_stream(300 + s), 3.0 + s) for s in range(3)]
    held[0].score[500:505] -= 200.0
    fig = evaluate(cal, held, events, grace)
    mine = sum(
        _count_alarms_outside(ep, rule.score_reference, rule.dt_s, rule.cap, thr, grace)
        for ep in events
    )
    assert mine >= 9  # 2 dips and a fault outside each event (the third dip is in its grace)
    assert fig["false_alarms_outside_events"] == mine
    mine_normal = sum(
        _count_alarms_outside(ep, rule.score_reference, rule.dt_s, rule.cap, thr, grace)
        for ep in held
    )
    assert mine_normal >= 4
    assert fig["false_alarms_normal"] == mine_normal
    hours = (
        sum(
            ep.duration_s - sum(min(e + grace, ep.duration_s) - s for _, s, e in ep.events)
            for ep in events
        )
        / 3600.0
    )
    assert fig["hours_outside_events"] == pytest.approx(hours, rel=1e-12)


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
    # Every episode with an alarm has at least one rising edge; the rate is edges per hour.
    assert fig_h["false_alarms_normal"] >= episodes_with_alarm
    assert fig_h["normal_hours"] == pytest.approx(len(held_out) * 20.0 / 3600.0, rel=1e-12)
    assert fig_h["false_alarms_per_hour_normal"] == pytest.approx(
        fig_h["false_alarms_normal"] / fig_h["normal_hours"], rel=1e-12
    )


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
            "--reset-on-clear",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "warning: 4 normal episodes (0.4 min of normal work) bound false alarms" in res.output
    cal = json.loads((bundle / CALIBRATION_FILE).read_text())
    assert cal["integration_rule"]["reset_at"] == cal["threshold"]  # the flag's clear restarts A
    assert cal["method"]["reset_on_clear"] is True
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
