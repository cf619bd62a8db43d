"""Contact-loss rule: streaming equals batch, arming and hold-and-disarm, calibration, JSON,
the runtime ORs it, and evaluate counts it in the deployed flag."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from export.calibration.baselines import Stream
from export.calibration.calibrate import CalibrationSettings, ScoredEpisode, calibrate_scored
from export.calibration.evaluate import ContactTrace, EpisodeScores, judge
from export.errors import BundleError, CalibrationError
from export.runtime.contact_loss import (
    MIN_EXPLAINED_DROP,
    ContactLoss,
    ContactLossRule,
    contact_loss_statistics,
    contact_loss_stream,
    explained_drops,
    gate_floor_level,
    gate_floor_series,
    gate_offset,
    trailing_min,
    unloaded_loaded,
)
from export.runtime.detector import DetectorRuntime
from export.runtime.threshold import Calibration, IntegrationRule
from forcewatch.cli import build_app
from pipeline.ingest import write_canonical
from tests.bundle_factory import calibrate_by_hand, make_toy_bundle
from tests.synthetic.generator import Anomaly, make_episode

REPO = Path(__file__).resolve().parents[2]
# Unloaded spans [ms] of the trace below: touch-down bounce (before arming), a normal 80 ms
# step down, a 100 ms one soon after, and a 600 ms contact loss.
APPROACH_MS = 50
UNLOADED_MS = [(120, 300), (1000, 1080), (1400, 1500), (2000, 2600)]


def _trace(seed: int = 0, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """(F_z (n,), command (n,)) [N] at 1 kHz: a 8-12 N commanded sine, pressed to within noise,
    0.2 N (noise) during the approach and the UNLOADED_MS spans."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0
    command = 10.0 + 2.0 * np.sin(2 * np.pi * 0.5 * t)
    fz = command + rng.normal(0.0, 0.3, n)
    fz[:APPROACH_MS] = 0.2
    for a, b in UNLOADED_MS:
        fz[a:b] = 0.2 + rng.normal(0.0, 0.05, b - a)
    return fz, command


def _stream(
    rule: ContactLossRule, fz: np.ndarray, cmd: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """(statistic, flag) of the streaming rule fed sample by sample."""
    cl = ContactLoss(rule)
    flags, stats = [], []
    for i in range(fz.shape[0]):
        flags.append(cl.update(float(fz[i]), None if cmd is None else float(cmd[i])))
        stats.append(cl.statistic)
    return np.array(stats), np.array(flags)


@pytest.mark.parametrize("threshold", [math.inf, 0.05, 0.09, 0.15])
@pytest.mark.parametrize("command", [True, False])
def test_streaming_equals_batch(threshold: float, command: bool) -> None:
    fz, cmd = _trace(1)
    rule = ContactLossRule(threshold, command="target_force.z" if command else None)
    feed = cmd if command else None
    stat, flag = contact_loss_stream(fz, feed, rule)
    s_stat, s_flag = _stream(rule, fz, feed)
    assert np.array_equal(s_flag, flag)
    assert np.array_equal(s_stat, stat)
    if threshold == math.inf:
        assert not flag.any()
        # The bounce before arming never counts; each armed run is measured to its length.
        assert stat[:600].max() == 0.0
        assert stat[999:1100].max() == pytest.approx(0.080)
        assert stat[1399:1510].max() == pytest.approx(0.100)
        assert stat.max() == pytest.approx(0.600)


def test_arming_hold_and_disarm() -> None:
    fz, cmd = _trace(2)
    rule = ContactLossRule(0.05, command="target_force.z")
    _, flag = contact_loss_stream(fz, cmd, rule)
    on = np.flatnonzero(flag)
    # Fires on the 50th unloaded sample of the step down and holds 250 ms; the 100 ms dip at
    # 1.4 s finds it disarmed (only 100 ms loaded since the hold ended); the contact loss fires
    # at 2.049 s and clears after 250 ms although the tool is still unloaded.
    expected = [*range(1049, 1299), *range(2049, 2299)]
    assert on.tolist() == expected
    # A higher threshold: the steps stay below it, the 1.4 s dip is armed but too short.
    _, flag = contact_loss_stream(fz, cmd, rule.with_threshold(0.15))
    assert np.flatnonzero(flag).tolist() == list(range(2149, 2399))


def test_rule_json_round_trip_and_errors(tmp_path: Path) -> None:
    rule = ContactLossRule(0.14, 0.25, 2.0, 0.4, 0.2, 500.0, command="target_force.z")
    assert ContactLossRule.from_json(rule.to_json(), "x") == rule
    assert (rule.arm, rule.hold) == (200, 100)
    with pytest.raises(CalibrationError, match=r"^c\.json: contact_loss must be an object"):
        ContactLossRule.from_json({"kind": "force_rate"}, "c.json")
    bad = rule.to_json()
    del bad["arm_s"]
    with pytest.raises(CalibrationError, match=r"^c\.json: contact_loss: bad or missing 'arm_s'"):
        ContactLossRule.from_json(bad, "c.json")
    bad = {**rule.to_json(), "hold_s": -1.0}
    with pytest.raises(CalibrationError, match=r"^c\.json: contact_loss: hold_s must be positive"):
        ContactLossRule.from_json(bad, "c.json")
    bad = {**rule.to_json(), "command": 3}
    with pytest.raises(CalibrationError, match=r"contact_loss: bad or missing 'command'"):
        ContactLossRule.from_json(bad, "c.json")
    cal = Calibration(IntegrationRule(-5.0, 0.01, 2.0), 1.0, contact_loss=rule)
    cal.save(tmp_path / "calibration.json")
    assert Calibration.load(tmp_path / "calibration.json").contact_loss == rule
    # An older calibration.json without the key has no rule.
    data = json.loads((tmp_path / "calibration.json").read_text())
    del data["contact_loss"]
    assert Calibration.from_json(data, "old.json").contact_loss is None


def _scored(name: str, duration_s: float = 20.0) -> ScoredEpisode:
    tick = np.arange(0.2, duration_s, 0.01)
    return ScoredEpisode(name, tick, np.zeros_like(tick), np.zeros(tick.shape, bool), duration_s)


def test_calibration_sets_the_threshold_from_the_normal_maxima(tmp_path: Path) -> None:
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    maxima = np.linspace(0.03, 0.13, 20)
    normal = [_scored(f"n{i}") for i in range(20)]
    event = _scored("e")
    event.events.append(("contact_loss", 5.0, 6.0))
    contact = [np.array([0.0, m, 0.5 * m]) for m in maxima]
    # 18 false alarms/h over 20 s episodes: alpha 0.1, the ceil(21 * 0.9) = 19th smallest.
    settings = CalibrationSettings(
        target_far_per_hour=18.0, contact_loss=ContactLossRule(), contact_loss_margin=0.5
    )
    cal = calibrate_scored(bundle, 100.0, normal, [event], settings, None, None, contact)
    assert cal.contact_loss is not None
    assert cal.contact_loss.threshold == pytest.approx(maxima[18] * 1.5)
    assert cal.method["contact_loss_margin"] == 0.5
    assert Calibration.load(bundle / "calibration.json").contact_loss == cal.contact_loss
    # A normal set that never unloads while armed gets the 20 ms floor, not a hair trigger.
    zero = [np.zeros(3) for _ in range(20)]
    cal = calibrate_scored(bundle, 100.0, normal, [event], settings, None, None, zero)
    assert cal.contact_loss is not None and cal.contact_loss.threshold == 0.02
    with pytest.raises(CalibrationError, match="unloaded-time statistic"):
        calibrate_scored(bundle, 100.0, normal, [event], settings)


def test_runtime_ors_the_rule_from_the_first_full_window(tmp_path: Path) -> None:
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    rule = ContactLossRule(0.05)  # the toy bundle has no command input: F_z < 1.5 N
    calibrate_by_hand(bundle, reference=-1e9, threshold=1.0, contact_loss=rule)
    rt = DetectorRuntime(bundle)
    fz, _ = _trace(3)
    force = np.zeros((fz.shape[0], 3))
    force[:, 2] = fz
    t_ns = np.arange(fz.shape[0], dtype=np.int64) * 1_000_000
    flags, parts = [], []
    for i in range(fz.shape[0]):
        flags.append(rt.update(int(t_ns[i]), np.zeros(6), force[i]).abnormal)
        parts.append(rt.contact_loss_on)
    _, batch = contact_loss_stream(fz, None, rule)
    assert np.array_equal(np.array(flags), batch) and flags == parts
    assert np.flatnonzero(flags)[0] == 1049
    # Fired inside the first window (L = 4 periods of 10 ms), the rule's flag is not raised.
    early = ContactLossRule(0.005, arm_s=0.005, hold_s=0.01)
    calibrate_by_hand(bundle, reference=-1e9, threshold=1.0, contact_loss=early)
    rt = DetectorRuntime(bundle)
    dip = np.full(60, 10.0)
    dip[10:30] = 0.0
    got = [
        rt.update(int(t_ns[i]), np.zeros(6), np.array([0, 0, dip[i]])).abnormal for i in range(60)
    ]
    _, unmasked = contact_loss_stream(dip, None, early)
    assert unmasked[:30].any() and not any(got)
    # A rule that reads a command the bundle is not fed cannot run.
    calibrate_by_hand(
        bundle, reference=-1e9, threshold=1.0, contact_loss=ContactLossRule(0.05, command="c")
    )
    with pytest.raises(BundleError, match="contact_loss reads command 'c'"):
        DetectorRuntime(bundle)


def _episode(name: str, fz: np.ndarray, events: list[tuple[str, float, float]]) -> EpisodeScores:
    """An EpisodeScores at 1 kHz whose learned score never flags (ticks every 10 ms)."""
    n = fz.shape[0]
    sample_s = np.arange(n) / 1000.0
    tick = np.arange(0.04, n / 1000.0, 0.01)
    scored = ScoredEpisode(name, tick, np.zeros_like(tick), np.zeros(tick.shape, bool), n / 1e3)
    scored.events.extend(events)
    ep = EpisodeScores(name, name, name, "flat", n / 1e3, list(events), scored)
    ep.streams = {"force_rate": Stream(sample_s, np.zeros(n))}
    ep.contact = ContactTrace(sample_s, fz, None)
    rng = np.random.default_rng(n)
    ep.if_ticks, ep.if_features = tick, rng.normal(0.0, 1.0, (tick.shape[0], 27))
    return ep


def test_evaluate_counts_a_contact_loss_longer_than_the_threshold() -> None:
    rule = ContactLossRule(0.12)
    cal = Calibration(
        IntegrationRule(-1e9, 0.01, 2.0),
        1.0,
        method={"alpha_episode_target": 0.1, "margin": 0.25, "contact_loss_margin": 0.25},
        contact_loss=rule,
    )
    fz = np.full(4000, 10.0)
    long_loss, short_loss = fz.copy(), fz.copy()
    long_loss[2000:2200] = 0.0  # 200 ms unloaded
    short_loss[2000:2100] = 0.0  # 100 ms unloaded
    normal = fz.copy()
    normal[1000:1100] = 0.0  # a 100 ms step down in a normal episode: no alarm
    evaluated = [
        _episode("long", long_loss, [("contact_loss", 2.0, 2.5)]),
        _episode("short", short_loss, [("contact_loss", 2.0, 2.5)]),
        _episode("normal", normal, []),
    ]
    reports, thresholds = judge(cal, evaluated, [_episode("cal", fz, [])])
    by_episode = {e["episode"]: e for e in reports["bundle"]["events"]}
    assert by_episode["long"]["detected"]
    assert by_episode["long"]["latency_ms"] == pytest.approx(119.0)
    assert not by_episode["short"]["detected"]
    assert reports["bundle"]["normal"]["false_alarms"] == 0
    assert reports["bundle_learned_only"]["summary"]["detected"] == 0
    assert thresholds["contact_loss"]["threshold"] == 0.12


def test_cli_calibrate_contact_loss_and_evaluate(tmp_path: Path) -> None:
    from tests.bundle_factory import OracleScorer, make_module_bundle

    bundle = make_module_bundle(tmp_path / "b", OracleScorer())
    cal_dir, held = tmp_path / "cal", tmp_path / "held"
    cal_dir.mkdir()
    held.mkdir()
    for seed in range(3):
        ep = make_episode(seed, 3.0)
        ep.columns["force.z"][1500 : 1540 + 10 * seed] = 0.0  # normal 40-60 ms step downs
        ep.metadata.update(rate_hz=1000.0, scenario="step")
        write_canonical(cal_dir / f"step_{seed}.parquet", ep)
    ep = make_episode(9, 3.0, anomalies=[Anomaly("force_step", 1.5)])
    write_canonical(cal_dir / "event.parquet", ep)
    ep = make_episode(10, 3.0, anomalies=[Anomaly("contact_loss", 1.5, 0.3)])
    write_canonical(held / "loss.parquet", ep)
    recipe = str(REPO / "datasets" / "sim.yaml")
    args = ["calibrate", str(bundle), "--normal", str(cal_dir), "--events", str(cal_dir)]
    args += ["--allow-few-normal"]
    args += ["--recipe", recipe, "--reports", str(tmp_path / "r"), "--jobs", "1"]
    res = CliRunner().invoke(build_app(), [*args, "--contact-loss"])
    assert res.exit_code == 0, res.output
    assert "contact loss: F_z < 1.5 N for >= 75 ms" in res.output
    saved = json.loads((bundle / "calibration.json").read_text())
    assert saved["contact_loss"]["command"] is None  # the bundle has no command input
    assert saved["contact_loss"]["threshold"] == pytest.approx(0.060 * 1.25)
    assert saved["method"]["contact_loss_normal_max_s"] == pytest.approx([0.04, 0.05, 0.06])
    out = tmp_path / "e.json"
    res = CliRunner().invoke(
        build_app(),
        ["evaluate", str(bundle), str(held), "--json", str(out), "--recipe", recipe, "--jobs", "1"],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    (event,) = data["detectors"]["bundle"]["events"]
    assert event["detected"] and event["latency_ms"] <= 80.0
    assert data["thresholds"]["contact_loss"]["threshold"] == pytest.approx(0.075)
    # Gated: the usual height and the floor's level come from the loaded normal samples (the
    # synthetic tool rides at -4 mm), the floor's window from --contact-loss-floor-s (2 s).
    gated = [*args, "--contact-loss", "--contact-loss-gate", "height_over_path"]
    res = CliRunner().invoke(build_app(), gated)
    assert res.exit_code == 0, res.output
    saved = json.loads((bundle / "calibration.json").read_text())["contact_loss"]
    assert saved["gate_offset"] == pytest.approx(-0.004) and saved["gate_floor_s"] == 2.0
    assert saved["gate_floor"] == pytest.approx(-0.004)
    res = CliRunner().invoke(build_app(), [*gated, "--contact-loss-floor-s", "0"])
    assert res.exit_code == 0, res.output
    off = json.loads((bundle / "calibration.json").read_text())["contact_loss"]
    assert off["gate_floor_s"] is None
    res = CliRunner().invoke(build_app(), [*gated, "--contact-loss-floor-s", "-1"])
    assert res.exit_code != 0
    assert res.output.strip().startswith("error: --contact-loss-floor-s must be 0 (off)")
    # The explained drop: no explained samples among these normals, so its floor, 0.4.
    res = CliRunner().invoke(
        build_app(), [*gated, "--contact-loss-drop", "--contact-loss-explained-drop"]
    )
    assert res.exit_code == 0, res.output
    saved = json.loads((bundle / "calibration.json").read_text())["contact_loss"]
    assert saved["explained_drop_threshold"] == MIN_EXPLAINED_DROP
    res = CliRunner().invoke(build_app(), [*gated, "--contact-loss-explained-drop"])
    assert res.exit_code != 0 and res.output.strip() == (
        "error: --contact-loss-explained-drop needs --contact-loss-drop and --contact-loss-gate"
    )


def _unloading(fall_ms: int, n: int = 3000, start: int = 1500) -> np.ndarray:
    """F_z (n,) [N] at 1 kHz pressed at 10 N, falling linearly to 0.2 N over fall_ms from
    `start`, unloaded for 300 ms, then pressed again."""
    fz = np.full(n, 10.0)
    fz[start : start + fall_ms] = np.linspace(10.0, 0.2, fall_ms)
    fz[start + fall_ms : start + fall_ms + 300] = 0.2
    return fz


@pytest.mark.parametrize("fall_ms", [5, 15, 60])
def test_drop_trigger_streaming_equals_batch(fall_ms: int) -> None:
    fz = _unloading(fall_ms)
    cmd = np.full_like(fz, 10.0)
    rule = ContactLossRule(0.15, command="target_force.z", drop_threshold=0.5)
    stat, flag = contact_loss_stream(fz, cmd, rule)
    s_stat, s_flag = _stream(rule, fz, cmd)
    assert np.array_equal(s_flag, flag) and np.array_equal(s_stat, stat)


def test_a_fast_unloading_fires_on_the_drop_a_gradual_one_waits_for_the_run() -> None:
    cmd = np.full(3000, 10.0)
    rule = ContactLossRule(0.15, command="target_force.z", drop_threshold=0.5)
    # Falls 9.8 N in 15 ms: the first unloaded sample (F_z < 3 N, about 10 ms in) has lost
    # about 7 N, 0.7 of the command, within 20 ms: fires there.
    fast_fz = _unloading(15)
    first = int(np.flatnonzero(fast_fz < 3.0)[0])
    _, fast = contact_loss_stream(fast_fz, cmd, rule)
    assert first - 1500 in (10, 11) and np.flatnonzero(fast)[0] == first
    # Falls over 60 ms: 20 ms lose 3.3 N < 0.5 x 10 N, so only the run length fires, on the
    # 150th unloaded sample (the first is about 43 ms into the fall).
    slow_fz = _unloading(60)
    first = int(np.flatnonzero(slow_fz < 3.0)[0])
    _, slow = contact_loss_stream(slow_fz, cmd, rule)
    assert first - 1500 in (42, 43) and np.flatnonzero(slow)[0] == first + 149
    # The never-firing statistics: the drop's maximum is what calibration reads.
    run, drop = contact_loss_statistics(_unloading(15), cmd, rule)
    assert drop.max() == pytest.approx(0.98, abs=0.01) and run.max() == pytest.approx(0.305)
    assert drop[:1500].max() == 0.0  # loaded samples never count
    # Without a command the drop is a fraction of drop_floor_n (5 N), unloaded below 1.5 N.
    _, no_cmd = contact_loss_stream(_unloading(15), None, replace(rule, command=None))
    assert no_cmd.any() and np.flatnonzero(no_cmd)[0] == 1500 + 13


def test_drop_json_and_calibration(tmp_path: Path) -> None:
    rule = ContactLossRule(0.14, command="target_force.z", drop_threshold=0.42)
    assert ContactLossRule.from_json(rule.to_json(), "x") == rule
    old = {k: v for k, v in rule.to_json().items() if not k.startswith("drop_")}
    assert ContactLossRule.from_json(old, "old.json").drop_threshold == math.inf
    assert ContactLossRule.from_json(ContactLossRule(0.1).to_json(), "x").drop_threshold == (
        math.inf
    )
    with pytest.raises(CalibrationError, match=r"^c\.json: contact_loss: drop_threshold must"):
        ContactLossRule.from_json({**rule.to_json(), "drop_threshold": -0.1}, "c.json")
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    normal = [_scored(f"n{i}") for i in range(20)]
    event = _scored("e")
    event.events.append(("contact_loss", 5.0, 6.0))
    runs = [np.array([0.0, 0.05]) for _ in range(20)]
    drops = [np.array([0.0, d]) for d in np.linspace(0.1, 0.3, 20)]
    settings = CalibrationSettings(
        target_far_per_hour=18.0,
        contact_loss=ContactLossRule(),
        contact_loss_drop=True,
        contact_loss_drop_margin=0.5,
    )
    cal = calibrate_scored(bundle, 100.0, normal, [event], settings, None, None, runs, drops)
    assert cal.contact_loss is not None
    assert cal.contact_loss.drop_threshold == pytest.approx(np.linspace(0.1, 0.3, 20)[18] * 1.5)
    assert cal.method["contact_loss_drop_margin"] == 0.5
    with pytest.raises(CalibrationError, match="drop statistic"):
        calibrate_scored(bundle, 100.0, normal, [event], settings, None, None, runs)
    # The explained drop, gated: the same conformal quantile and margin, never below 0.4.
    gated = replace(
        settings,
        contact_loss=ContactLossRule(gate="height_over_path"),
        contact_loss_explained_drop=True,
    )
    for top in (0.4, 0.2):  # the quantile (19th of 20 maxima) times 1.5: 0.58, 0.29 -> 0.4
        xdrops = [np.array([0.0, d]) for d in np.linspace(0.1, top, 20)]
        cal = calibrate_scored(
            bundle, 100.0, normal, [event], gated, None, None, runs, drops, xdrops
        )
        assert cal.contact_loss is not None
        q = np.linspace(0.1, top, 20)[18]
        expected = q * 1.5 if top == 0.4 else MIN_EXPLAINED_DROP
        assert cal.contact_loss.explained_drop_threshold == pytest.approx(expected)
    ungated = replace(gated, contact_loss=ContactLossRule())
    with pytest.raises(CalibrationError, match="explained drop needs the drop trigger, a gate"):
        calibrate_scored(bundle, 100.0, normal, [event], ungated, None, None, runs, drops, xdrops)


def _step_and_drop(n: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """(F_z (n,) [N], height over the path (n,) [m]) at 1 kHz: pressed at 10 N 4 mm into
    the surface; from 1000 ms the tool rides 12 mm up a threshold and falls off it at 1200 ms
    (unloaded 80 ms while it comes down); from 3000 ms the table falls away (unloaded 300 ms,
    the tool sinking below its path)."""
    fz = np.full(n, 10.0)
    height = np.full(n, -0.004)
    height[1000:1200] = 0.008
    height[1200:1280] = np.linspace(0.008, -0.004, 80)
    fz[1200:1215] = np.linspace(10.0, 0.2, 15)
    fz[1215:1280] = 0.2
    fz[3000:3015] = np.linspace(10.0, 0.2, 15)
    fz[3015:3300] = 0.2
    height[3000:3300] = np.linspace(-0.004, -0.03, 300)
    return fz, height


def test_the_gate_explains_coming_off_a_step_not_a_falling_table() -> None:
    fz, height = _step_and_drop()
    cmd = np.full_like(fz, 10.0)
    rule = ContactLossRule(0.05, command="target_force.z", drop_threshold=0.5)
    gated = replace(rule, gate="height_over_path", gate_m=0.005, gate_offset=-0.004)
    # Ungated, both unloadings fire on the drop, the first 10 ms after the fall starts.
    _, flag = contact_loss_stream(fz, cmd, rule)
    assert 1200 <= np.flatnonzero(flag)[0] <= 1215 and flag[3000:3020].any()
    # Gated, coming off the step (12 mm above the usual -4 mm) counts for neither trigger:
    # the drop never reaches it and the run restarts once the tool is back near its path.
    _, gflag = contact_loss_stream(fz, cmd, gated, height)
    assert not gflag[:2900].any()
    assert np.flatnonzero(gflag)[0] == np.flatnonzero(flag[2900:])[0] + 2900
    run, drop = contact_loss_statistics(fz, cmd, gated, height)
    # Once the tool is back within 5 mm of its average, the last of the fall is still in the
    # 20 ms window: a small drop, far below the threshold.
    assert drop[:2900].max() < 0.2 and 0.0 < run[:2900].max() < 0.05
    assert drop[3000:3300].max() > 0.9
    # A gate channel the rule names but is not given: ungated (evaluate refuses this case).
    _, missing = contact_loss_stream(fz, cmd, gated, None)
    assert np.array_equal(missing, flag)
    # The streaming form agrees sample for sample.
    cl = ContactLoss(gated)
    got = [cl.update(float(fz[i]), 10.0, float(height[i])) for i in range(fz.shape[0])]
    assert np.array_equal(np.array(got), gflag)


def test_the_gate_offset_is_calibrated_from_the_loaded_normal_samples() -> None:
    # A sponge 15 mm thicker than planned: every height is 15 mm up. With the usual height
    # left at 0 the falling table looks like coming off a step for its first 70 ms, so the rule
    # fires late, on the run; calibrated on the loaded samples (the median, -4 + 15 mm), it
    # fires exactly as before.
    fz, height = _step_and_drop()
    rule = ContactLossRule(0.05, drop_threshold=0.5, gate="height_over_path", gate_m=0.005)
    _, plain = contact_loss_stream(fz, None, replace(rule, gate_offset=-0.004), height)
    _, uncalibrated = contact_loss_stream(fz, None, rule, height + 0.015)
    first = int(np.flatnonzero(plain)[0])
    assert 3000 < first < 3020 and np.flatnonzero(uncalibrated)[0] > first + 50
    _, loaded = unloaded_loaded(fz, None, rule)
    offset = gate_offset([height + 0.015], [loaded])
    assert offset == pytest.approx(0.011)
    _, calibrated = contact_loss_stream(fz, None, replace(rule, gate_offset=offset), height + 0.015)
    assert np.array_equal(calibrated, plain)
    with pytest.raises(CalibrationError, match="needs loaded samples"):
        gate_offset([height], [np.zeros_like(loaded)])
    rule = replace(rule, gate_offset=offset)
    assert ContactLossRule.from_json(rule.to_json(), "x") == rule
    old = {k: v for k, v in rule.to_json().items() if not k.startswith("gate")}
    assert ContactLossRule.from_json(old, "old.json").gate is None
    with pytest.raises(CalibrationError, match=r"^c\.json: contact_loss: gate_m must"):
        ContactLossRule.from_json({**rule.to_json(), "gate_m": 0.0}, "c.json")


def test_runtime_reads_the_gate_from_aux(tmp_path: Path) -> None:
    fz, height = _step_and_drop()
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    rule = ContactLossRule(0.05, drop_threshold=0.5, gate="height_over_path", gate_offset=-0.004)
    calibrate_by_hand(bundle, reference=-1e9, threshold=1.0, contact_loss=rule)
    rt = DetectorRuntime(bundle)
    assert rt.aux_names == ("height_over_path",)
    force = np.zeros((fz.shape[0], 3))
    force[:, 2] = fz
    flags = [
        rt.update(i * 1_000_000, np.zeros(6), force[i], None, [float(height[i])]).abnormal
        for i in range(fz.shape[0])
    ]
    _, batch = contact_loss_stream(fz, None, rule, height)
    assert np.array_equal(np.array(flags), batch) and not any(flags[:2900])
    # Without the aux sample it names, every sample faults (abnormal, the safe side).
    rt.reset()
    det = rt.update(0, np.zeros(6), force[0])
    assert det.abnormal and "aux" in rt.last_fault


def test_airborne_for_arm_s_disarms_the_rule_so_the_touch_down_is_no_contact_loss() -> None:
    """Loaded 0.5 s (armed), carried 20 mm up for 0.4 s (explained: airborne once arm_s
    long), 30 ms back at the usual height before the sponge loads (the touch-down), loaded
    0.5 s, then a real 0.1 s loss."""
    parts = [(500, 10.0, -0.004), (400, 0.0, 0.02), (30, 0.0, -0.004), (500, 10.0, -0.004)]
    parts.append((100, 0.0, -0.006))
    fz = np.concatenate([np.full(n, f) for n, f, _ in parts])
    height = np.concatenate([np.full(n, h) for n, _, h in parts])
    rule = ContactLossRule(
        0.02, gate="height_over_path", gate_m=0.005, gate_offset=-0.004, arm_s=0.3
    )
    stat, flag = contact_loss_stream(fz, None, rule, height)
    touch_down = slice(900, 930)
    assert not flag[:1430].any() and stat[touch_down].max() == 0.0
    assert np.flatnonzero(flag)[0] == 1430 + 19  # the loss: 20 ms unloaded while armed
    # Carried up for less than arm_s (0.2 s), the rule stays armed: the touch-down fires it.
    short = np.concatenate([height[:700], height[900:]])
    _, short_flag = contact_loss_stream(np.concatenate([fz[:700], fz[900:]]), None, rule, short)
    assert np.flatnonzero(short_flag)[0] == 700 + 19
    cl = ContactLoss(rule)
    got = [cl.update(float(fz[i]), None, float(height[i])) for i in range(fz.shape[0])]
    assert np.array_equal(np.array(got), flag)


def test_a_table_falling_away_under_a_raised_step_top_is_caught() -> None:
    """Wiping on a step's top, 16 mm above the path: the table falls away and the tool,
    unloaded, is explained for 0.1 s until it has followed it below the gate; the rule,
    still armed, fires 20 ms later."""
    parts = [(500, 10.0, 0.016), (100, 0.0, 0.016), (100, 0.0, -0.01)]
    fz = np.concatenate([np.full(n, f) for n, f, _ in parts])
    height = np.concatenate([np.full(n, h) for n, _, h in parts])
    rule = ContactLossRule(
        0.02, gate="height_over_path", gate_m=0.005, gate_offset=-0.004, arm_s=0.3
    )
    _, flag = contact_loss_stream(fz, None, rule, height)
    assert np.flatnonzero(flag)[0] == 600 + 19
    cl = ContactLoss(rule)
    got = [cl.update(float(fz[i]), None, float(height[i])) for i in range(fz.shape[0])]
    assert np.array_equal(np.array(got), flag)


def _dropped_table_then_step() -> tuple[np.ndarray, np.ndarray]:
    """F_z (N,) [N] and height over path (N,) [m] at 1 kHz: loaded 1 s at the usual -4 mm; the
    table drops 26 mm (the tool unloaded 60 ms while it falls); loaded 1 s on the lowered table
    (-30 mm); 0.3 s on a 12 mm step there; coming off it, 40 ms unloaded while the tool sinks
    from -18 to -30 mm (slowly: its path is now 26 mm above it); loaded 1 s; a real loss on the
    lowered table (100 ms unloaded at -31 mm)."""
    parts = [
        (1000, 10.0, np.full(1000, -0.004)),
        (60, 0.2, np.linspace(-0.004, -0.03, 60)),
        (1000, 10.0, np.full(1000, -0.03)),
        (300, 10.0, np.full(300, -0.018)),
        (40, 0.2, np.linspace(-0.018, -0.03, 40)),
        (1000, 10.0, np.full(1000, -0.03)),
        (100, 0.2, np.full(100, -0.031)),
    ]
    fz = np.concatenate([np.full(n, f) for n, f, _ in parts])
    height = np.concatenate([h for _, _, h in parts])
    return fz, height


def test_the_gate_follows_a_table_that_has_dropped() -> None:
    fz, height = _dropped_table_then_step()
    cmd = np.full_like(fz, 10.0)
    fixed = ContactLossRule(
        0.02, command="target_force.z", gate="height_over_path", gate_m=0.005, gate_offset=-0.004
    )
    floored = replace(fixed, gate_floor_s=2.0, gate_floor=-0.004)
    _, flag = contact_loss_stream(fz, cmd, fixed, height)
    _, fflag = contact_loss_stream(fz, cmd, floored, height)
    rises = np.flatnonzero(np.diff(fflag.astype(int)) == 1) + 1
    # Both catch the drop on the same sample and the real loss on the lowered table ...
    assert flag[1019] and np.array_equal(fflag[:2060], flag[:2060])
    assert list(rises) == [1019, 3400 + 19]
    # ... but only the floored gate explains coming off the step there (23 of its 40 ms are
    # 5 mm or more above the lowered table; the 17 ms after them are too short to fire).
    assert flag[2360:2400].any() and not fflag[2060:3400].any()
    cl = ContactLoss(floored)
    got = [cl.update(float(fz[i]), 10.0, float(height[i])) for i in range(fz.shape[0])]
    assert np.array_equal(np.array(got), fflag)
    # The floor is the least loaded height of the last 2 s: the lowered table from its first
    # loaded sample, the usual level again 2 s after the tool was last loaded low.
    _, loaded = unloaded_loaded(fz, cmd, floored)
    floor = gate_floor_series(height, loaded, floored)
    assert floor[1059] == -0.004 and floor[1060] == -0.03  # the falling samples are unloaded
    assert gate_floor_level([height[:1000]], [loaded[:1000]], [loaded[:1000]], floored) == -0.004


def test_the_floor_never_raises_the_usual_height() -> None:
    """3 s on a step's top (longer than the floor's window), then coming off it: explained,
    with the floor as without it, since a floor above its level changes nothing."""
    parts = [(3000, 10.0, np.full(3000, 0.012)), (60, 0.2, np.linspace(0.012, -0.004, 60))]
    parts.append((500, 10.0, np.full(500, -0.004)))
    fz = np.concatenate([np.full(n, f) for n, f, _ in parts])
    height = np.concatenate([h for _, _, h in parts])
    fixed = ContactLossRule(0.02, gate="height_over_path", gate_m=0.005, gate_offset=-0.004)
    floored = replace(fixed, gate_floor_s=2.0, gate_floor=-0.004)
    _, flag = contact_loss_stream(fz, None, fixed, height)
    _, fflag = contact_loss_stream(fz, None, floored, height)
    assert not flag.any() and not fflag.any()
    # The same without the step: the come-down fires, floor or not.
    _, low = contact_loss_stream(fz, None, floored, height - 0.016)
    assert low.any()


def test_trailing_min_is_the_windowed_minimum() -> None:
    rng = np.random.default_rng(3)
    for n, w in [(1, 4), (5, 4), (8, 4), (9, 4), (1000, 7), (997, 50), (50, 1)]:
        x = rng.normal(size=n)
        expected = np.array([x[max(0, i - w + 1) : i + 1].min() for i in range(n)])
        assert np.array_equal(trailing_min(x, w), expected), (n, w)


def test_the_floor_round_trips_and_bad_values_are_one_error() -> None:
    rule = ContactLossRule(
        0.02, gate="height_over_path", gate_offset=-0.004, gate_floor_s=2.0, gate_floor=-0.005
    )
    assert ContactLossRule.from_json(rule.to_json(), "x") == rule
    assert rule.floor_window == 2000
    old = {k: v for k, v in rule.to_json().items() if not k.startswith("gate_floor")}
    assert ContactLossRule.from_json(old, "old.json").gate_floor_s is None
    with pytest.raises(CalibrationError, match=r"^c\.json: contact_loss: gate_floor_s must"):
        ContactLossRule.from_json({**rule.to_json(), "gate_floor_s": -1.0}, "c.json")
    with pytest.raises(CalibrationError, match=r"^c\.json: contact_loss: gate_floor must"):
        ContactLossRule.from_json({**rule.to_json(), "gate_floor": float("nan")}, "c.json")


def _raised_top_then(fall_ms: int) -> tuple[np.ndarray, np.ndarray]:
    """F_z (N,) [N] and height (N,) [m]: loaded 0.5 s on a step's top 16 mm above the path,
    then unloading over fall_ms samples (linearly, 10 N -> 0.2 N; fall_ms 1: from 10 N to
    0.2 N in one sample) while still on top until sample 600, then
    below the path (a table falling away, fall_ms 1; coming off the step slowly, fall_ms 60)."""
    fz = np.concatenate([np.full(500, 10.0), np.linspace(10.0, 0.2, fall_ms), np.full(300, 0.2)])
    height = np.concatenate([np.full(600, 0.016), np.full(fz.shape[0] - 600, -0.01)])
    return fz, height


def test_an_explained_fast_drop_fires_a_gradual_one_does_not() -> None:
    rule = ContactLossRule(
        0.02,
        command="target_force.z",
        drop_threshold=0.5,
        gate="height_over_path",
        gate_m=0.005,
        gate_offset=-0.004,
    )
    fast = replace(rule, explained_drop_threshold=0.41)
    fz, height = _raised_top_then(1)
    cmd = np.full_like(fz, 10.0)
    _, late = contact_loss_stream(fz, cmd, rule, height)
    _, early = contact_loss_stream(fz, cmd, fast, height)
    # Without it the rule waits until the tool has sunk below the gate (20 ms after 600).
    # With it, on the first unloaded sample (501), which lost 0.98 of the command at once.
    assert np.flatnonzero(late)[0] == 619 and np.flatnonzero(early)[0] == 501
    assert explained_drops(fz, cmd, rule, height)[501] == pytest.approx(0.98)
    # Coming off the top losing 0.16 of the command per 10 ms (0.33 in the 20 ms window):
    # explained throughout, below the threshold, so the flag is the same as without it.
    slow_fz, slow_h = _raised_top_then(60)
    slow_cmd = np.full_like(slow_fz, 10.0)
    _, plain = contact_loss_stream(slow_fz, slow_cmd, rule, slow_h)
    _, with_x = contact_loss_stream(slow_fz, slow_cmd, fast, slow_h)
    assert np.array_equal(plain, with_x)
    assert 0.3 < explained_drops(slow_fz, slow_cmd, rule, slow_h).max() < 0.41
    for f, h in ((fz, height), (slow_fz, slow_h)):
        _, batch = contact_loss_stream(f, np.full_like(f, 10.0), fast, h)
        cl = ContactLoss(fast)
        got = [cl.update(float(f[i]), 10.0, float(h[i])) for i in range(f.shape[0])]
        assert np.array_equal(np.array(got), batch)


def test_the_explained_drop_round_trips_and_is_calibrated_with_a_floor(tmp_path: Path) -> None:
    rule = ContactLossRule(0.02, drop_threshold=0.2, gate="height_over_path")
    fast = replace(rule, explained_drop_threshold=0.45)
    assert ContactLossRule.from_json(fast.to_json(), "x") == fast
    assert ContactLossRule.from_json(rule.to_json(), "x").explained_drop_threshold == math.inf
    with pytest.raises(CalibrationError, match=r"^c\.json: .*explained_drop_threshold must be"):
        ContactLossRule.from_json({**fast.to_json(), "explained_drop_threshold": 0.0}, "c.json")
    assert rule.never_firing() == replace(fast.never_firing(), explained_drop_threshold=math.inf)
