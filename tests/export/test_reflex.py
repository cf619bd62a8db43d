"""Force-rate reflex and its friction cone: streaming equals the batch statistic, the runtime ORs
it, JSON round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from export.calibration.baselines import (
    cone_cop_stream,
    cone_motion_stream,
    force_rate_stream,
    friction_cone_stream,
)
from export.calibration.evaluate import with_cone
from export.errors import BundleError, CalibrationError
from export.runtime.detector import DetectorRuntime
from export.runtime.reflex import ForceRateReflex, ReflexRule, off_motion
from export.runtime.threshold import Calibration
from pipeline.episode import EpisodeLog
from tests.bundle_factory import calibrate_by_hand, make_toy_bundle


def _force_log(seed: int, n: int = 2000) -> EpisodeLog:
    """1 kHz noisy force with a 6 N step at 0.8 s and a 3 N ramp over 0.1 s at 1.5 s."""
    rng = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    f = rng.normal(0.0, 0.05, (n, 3))
    f[:, 2] += 10.0
    f[800:, 2] += 6.0
    f[1500:1600, 0] += np.linspace(0.0, 3.0, 100)
    f[1600:, 0] += 3.0
    return EpisodeLog(t_ns, {"force.x": f[:, 0], "force.y": f[:, 1], "force.z": f[:, 2]})


@pytest.mark.parametrize("threshold", [25.0, 300.0, 500.0])
def test_streaming_reflex_matches_the_batch_statistic(threshold: float) -> None:
    log = _force_log(3)
    batch = force_rate_stream(log).s >= threshold
    reflex = ForceRateReflex(ReflexRule(threshold))
    force = log.stack(["force.x", "force.y", "force.z"])
    stream = np.array([reflex.update(force[i]) for i in range(len(log))])
    assert np.array_equal(stream, batch)
    if threshold == 500.0:  # only the step: 600 N/s for 10 samples, held 10 ms -> 1 sample
        assert np.flatnonzero(stream).tolist() == [809]


def test_reflex_rule_json_round_trip_and_errors() -> None:
    rule = ReflexRule(420.0, lag_s=0.02, persist_s=0.005, feed_rate_hz=500.0)
    assert ReflexRule.from_json(rule.to_json(), "x") == rule
    assert (rule.lag, rule.persist) == (10, 2)
    with pytest.raises(CalibrationError, match=r"c\.json: reflex must be an object"):
        ReflexRule.from_json({"kind": "magnitude"}, "c.json")
    with pytest.raises(CalibrationError, match=r"c\.json: reflex: bad or missing 'lag_s'"):
        ReflexRule.from_json({"kind": "force_rate", "threshold": 1.0}, "c.json")


def test_runtime_ors_the_reflex_with_the_learned_flag(tmp_path: Path) -> None:
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    # A reference far below every score: the learned flag never rises, only the reflex can.
    calibrate_by_hand(bundle, reference=-1e9, threshold=1.0, reflex_threshold=300.0)
    cal = Calibration.load(bundle / "calibration.json")
    assert cal.reflex is not None and cal.reflex.threshold == 300.0
    rt = DetectorRuntime(bundle)
    log = _force_log(4)
    force = log.stack(["force.x", "force.y", "force.z"])
    flags = []
    for i in range(len(log)):
        det = rt.update(int(log.t_ns[i]), np.zeros(6), force[i])
        flags.append(det.abnormal)
    on = np.flatnonzero(flags)
    assert on.size > 0 and 808 <= on[0] <= 810  # the step, 10 ms after it began
    assert not any(flags[:800]) and not any(flags[830:1500])
    # A jump inside the first window (the first L = 4 periods, 40 ms) finds the reflex unarmed.
    rt.reset()
    early = force.copy()
    early[10:, 2] += 6.0
    armed_at = [rt.update(int(log.t_ns[i]), np.zeros(6), early[i]).abnormal for i in range(60)]
    assert not any(armed_at)
    # Without the reflex the same bundle and samples raise nothing.
    calibrate_by_hand(bundle, reference=-1e9, threshold=1.0)
    rt = DetectorRuntime(bundle)
    assert not any(
        rt.update(int(log.t_ns[i]), np.zeros(6), force[i]).abnormal for i in range(len(log))
    )


def _push_log(seed: int, n: int = 2000) -> EpisodeLog:
    """1 kHz wiping force (F_z 10 N, friction F_x 3 N) with a sideways push (F_x ramps to
    +25 N over 0.2 s from 0.8 s, held until 1.2 s) and a lift-off (F_z 1 N, F_x 5 N) from
    1.5 s."""
    rng = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    f = rng.normal(0.0, 0.05, (n, 3))
    f[:, 0] += 3.0
    f[:, 2] += 10.0
    f[800:1000, 0] += np.linspace(0.0, 22.0, 200)
    f[1000:1200, 0] += 22.0
    f[1500:, 2] = 1.0
    f[1500:, 0] = 5.0
    return EpisodeLog(t_ns, {"force.x": f[:, 0], "force.y": f[:, 1], "force.z": f[:, 2]})


@pytest.mark.parametrize("cone", [0.5, 1.0, 2.0])
def test_streaming_friction_cone_matches_the_batch_statistic(cone: float) -> None:
    log = _push_log(5)
    batch = friction_cone_stream(log, 0.02, 3.0).s >= cone
    reflex = ForceRateReflex(ReflexRule(1e12, cone_threshold=cone))  # the rate never fires
    force = log.stack(["force.x", "force.y", "force.z"])
    stream = np.array([reflex.update(force[i]) for i in range(len(log))])
    assert np.array_equal(stream, batch)
    on = np.flatnonzero(stream)
    # The push: F_x / F_z crosses `cone` on the ramp (0.11 N per ms) and holds 20 ms; the
    # lift-off's 5 N at F_z = 1 N (under min_force 3 N) counts 0, friction (0.3) never fires.
    crossing = 800 + int(np.ceil((cone * 10.0 - 3.0) / 0.11))
    assert crossing + 17 <= on[0] <= crossing + 22, (on[0], crossing)
    assert on[-1] < 1220 and not stream[:800].any() and not stream[1250:].any()


def test_reflex_cone_json_round_trip_and_errors() -> None:
    rule = ReflexRule(420.0, cone_threshold=1.8, cone_persist_s=0.03, cone_min_force=2.0)
    data = rule.to_json()
    assert data["cone"]["threshold"] == 1.8
    assert ReflexRule.from_json(data, "x") == rule
    assert rule.cone_persist == 30
    assert "cone" not in ReflexRule(420.0).to_json()  # older files: no friction cone
    assert ReflexRule.from_json(ReflexRule(420.0).to_json(), "x").cone_threshold is None
    bad = {**data, "cone": {"threshold": 1.8, "persist_s": 0.03}}
    with pytest.raises(
        CalibrationError, match=r"c\.json: reflex\.cone: bad or missing 'min_force'"
    ):
        ReflexRule.from_json(bad, "c.json")
    bad = {**data, "cone": {"threshold": -1.0, "persist_s": 0.03, "min_force": 2.0}}
    with pytest.raises(CalibrationError, match=r"c\.json: reflex\.cone needs threshold"):
        ReflexRule.from_json(bad, "c.json")


def test_runtime_raises_the_friction_cone_as_the_reflex(tmp_path: Path) -> None:
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    calibrate_by_hand(
        bundle, reference=-1e9, threshold=1.0, reflex=ReflexRule(1e12, cone_threshold=1.0)
    )
    rt = DetectorRuntime(bundle)
    log = _push_log(6)
    force = log.stack(["force.x", "force.y", "force.z"])
    dets = [rt.update(int(log.t_ns[i]), np.zeros(6), force[i]) for i in range(len(log))]
    on = np.flatnonzero([d.abnormal for d in dets])
    assert on.size and 880 <= on[0] <= 886 and on[-1] < 1220  # crossing at 864 + 20 ms
    assert {d.trigger for d in dets if d.abnormal} == {"reflex"}
    # The cone reads force.x/y/z in that order: a bundle with other channels refuses it.
    other = make_toy_bundle(tmp_path / "z", L=4)
    manifest = json.loads((other / "bundle.json").read_text())
    manifest["inputs"]["force"]["channels"].reverse()
    (other / "bundle.json").write_text(json.dumps(manifest))
    calibrate_by_hand(
        other, reference=-1e9, threshold=1.0, reflex=ReflexRule(1e12, cone_threshold=1.0)
    )
    with pytest.raises(
        BundleError, match=r"friction cone reads \['force.x', 'force.y', 'force.z'\]"
    ):
        DetectorRuntime(other)


def _two_pushes(gap_s: float, n: int = 4000) -> EpisodeLog:
    """1 kHz wiping force (F_z 10 N, F_x 3 N) with two sideways pushes of 0.3 s (F_x + 25 N),
    the first from 0.8 s, the second gap_s after the first ends."""
    rng = np.random.default_rng(7)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    f = rng.normal(0.0, 0.05, (n, 3))
    f[:, 0] += 3.0
    f[:, 2] += 10.0
    second = 1100 + round(gap_s * 1000)
    for start in (800, second):
        f[start : start + 300, 0] += 25.0
    return EpisodeLog(t_ns, {"force.x": f[:, 0], "force.y": f[:, 1], "force.z": f[:, 2]})


@pytest.mark.parametrize(("gap_s", "second"), [(0.8, False), (2.0, True)])
def test_friction_cone_rearms_only_after_the_gains_are_back(
    tmp_path: Path, gap_s: float, second: bool
) -> None:
    """Disarmed for cone_rearm_s (1.5 s) after the last flag: a second push 0.8 s after the
    first one's flag is not flagged, one 2 s after is; the batch form agrees sample for sample."""
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    rule = ReflexRule(1e12, cone_threshold=1.0, cone_rearm_s=1.5)
    calibrate_by_hand(bundle, reference=-1e9, threshold=1.0, reflex=rule)
    rt = DetectorRuntime(bundle)
    log = _two_pushes(gap_s)
    force = log.stack(["force.x", "force.y", "force.z"])
    flags = np.array(
        [rt.update(int(log.t_ns[i]), np.zeros(6), force[i]).abnormal for i in range(len(log))]
    )
    on = np.flatnonzero(flags)
    assert 819 <= on[0] <= 821 and on[on < 1500][-1] == 1099  # the first push, held 20 ms
    assert flags[1100 + round(gap_s * 1000) :].any() == second
    cone = friction_cone_stream(log, 0.02, 3.0)
    batch = with_cone(cone.tick_s, np.zeros(len(log), dtype=bool), cone.s >= 1.0, 1.5)
    assert np.array_equal(batch, flags)
    # Always armed (older calibration files): both pushes.
    assert with_cone(cone.tick_s, np.zeros(len(log), dtype=bool), cone.s >= 1.0, None)[
        1100 + round(gap_s * 1000) :
    ].any()


# --- the cone's motion and centre-of-pressure parts -----------------------------------------


def _motion_log(seed: int, n: int = 2400) -> EpisodeLog:
    """1 kHz wiping along +x at 0.1 m/s (F_z 10 N, friction F_x +6 N along the motion), with a
    push across the motion (F_y + 8 N, 0.8-1.1 s), a stop (speed 0, F_x 6 N, 1.3-1.5 s) and a
    force against the motion (F_x -8 N, 1.8-2.1 s)."""
    rng = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    f = rng.normal(0.0, 0.05, (n, 3))
    f[:, 0] += 6.0
    f[:, 2] += 10.0
    v = np.zeros((n, 6))
    v[:, 0] = 0.1 + rng.normal(0.0, 0.002, n)
    f[800:1100, 1] += 8.0
    v[1300:1500, 0] = 0.0
    f[1800:2100, 0] = -8.0 + rng.normal(0.0, 0.05, 300)
    cols = {"force.x": f[:, 0], "force.y": f[:, 1], "force.z": f[:, 2]}
    cols.update({"lin_vel.x": v[:, 0], "lin_vel.y": v[:, 1]})
    return EpisodeLog(t_ns, cols)


def test_off_motion_is_the_lateral_force_friction_does_not_explain() -> None:
    assert off_motion(6.0, 0.0, 0.1, 0.0, 0.01) == 0.0  # friction along the motion
    assert off_motion(6.0, 8.0, 0.1, 0.0, 0.01) == pytest.approx(8.0)  # across it
    assert off_motion(-8.0, 0.0, 0.1, 0.0, 0.01) == pytest.approx(8.0)  # against it
    assert off_motion(3.0, 4.0, 0.0, 0.005, 0.01) == pytest.approx(5.0)  # too slow: all of it
    # The frame does not matter: the same forces with the motion along y.
    assert off_motion(0.0, 6.0, 0.0, 0.1, 0.01) == 0.0
    assert off_motion(-8.0, 6.0, 0.0, 0.1, 0.01) == pytest.approx(8.0)


@pytest.mark.parametrize("level", [0.5, 0.7, 1.2])
def test_streaming_cone_motion_matches_the_batch_statistic(level: float) -> None:
    log = _motion_log(8)
    batch = cone_motion_stream(log, 0.02, 3.0, 0.01).s >= level
    # The plain cone's level is out of reach: only the motion part can fire.
    rule = ReflexRule(1e12, cone_threshold=100.0, cone_motion_threshold=level)
    reflex = ForceRateReflex(rule)
    force = log.stack(["force.x", "force.y", "force.z"])
    vel = log.stack(["lin_vel.x", "lin_vel.y"])
    stream = np.array([reflex.update(force[i], True, vel[i].tolist()) for i in range(len(log))])
    assert np.array_equal(stream, batch)
    on = np.flatnonzero(stream)
    if level == 0.7:
        # Across (0.8) and against (0.8) the motion fire 20 ms in; friction along the motion
        # (0.6 of F_z) never does, nor the stop's 0.6 (all of |F_xy| counts there).
        assert set(on.tolist()) == set(range(819, 1100)) | set(range(1819, 2100))
    if level == 0.5:
        assert stream[1319:1500].all()  # stopped: the plain ratio 0.6 counts
    if level == 1.2:
        assert not on.size
    with pytest.raises(ValueError, match="needs the tool velocity"):
        ForceRateReflex(rule).update(force[0])


def _cop_log(seed: int, n: int = 2000) -> EpisodeLog:
    """1 kHz wiping (F_z 10 N, |m_xy| 0.05 N m: centre of pressure 5 mm off the tool point)
    with a moment ramp to 1.5 N m over 0.3 s from 0.8 s (a pull on the tool body) held to 1.2 s,
    and a lift-off (F_z 1 N, m_x 0.3 N m) from 1.5 s."""
    rng = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    f = rng.normal(0.0, 0.05, (n, 3))
    f[:, 2] += 10.0
    m = rng.normal(0.0, 0.005, (n, 2))
    m[:, 0] += 0.05
    m[800:1100, 1] += np.linspace(0.0, 1.5, 300)
    m[1100:1200, 1] += 1.5
    f[1500:, 2] = 1.0
    m[1500:, 0] = 0.3
    cols = {"force.x": f[:, 0], "force.y": f[:, 1], "force.z": f[:, 2]}
    cols.update({"torque.x": m[:, 0], "torque.y": m[:, 1]})
    return EpisodeLog(t_ns, cols)


@pytest.mark.parametrize("level", [0.02, 0.06, 0.2])
def test_streaming_cone_cop_matches_the_batch_statistic(level: float) -> None:
    log = _cop_log(9)
    batch = cone_cop_stream(log, 0.02, 3.0).s >= level
    reflex = ForceRateReflex(ReflexRule(1e12, cone_threshold=100.0, cone_cop_threshold=level))
    force = log.stack(["force.x", "force.y", "force.z"])
    torque = log.stack(["torque.x", "torque.y"])
    stream = np.array(
        [reflex.update(force[i], True, None, torque[i].tolist()) for i in range(len(log))]
    )
    assert np.array_equal(stream, batch)
    on = np.flatnonzero(stream)
    if level == 0.2:  # 1.5 N m at 10 N: the centre of pressure stays within 15 cm
        assert not on.size
        return
    # The ramp (5 mN m per ms) moves the centre of pressure past `level`, held 20 ms; the
    # lift-off's 0.3 N m at F_z 1 N (under min_force) counts 0.
    crossing = 800 + int(np.ceil(np.sqrt(max(level * 10.0, 0.05) ** 2 - 0.05**2) / 0.005))
    assert crossing + 15 <= on[0] <= crossing + 25, (on[0], crossing)
    assert on[-1] < 1220 and not stream[:800].any() and not stream[1250:].any()


def test_reflex_cone_parts_json_round_trip_and_errors() -> None:
    rule = ReflexRule(
        420.0, cone_threshold=1.8, cone_motion_threshold=1.0, cone_min_speed=0.02,
        cone_cop_threshold=0.06,
    )  # fmt: skip
    data = rule.to_json()
    assert data["cone"]["motion"]["threshold"] == 1.0 and data["cone"]["cop"]["threshold"] == 0.06
    assert ReflexRule.from_json(data, "x") == rule
    plain = ReflexRule(420.0, cone_threshold=1.8).to_json()
    assert "motion" not in plain["cone"] and "cop" not in plain["cone"]  # older files
    bad = {**data, "cone": {**data["cone"], "motion": {"threshold": 1.0}}}
    with pytest.raises(
        CalibrationError, match=r"c\.json: reflex\.cone\.motion: bad or missing 'min_speed'"
    ):
        ReflexRule.from_json(bad, "c.json")
    bad = {**data, "cone": {**data["cone"], "cop": {"threshold": 0.0}}}
    with pytest.raises(CalibrationError, match=r"c\.json: reflex\.cone\.cop needs threshold > 0"):
        ReflexRule.from_json(bad, "c.json")


def test_runtime_feeds_the_cone_parts_velocity_and_aux_torque(tmp_path: Path) -> None:
    bundle = make_toy_bundle(tmp_path / "b", L=4)
    rule = ReflexRule(1e12, cone_threshold=100.0, cone_cop_threshold=0.06)
    calibrate_by_hand(bundle, reference=-1e9, threshold=1.0, reflex=rule)
    rt = DetectorRuntime(bundle)
    assert rt.aux_names == ("torque.x", "torque.y")
    log = _cop_log(10)
    force = log.stack(["force.x", "force.y", "force.z"])
    torque = log.stack(["torque.x", "torque.y"])
    dets = [
        rt.update(int(log.t_ns[i]), np.zeros(6), force[i], aux=torque[i]) for i in range(len(log))
    ]
    flags = np.array([d.abnormal for d in dets])
    batch = cone_cop_stream(log, 0.02, 3.0).s >= 0.06
    batch[:4] = False  # the runtime arms the reflex once its first window (L samples) is full
    assert np.array_equal(flags, batch) and flags.any()
    assert {d.trigger for d in dets if d.abnormal} == {"reflex"}
    rt.reset()
    missing = rt.update(0, np.zeros(6), force[0])
    assert missing.trigger == "fault" and "torque.x" in (rt.last_fault or "")
    # The motion part reads lin_vel.x, lin_vel.y first: a bundle with another order refuses it.
    other = make_toy_bundle(tmp_path / "z", L=4)
    manifest = json.loads((other / "bundle.json").read_text())
    manifest["inputs"]["velocity"]["channels"].reverse()
    (other / "bundle.json").write_text(json.dumps(manifest))
    motion = ReflexRule(1e12, cone_threshold=100.0, cone_motion_threshold=1.0)
    calibrate_by_hand(other, reference=-1e9, threshold=1.0, reflex=motion)
    with pytest.raises(BundleError, match=r"motion part reads \['lin_vel.x', 'lin_vel.y'\]"):
        DetectorRuntime(other)
