"""`forcewatch evaluate`: event matching, false-alarm counting, baselines and the CLI end to end."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from export.calibration.baselines import (
    calibrate_threshold,
    causal_mean,
    cone_cop_stream,
    cone_motion_stream,
    force_rate_stream,
    held_min,
    residual_stream,
)
from export.calibration.evaluate import (
    FlaggedEpisode,
    detector_report,
    format_tables,
    match_events,
    poisson_upper95,
)
from forcewatch.cli import build_app
from pipeline.episode import EpisodeLog
from pipeline.ingest import read_canonical, write_canonical
from tests.bundle_factory import OracleScorer, make_module_bundle
from tests.synthetic.generator import Anomaly, make_episode

REPO = Path(__file__).resolve().parents[2]
T = np.arange(0, 10.0, 0.01)  # 100 Hz ticks over 10 s


def _flag(*spans: tuple[float, float]) -> np.ndarray:
    f = np.zeros(T.shape[0], dtype=bool)
    for a, b in spans:
        f[np.logical_and(a - 1e-9 <= T, b - 1e-9 > T)] = True
    return f


def test_match_events_latency_grace_and_outside_alarms() -> None:
    events = [("collision", 2.0, 3.0), ("dragging", 6.0, 7.0)]
    # On at 2.05 s (50 ms late), again at 3.4 s (inside the 0.5 s grace: no outside alarm),
    # off during the second event, on at 8.0 s (an alarm outside every event).
    rows, outside = match_events(T, _flag((2.05, 2.5), (3.4, 3.45), (8.0, 8.2)), events, 0.5)
    assert rows[0]["detected"] and rows[0]["latency_ms"] == pytest.approx(50.0, abs=1e-6)
    assert not rows[1]["detected"] and rows[1]["latency_ms"] is None
    assert outside == 1
    # Flagged only within the grace after the end: detected, latency from the start.
    rows, outside = match_events(T, _flag((3.3, 3.4)), events[:1], 0.5)
    assert rows[0]["detected"] and rows[0]["latency_ms"] == pytest.approx(1300.0, abs=1e-6)
    assert outside == 0
    # After the grace: a miss, and the edge counts as outside.
    rows, outside = match_events(T, _flag((3.6, 3.7)), events[:1], 0.5)
    assert not rows[0]["detected"] and outside == 1
    # Already on when the event starts: latency 0, and the edge before it is outside.
    rows, outside = match_events(T, _flag((1.5, 2.5)), events[:1], 0.5)
    assert rows[0]["latency_ms"] == 0.0 and outside == 1


def test_alarms_before_the_release_are_not_outside_the_event() -> None:
    """The tray the arm stopped touching at 3.0 s is taken away at 5.0 s: an alarm at 4.0 s is
    part of the event (counted in alarms_before_release), one at 6.0 s is outside it."""
    events = [("collision", 2.0, 3.0)]
    flag = _flag((2.1, 2.3), (4.0, 4.1), (6.0, 6.1))
    _, end_only = match_events(T, flag, events, 0.5)
    _, with_release = match_events(T, flag, events, 0.5, [5.0])
    assert (end_only, with_release) == (2, 1)
    # A release before the end (or unknown) leaves the end as the stop.
    assert match_events(T, flag, events, 0.5, [2.5])[1] == 2
    assert match_events(T, flag, events, 0.5, [None])[1] == 2
    ep = FlaggedEpisode("e", "collision", 10.0, events, T, flag, [5.0])
    rep = detector_report([ep])
    assert rep["outside_event_alarms"] == 1 and rep["alarms_before_release"] == 1
    ((alarm,),) = [rep["outside_alarms"]]
    assert alarm["t_s"] == pytest.approx(6.0, abs=0.011)


def test_detector_report_counts_rising_edges_on_normal_episodes() -> None:
    normal = [
        FlaggedEpisode("n0", "flat", 10.0, [], T, _flag((0.0, 0.2), (5.0, 5.1), (5.2, 5.3))),
        FlaggedEpisode("n1", "slope", 10.0, [], T, _flag()),
        FlaggedEpisode("n2", "slope", 10.0, [], T, _flag((9.0, 10.0))),
    ]
    ev = FlaggedEpisode("e0", "collision", 10.0, [("collision", 4.0, 5.0)], T, _flag((4.03, 4.5)))
    rep = detector_report([*normal, ev])
    n = rep["normal"]
    assert n["episodes"] == 3 and n["minutes"] == pytest.approx(0.5)
    # An alarm already on at the first tick is a rising edge too.
    assert n["false_alarms"] == 4
    assert n["per_hour"] == pytest.approx(4 / (30 / 3600))
    assert n["per_hour_upper95"] > n["per_hour"]
    assert rep["per_scenario"]["flat"]["false_alarms"] == 3
    assert rep["per_scenario"]["slope"] == {
        "episodes": 2,
        "minutes": pytest.approx(1 / 3),
        "false_alarms": 1,
    }
    assert rep["outside_event_alarms"] == 0 and rep["outside_alarms"] == []
    late = FlaggedEpisode("e1", "blocking", 10.0, [("blocking", 2.0, 3.0)], T, _flag((7.5, 7.6)))
    outside = detector_report([late])
    assert outside["outside_event_alarms"] == 1
    ((alarm,),) = [outside["outside_alarms"]]
    assert alarm["episode"] == "e1" and alarm["scenario"] == "blocking"
    assert alarm["t_s"] == pytest.approx(7.5, abs=0.011)
    ((row,),) = [rep["events"]]
    assert row["episode"] == "e0" and row["latency_ms"] == pytest.approx(30.0, abs=1e-6)
    assert rep["summary"] == {
        "n": 1,
        "detected": 1,
        "median_latency_ms": pytest.approx(30.0),
        "within_70ms": 1,
    }


def test_detector_report_names_the_rule_of_every_alarm() -> None:
    # The deployed bundle's parts: the learned flag and the force-rate reflex, each its own.
    learned, rate = _flag((1.0, 1.5), (6.0, 6.2)), _flag((1.2, 1.3), (3.0, 3.05), (6.0, 6.1))
    normal = FlaggedEpisode(
        "n", "step", 10.0, [], T, learned | rate, parts={"learned": learned, "force_rate": rate}
    )
    cone = _flag((4.02, 4.2))
    late = _flag((8.0, 8.1))
    ev = FlaggedEpisode(
        "e",
        "blocking",
        10.0,
        [("blocking", 4.0, 5.0)],
        T,
        cone | late,
        parts={"learned": late, "cone": cone},
    )
    rep = detector_report([normal, ev])
    # Three rising edges: 1.0 s (learned), 3.0 s (reflex), 6.0 s (both at once).
    assert rep["normal"]["false_alarms"] == 3
    assert rep["normal"]["by_rule"] == {"learned": 2, "force_rate": 2}
    ((row,),) = [rep["events"]]
    assert row["rules"] == ["cone"] and rep["by_rule"] == {"blocking": {"cone": 1}}
    ((alarm,),) = [rep["outside_alarms"]]
    assert alarm["rules"] == ["learned"]
    text = "\n".join(format_tables({"detectors": {"bundle": rep}}))
    assert "false alarms (normal): learned 2, force_rate 2" in text
    assert "outside events: learned 1" in text and "detections, blocking: cone 1" in text
    # A detector without parts (a baseline) gets no attribution keys.
    plain = detector_report([FlaggedEpisode("n", "step", 10.0, [], T, rate)])
    assert "by_rule" not in plain and "by_rule" not in plain["normal"]


def test_poisson_upper_bound_known_values() -> None:
    # Zero events in one hour: -ln(0.05) = 2.996 per hour; one event: 4.744.
    assert poisson_upper95(0, 1.0) == pytest.approx(2.9957, abs=1e-3)
    assert poisson_upper95(1, 2.0) == pytest.approx(4.7439 / 2.0, abs=1e-3)
    assert poisson_upper95(3, 0.0) is None


def test_held_min_and_causal_mean() -> None:
    x = np.array([0.0, 5.0, 5.0, 1.0, 5.0, 5.0, 5.0])
    assert held_min(x, 3).tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 5.0]
    assert causal_mean(np.array([1.0, 3.0, 5.0, 7.0]), 2).tolist() == [1.0, 2.0, 4.0, 6.0]


def _step_log(step_at_s: float, step_n: float, with_target: bool) -> EpisodeLog:
    n = 3000
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    fz = np.full(n, 10.0)
    fz[t_ns >= step_at_s * 1e9] += step_n
    cols = {"force.x": np.zeros(n), "force.y": np.zeros(n), "force.z": fz}
    if with_target:
        cols["target_force.z"] = np.full(n, 10.0)
    return EpisodeLog(t_ns, cols)


def test_force_rate_and_residual_streams_on_a_step() -> None:
    log = _step_log(1.0, 5.0, with_target=True)
    rate = force_rate_stream(log)
    # A 5 N step is 500 N/s over the 10 ms lag, held for 10 samples from 1.000 s to 1.010 s.
    above = np.flatnonzero(rate.s >= 400.0)
    assert rate.tick_s[above[0]] == pytest.approx(1.009, abs=1e-9)
    assert rate.tick_s[above[-1]] == pytest.approx(1.009, abs=1e-9)
    res = residual_stream(log)
    assert res is not None
    first = np.flatnonzero(res.s >= 4.9)[0]
    assert res.tick_s[first] == pytest.approx(1.018, abs=1e-9)  # 10 ms mean, 10 ms hold
    assert residual_stream(_step_log(1.0, 5.0, with_target=False)) is None


def test_baseline_threshold_is_the_conformal_quantile_with_margin() -> None:
    streams = [np.array([0.0, float(m), 1.0]) for m in range(1, 21)]
    thr = calibrate_threshold(streams, alpha=0.1, margin=0.25)
    # ceil(21 * 0.9) = 19th smallest maximum = 19.
    assert thr.conformal_q == 19.0 and thr.value == pytest.approx(23.75)
    few = calibrate_threshold(streams[:3], alpha=0.1, margin=0.0)
    assert few.conformal_q == 3.0 and few.alpha_guaranteed == pytest.approx(0.25)


# --- the CLI on synthetic logs with known answers ----------------------------------------


def _with_target(ep: EpisodeLog) -> EpisodeLog:
    """Add the commanded force: the generator's noise-free, undisturbed force.z."""
    ep.columns["target_force.z"] = 10.0 - 200.0 * ep.columns["lin_vel.z"]
    return ep


def _calibrate(bundle: Path, episodes: Path, reports: Path, *extra: str) -> Result:
    """`forcewatch calibrate` on one folder of normal and event episodes."""
    args = ["calibrate", str(bundle), "--normal", str(episodes), "--events", str(episodes)]
    args += ["--allow-few-normal"]
    args += ["--recipe", str(REPO / "datasets" / "sim.yaml"), "--reports", str(reports)]
    return CliRunner().invoke(build_app(), [*args, *extra])


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("evaluate")
    bundle = make_module_bundle(root / "bundle", OracleScorer())
    cal = root / "calibration"
    cal.mkdir()
    for seed in range(6):
        ep = _with_target(make_episode(seed, 6.0))
        ep.metadata.update(rate_hz=1000.0, scenario="flat")
        write_canonical(cal / f"flat_{seed}.parquet", ep)
    ep = _with_target(make_episode(90, 6.0, anomalies=[Anomaly("force_step", 3.0)]))
    write_canonical(cal / "step_event.parquet", ep)
    res = _calibrate(bundle, cal, root / "r")
    assert res.exit_code == 0, res.output
    return bundle, root


def test_cli_evaluate_reports_bundle_and_baselines(
    calibrated: tuple[Path, Path], tmp_path: Path
) -> None:
    bundle, _ = calibrated
    before = {f.name: f.read_bytes() for f in bundle.iterdir()}
    held = tmp_path / "held"
    held.mkdir()
    for seed in range(100, 103):
        ep = _with_target(make_episode(seed, 6.0))
        ep.metadata.update(rate_hz=1000.0, scenario="slope")
        write_canonical(held / f"slope_{seed}.parquet", ep)
    onsets = {"force_step": 3.0, "contact_loss": 2.5, "spike": 4.0}
    for i, (kind, onset) in enumerate(onsets.items()):
        ep = _with_target(make_episode(200 + i, 6.0, anomalies=[Anomaly(kind, onset)]))
        ep.metadata.update(rate_hz=1000.0, scenario=kind)
        write_canonical(held / f"{kind}.parquet", ep)
    out = tmp_path / "report.json"
    res = CliRunner().invoke(
        build_app(),
        [
            "evaluate",
            str(bundle),
            str(held),
            "--json",
            str(out),
            "--jobs",
            "1",
            "--recipe",
            str(REPO / "datasets" / "sim.yaml"),
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["bundle"] == str(bundle) and data["overlap_with_calibration"] == []
    dets = data["detectors"]
    assert {"bundle", "force_rate", "residual", "residual_or_rate", "isolation_forest"} <= set(dets)
    learned = dets["bundle"]
    assert learned["normal"]["episodes"] == 3 and learned["normal"]["false_alarms"] == 0
    assert learned["normal"]["minutes"] == pytest.approx(0.3, abs=0.01)
    assert learned["outside_event_alarms"] == 0
    kinds = {e["kind"]: e for e in learned["events"]}
    assert set(kinds) == set(onsets)
    for kind, e in kinds.items():
        assert e["detected"], e
        assert 0.0 <= e["latency_ms"] <= 60.0, e
        assert e["start_s"] == pytest.approx(onsets[kind], abs=2e-3)
    # The residual against the commanded force sees the 8 N step and the loss of contact.
    res_events = {e["kind"]: e for e in dets["residual"]["events"]}
    assert res_events["force_step"]["detected"] and res_events["contact_loss"]["detected"]
    for name in ("force_rate", "residual", "isolation_forest"):
        assert math.isfinite(data["thresholds"][name]["threshold"])
    assert "force_step" in res.output and "slope" in res.output
    # evaluate never changes the bundle.
    assert {f.name: f.read_bytes() for f in bundle.iterdir()} == before


def test_cli_evaluate_warns_when_episodes_were_calibration_episodes(
    calibrated: tuple[Path, Path],
) -> None:
    bundle, root = calibrated
    res = CliRunner().invoke(
        build_app(),
        [
            "evaluate",
            str(bundle),
            str(root / "calibration" / "flat_0.parquet"),
            "--jobs",
            "1",
            "--recipe",
            str(REPO / "datasets" / "sim.yaml"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "calibration episodes too" in res.output


def test_cli_evaluate_uncalibrated_bundle_fails_in_one_line(tmp_path: Path) -> None:
    bundle = make_module_bundle(tmp_path / "b", OracleScorer())
    ep = make_episode(1, 3.0)
    write_canonical(tmp_path / "e.parquet", ep)
    res = CliRunner().invoke(build_app(), ["evaluate", str(bundle), str(tmp_path / "e.parquet")])
    assert res.exit_code == 1
    assert res.output.strip().count("\n") == 0 and "not calibrated" in res.output


def test_cli_calibrate_reflex_and_evaluate_the_deployed_or(
    calibrated: tuple[Path, Path], tmp_path: Path
) -> None:
    src, root = calibrated
    bundle = Path(shutil.copytree(src, tmp_path / "b"))  # calibrate rewrites calibration.json
    recipe = str(REPO / "datasets" / "sim.yaml")
    cal = root / "calibration"
    res = _calibrate(bundle, cal, tmp_path / "r", "--reflex", "--jobs", "1")
    assert res.exit_code == 0, res.output
    reflex = json.loads((bundle / "calibration.json").read_text())["reflex"]
    assert reflex["kind"] == "force_rate" and reflex["threshold"] > 0
    held = tmp_path / "held"
    held.mkdir()
    ep = _with_target(make_episode(300, 6.0, anomalies=[Anomaly("spike", 3.0)]))
    write_canonical(held / "spike.parquet", ep)
    ep = _with_target(make_episode(301, 6.0))
    ep.metadata.update(rate_hz=1000.0, scenario="flat")
    write_canonical(held / "flat.parquet", ep)
    out = tmp_path / "r.json"
    res = CliRunner().invoke(
        build_app(), ["evaluate", str(bundle), str(held), "--json", str(out), "--recipe", recipe]
    )
    assert res.exit_code == 0, res.output
    dets = json.loads(out.read_text())["detectors"]
    assert "bundle_learned_only" in dets and "bundle_learned_only" in res.output
    (deployed,) = dets["bundle"]["events"]
    (learned,) = dets["bundle_learned_only"]["events"]
    # The 30 N, 20 ms spike: the reflex fires within its 10 ms lag + 10 ms persistence, never
    # later than the learned score alone.
    assert deployed["detected"] and deployed["latency_ms"] <= 21.0
    assert learned["latency_ms"] is None or deployed["latency_ms"] <= learned["latency_ms"]
    assert dets["bundle"]["normal"]["false_alarms"] == 0
    # Which rule: the learned flag when it was as fast, else the reflex; the normal episode
    # has no alarm to attribute.
    first = "learned" if learned["latency_ms"] == deployed["latency_ms"] else "force_rate"
    assert first in deployed["rules"] and dets["bundle"]["normal"]["by_rule"] == {}
    assert "rules" not in learned and "which rule, bundle" in res.output


def _deployed_on_a_ramp(
    bundle: Path, tmp_path: Path, seed: int, column: str, rise: float
) -> dict[str, Any]:
    """`forcewatch evaluate` of one held-out episode whose `column` ramps up by rise over 0.5 s
    from its labelled onset at 3 s: the deployed bundle's one event entry."""
    held = tmp_path / "held"
    held.mkdir()
    ep = _with_target(make_episode(seed, 6.0, anomalies=[Anomaly("drift", 3.0, 0.5, 0.0)]))
    i0 = int(np.searchsorted(ep.t_ns, ep.events[0].start_ns))
    ep.columns[column][i0 : i0 + 500] += np.linspace(0.0, rise, 500)
    write_canonical(held / "ramp.parquet", ep)
    out = tmp_path / "r.json"
    recipe = str(REPO / "datasets" / "sim.yaml")
    res = CliRunner().invoke(
        build_app(), ["evaluate", str(bundle), str(held), "--json", str(out), "--recipe", recipe]
    )
    assert res.exit_code == 0, res.output
    (deployed,) = json.loads(out.read_text())["detectors"]["bundle"]["events"]
    return dict(deployed)


def test_cli_calibrate_friction_cone_catches_a_sideways_push(
    calibrated: tuple[Path, Path], tmp_path: Path
) -> None:
    src, root = calibrated
    bundle = Path(shutil.copytree(src, tmp_path / "b"))  # calibrate rewrites calibration.json
    cal = root / "calibration"
    res = _calibrate(bundle, cal, tmp_path / "r", "--reflex-cone", "--jobs", "1")
    assert res.exit_code == 1 and res.output.strip().count("\n") == 0
    assert "error: --reflex-cone needs --reflex" in res.output
    res = _calibrate(bundle, cal, tmp_path / "r", "--reflex", "--reflex-cone", "--jobs", "1")
    assert res.exit_code == 0, res.output
    cone = json.loads((bundle / "calibration.json").read_text())["reflex"]["cone"]
    # Friction on the synthetic table: |F_x| <= 0.3 F_z (+ noise): the level lies above it.
    assert 0.3 < cone["threshold"] < 0.6 and cone["persist_s"] == 0.02
    assert "reflex friction cone: |F_xy| / F_z >=" in res.output
    # A person pushes the tool sideways from 3 s: F_x grows 100 N/s, F_z unchanged.
    deployed = _deployed_on_a_ramp(bundle, tmp_path, 302, "force.x", 50.0)
    # The ratio passes the level once F_x has grown by about 2 N (20 ms), then holds 20 ms.
    assert deployed["detected"] and deployed["latency_ms"] <= 60.0, deployed


def test_cli_calibrate_cone_parts_catch_a_pull_on_the_tool_body(
    calibrated: tuple[Path, Path], tmp_path: Path
) -> None:
    """--reflex-cone-motion and --reflex-cone-cop set their levels above every normal
    episode's held statistic; a moment with no lateral force (the centre of pressure leaves the
    patch) is caught by the CoP part alone."""
    src, root = calibrated
    bundle = Path(shutil.copytree(src, tmp_path / "b"))  # calibrate rewrites calibration.json
    cal = root / "calibration"
    res = _calibrate(bundle, cal, tmp_path / "r", "--reflex", "--reflex-cone-cop", "--jobs", "1")
    assert res.exit_code == 1 and res.output.strip().count("\n") == 0
    assert "error: --reflex-cone-cop needs --reflex-cone" in res.output
    parts = ["--reflex", "--reflex-cone", "--reflex-cone-motion", "--reflex-cone-cop"]
    res = _calibrate(bundle, cal, tmp_path / "r", *parts, "--jobs", "1")
    assert res.exit_code == 0, res.output
    cone = json.loads((bundle / "calibration.json").read_text())["reflex"]["cone"]
    normals = [read_canonical(p) for p in sorted(cal.glob("flat_*.parquet"))]
    cop_max = max(float(cone_cop_stream(ep).s.max()) for ep in normals)
    motion_max = max(float(cone_motion_stream(ep).s.max()) for ep in normals)
    # The synthetic contact sits 5 cm below the sensor with |F_xy| about 0.3 F_z (+ noise):
    # the centre of pressure stays within about 2 cm.
    assert cop_max < cone["cop"]["threshold"] <= 1.1 * cop_max + 1e-12 < 0.03
    assert motion_max < cone["motion"]["threshold"] <= 1.1 * motion_max + 1e-12
    assert "centre of pressure |m_xy| / F_z >=" in res.output
    # A pull on the tool body from 3 s: a moment grows 10 N m/s, the force is unchanged.
    deployed = _deployed_on_a_ramp(bundle, tmp_path, 303, "torque.y", 5.0)
    # 10 N at the patch: the CoP part needs about 0.1 N m more (10 ms), then holds 20 ms.
    assert deployed["detected"] and deployed["latency_ms"] <= 60.0, deployed
