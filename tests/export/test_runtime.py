"""The detector runtime on real ONNX files: decimation, scores, fail-safes, tamper checks."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from export.errors import BundleError, CalibrationError, TamperedBundleError
from export.runtime.bundle import (
    BUNDLE_FILE,
    CALIBRATION_FILE,
    ONNX_FILE,
    load_bundle,
    register_file,
)
from export.runtime.detection import Detector
from export.runtime.detector import DetectorRuntime, decimate
from export.runtime.threshold import AbnormalIntegrator, Calibration, IntegrationRule, integrate
from tests.bundle_factory import (
    NanAboveScorer,
    calibrate_by_hand,
    failing_onnx_bytes,
    make_module_bundle,
    make_toy_bundle,
    toy_score,
    write_bundle_dir,
)

REPO = Path(__file__).resolve().parents[2]
L = 4
RATE = 100.0
MS = 1_000_000


@pytest.fixture(scope="module")
def toy_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_toy_bundle(tmp_path_factory.mktemp("toy") / "bundle", L=L, rate_hz=RATE)


@pytest.fixture
def bundle(toy_bundle: Path, tmp_path: Path) -> Path:
    """A private copy of the toy bundle (tests may tamper with it)."""
    out = tmp_path / "bundle"
    out.mkdir()
    for f in toy_bundle.iterdir():
        (out / f.name).write_bytes(f.read_bytes())
    return out


def _samples(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n, dtype=np.int64) * MS + 3 * MS  # 1 kHz, not aligned to a period start
    vel = rng.normal(0.0, 0.05, (n, 6))
    force = np.stack(
        [rng.normal(0, 1, n), rng.normal(0, 1, n), 10.0 + 10.0 * vel[:, 0] + rng.normal(0, 0.3, n)],
        axis=1,
    )
    return t, vel, force


def test_scores_are_those_of_period_averages(bundle: Path) -> None:
    rt = DetectorRuntime(bundle, require_calibration=False)
    detector: Detector = rt  # fed through the controller's protocol (checked by mypy)
    rng = np.random.default_rng(0)
    t, vel, force = _samples(200, rng)
    got = []
    for i in range(t.shape[0]):
        before = rt.ticks
        det = detector.update(int(t[i]), vel[i], force[i])
        if rt.ticks != before:
            assert rt.last_tick_ns == t[i]  # scored on the arrival of the next period's sample
            got.append((rt.last_window_ns, det.score))
    stamps, v_avg = decimate(t, vel, rt.period_ns)
    _, f_avg = decimate(t, force, rt.period_ns)
    # Ticks start once L periods are complete; each scores the last L period averages.
    assert len(got) == stamps.shape[0] - L + 1
    for k, (stamp, score) in enumerate(got):
        j = k + L - 1
        assert stamp == stamps[j]
        assert score == pytest.approx(
            toy_score(v_avg[j - L + 1 : j + 1], f_avg[j - L + 1 : j + 1]), rel=1e-4, abs=1e-5
        )


def test_decimate_averages_each_period() -> None:
    t = np.arange(0, 30) * MS
    x = np.arange(30, dtype=np.float64)[:, None]
    stamps, avg = decimate(t, x, 10 * MS)
    # Bins are centred on the grid k * 10 ms: [-5, 5), [5, 15), [15, 25); [25, 35) is open.
    assert stamps.tolist() == [0, 10 * MS, 20 * MS]
    assert avg[:, 0].tolist() == [2.0, 9.5, 19.5]


def test_integration_rule_rises_on_shortfall_and_climbs_back() -> None:
    rule = IntegrationRule(score_reference=-10.0, dt_s=0.01, cap=1.0)
    scores = np.array([0.0] * 5 + [-60.0] * 10 + [0.0] * 100)
    a = integrate(scores, rule)
    assert a[:5].tolist() == [0.0] * 5
    assert a[5] == pytest.approx(0.5)  # (ref - score) * dt = 50 * 0.01
    assert a[14] == pytest.approx(1.0)  # capped
    assert a[15] == pytest.approx(0.9)  # surplus 10 nat * 0.01 s
    assert a[-1] == 0.0
    stream = AbnormalIntegrator(rule)
    assert [stream.step(float(s)) for s in scores] == pytest.approx(a.tolist())


def test_reset_at_restarts_the_integral_when_the_flag_clears() -> None:
    """With reset_at = threshold the flag clears on the same tick as without it, A is then 0,
    and a marginal shortfall that re-crossed the threshold before does not."""
    threshold = 0.8
    plain = IntegrationRule(score_reference=-10.0, dt_s=0.01, cap=1.0)
    reset = IntegrationRule(score_reference=-10.0, dt_s=0.01, cap=1.0, reset_at=threshold)
    # An event (capped), a decay through the threshold, then marginal shortfall (5 nat, 10 ticks).
    scores = np.array([-60.0] * 10 + [0.0] * 3 + [-15.0] * 10 + [0.0] * 100)
    a_plain, a_reset = integrate(scores, plain), integrate(scores, reset)
    on_plain, on_reset = a_plain >= threshold, a_reset >= threshold
    clear = int(np.flatnonzero(on_plain[:-1] & ~on_plain[1:])[0]) + 1
    assert on_reset[:clear].tolist() == on_plain[:clear].tolist() and not on_reset[clear]
    assert a_reset[clear] == 0.0 and a_plain[clear] == pytest.approx(0.7)
    assert _rises(on_plain) == 2 and _rises(on_reset) == 1  # the marginal re-cross is gone
    assert a_reset.max(initial=0.0) == pytest.approx(1.0)
    stream = AbnormalIntegrator(reset)
    assert [stream.step(float(s)) for s in scores] == pytest.approx(a_reset.tolist())


def _rises(on: np.ndarray) -> int:
    """Rising edges of a flag series (K,), one at the start when it begins on."""
    return int(np.count_nonzero(on[1:] & ~on[:-1])) + int(on[0])


def test_reset_at_round_trips_in_calibration_json() -> None:
    rule = IntegrationRule(score_reference=-10.0, dt_s=0.01, cap=2.0, reset_at=1.0)
    cal = Calibration(rule=rule, threshold=1.0)
    assert cal.to_json()["integration_rule"]["reset_at"] == 1.0
    assert Calibration.from_json(cal.to_json(), "c.json").rule == rule
    old = cal.to_json()
    del old["integration_rule"]["reset_at"]  # a calibration.json from before the key
    assert Calibration.from_json(old, "c.json").rule.reset_at == math.inf
    bad = cal.to_json()
    bad["integration_rule"]["reset_at"] = -1.0
    with pytest.raises(CalibrationError, match=r"c\.json: integration_rule reset_at must be > 0"):
        Calibration.from_json(bad, "c.json")


def test_flag_follows_threshold_and_clears_after_event(bundle: Path) -> None:
    # Toy scores of normal samples are about -0.5 * L * 0.3^2 / 10 ~ -0.02 nat.
    calibrate_by_hand(bundle, reference=-1.0, threshold=0.05)
    rt = DetectorRuntime(bundle)
    rng = np.random.default_rng(1)
    t, vel, force = _samples(1500, rng)
    force[500:600, 2] += 15.0  # 100 ms of 15 N extra force
    flags = np.array([rt.update(int(t[i]), vel[i], force[i]).abnormal for i in range(1500)])
    assert not flags[:500].any()
    onset = int(np.argmax(flags[500:]))
    assert flags[500:].any() and onset <= 25  # within 2.5 periods of the step
    assert not flags[-200:].any()  # climbed back after the event


def test_nan_input_is_abnormal_then_recovers(bundle: Path) -> None:
    calibrate_by_hand(bundle, reference=-1.0, threshold=0.05)
    rt = DetectorRuntime(bundle)
    rng = np.random.default_rng(2)
    t, vel, force = _samples(300, rng)
    for i in range(200):
        assert not rt.update(int(t[i]), vel[i], force[i]).abnormal
    bad = force[200].copy()
    bad[1] = math.nan
    det = rt.update(int(t[200]), vel[200], bad)
    assert det.abnormal and math.isnan(det.score)
    assert rt.last_fault == "non-finite input sample"
    assert not rt.update(int(t[201]), vel[201], force[201]).abnormal


def _scored(rt: DetectorRuntime, t: np.ndarray, vel: np.ndarray, force: np.ndarray) -> list[float]:
    """Feed samples; the score of every model tick (none of them may be abnormal)."""
    scores = []
    for i in range(t.shape[0]):
        before = rt.ticks
        det = rt.update(int(t[i]), vel[i], force[i])
        assert not det.abnormal, (i, rt.last_fault)
        if rt.ticks != before:
            scores.append(det.score)
    return scores


@pytest.mark.parametrize(("step_back_ms", "what"), [(0, "repeated"), (5, "backwards")])
def test_repeated_or_backwards_stamp_is_a_fault_and_the_sample_is_dropped(
    bundle: Path, step_back_ms: int, what: str
) -> None:
    calibrate_by_hand(bundle, reference=-1.0, threshold=0.05)
    rt = DetectorRuntime(bundle)
    rng = np.random.default_rng(4)
    t, vel, force = _samples(400, rng)
    before = _scored(rt, t[:200], vel[:200], force[:200])
    assert rt.faults == 0 and len(before) > 0
    last = int(t[199])
    stamp = last - step_back_ms * MS
    wild = force[200] + np.array([0.0, 0.0, 50.0])  # would wreck its period's average
    det = rt.update(stamp, vel[200], wild)
    assert det.abnormal and math.isnan(det.score), what
    assert rt.faults == 1
    assert rt.last_fault == f"non-increasing stamp {stamp} ns after {last} ns"
    # The faulted sample is dropped: the rest of the stream scores as if it never came.
    after = _scored(rt, t[200:], vel[200:], force[200:])
    clean = DetectorRuntime(bundle)
    assert _scored(clean, t, vel, force) == before + after
    assert rt.faults == 1


@pytest.mark.parametrize(
    ("n_vel", "n_force"), [(6, 2), (6, 4), (5, 3), (7, 3)], ids=["f2", "f4", "v5", "v7"]
)
def test_wrongly_shaped_sample_is_a_fault(bundle: Path, n_vel: int, n_force: int) -> None:
    calibrate_by_hand(bundle, reference=-1.0, threshold=0.05)
    rt = DetectorRuntime(bundle)
    rng = np.random.default_rng(5)
    t, vel, force = _samples(300, rng)
    _scored(rt, t[:200], vel[:200], force[:200])
    det = rt.update(int(t[200]), np.full(n_vel, 0.01), np.full(n_force, 10.0))
    assert det.abnormal and math.isnan(det.score)
    assert rt.faults == 1
    assert rt.last_fault == f"sample shape ({n_vel}, {n_force}) is not (6, 3)"
    _scored(rt, t[201:], vel[201:], force[201:])  # well-shaped samples are normal again
    assert rt.faults == 1


def test_nan_score_is_a_fault_until_the_window_is_sane_again(tmp_path: Path) -> None:
    root = make_module_bundle(tmp_path / "b", NanAboveScorer(limit=40.0), L=L, rate_hz=RATE)
    # A reference far below any finite score: A stays 0, so only a fault can flag.
    calibrate_by_hand(root, reference=-1e9, threshold=0.05)
    rt = DetectorRuntime(root)
    rng = np.random.default_rng(6)
    t, vel, force = _samples(800, rng)
    force[400:450, 2] += 50.0  # 50 ms above the scorer's 40 N limit
    dets, tick_scores = [], []
    for i in range(800):
        before = rt.ticks
        dets.append(rt.update(int(t[i]), vel[i], force[i]))
        if rt.ticks != before:
            tick_scores.append(dets[-1].score)
    nan_ticks = sum(1 for s in tick_scores if math.isnan(s))
    # Windows holding a period above 40 N: the 5 disturbed periods plus L - 1 more, give or
    # take the periods the step shares with its neighbours.
    assert 5 <= nan_ticks <= 5 + L + 1
    assert rt.faults == nan_ticks
    assert not any(d.abnormal for d in dets[:400])
    hit = [i for i, d in enumerate(dets) if math.isnan(d.score) and i >= 400]
    assert hit and all(dets[i].abnormal for i in range(hit[0], hit[-1] + 1))
    assert rt.last_fault == "non-finite score"
    assert not any(d.abnormal for d in dets[600:])
    assert all(math.isfinite(d.score) for d in dets[600:])


def test_stale_data_is_abnormal_until_window_refills(bundle: Path) -> None:
    calibrate_by_hand(bundle, reference=-1.0, threshold=0.05, stale_periods=5)
    rt = DetectorRuntime(bundle)
    rng = np.random.default_rng(3)
    t, vel, force = _samples(400, rng)
    for i in range(100):
        assert not rt.update(int(t[i]), vel[i], force[i]).abnormal
    # No sample for 80 ms (> 5 periods of 10 ms), then samples resume.
    resumed = []
    first: tuple[int | None, float] | None = None
    for i in range(180, 400):
        before = rt.ticks
        det = rt.update(int(t[i]), vel[i], force[i])
        resumed.append(det.abnormal)
        if rt.ticks != before and first is None:
            first = (rt.last_window_ns, det.score)
    assert all(resumed[: (L - 1) * 10])  # abnormal while the window refills
    assert not any(resumed[(L + 1) * 10 :])
    assert "no sample for" in rt.last_fault
    # After the gap the window holds only post-gap periods (no sums carried across the gap).
    stamps, v_avg = decimate(t[180:], vel[180:], rt.period_ns)
    _, f_avg = decimate(t[180:], force[180:], rt.period_ns)
    assert first is not None
    j = int(np.flatnonzero(stamps == first[0])[0])
    assert j == L - 1  # the first tick after the gap scores the first L post-gap periods
    expected = toy_score(v_avg[j - L + 1 : j + 1], f_avg[j - L + 1 : j + 1])
    assert first[1] == pytest.approx(expected, rel=1e-4, abs=1e-5)


def test_runtime_error_counts_as_abnormal(tmp_path: Path) -> None:
    root = write_bundle_dir(tmp_path / "b", failing_onnx_bytes(L), L=L, rate_hz=RATE)
    calibrate_by_hand(root, reference=-1.0, threshold=0.05)
    rt = DetectorRuntime(root)
    dets = [rt.update(i * MS, np.zeros(6), np.array([0.0, 0.0, 10.0])) for i in range(100)]
    assert rt.ticks > 0 and rt.faults == rt.ticks
    assert rt.last_fault.startswith("ONNX Runtime error")
    assert all(d.abnormal for d in dets[L * 10 + 1 :])


def test_broken_model_file_is_refused_with_one_line(tmp_path: Path) -> None:
    root = write_bundle_dir(tmp_path / "b", b"this is not an onnx file", L=L, rate_hz=RATE)
    with pytest.raises(BundleError) as err:
        DetectorRuntime(root, require_calibration=False)
    msg = str(err.value)
    assert "\n" not in msg and "detector.onnx: ONNX Runtime cannot load the detector" in msg


def test_tampered_model_is_refused(bundle: Path) -> None:
    data = bytearray((bundle / ONNX_FILE).read_bytes())
    data[-1] ^= 0xFF
    (bundle / ONNX_FILE).write_bytes(bytes(data))
    with pytest.raises(TamperedBundleError, match=r"detector\.onnx: sha256 .* does not match"):
        DetectorRuntime(bundle, require_calibration=False)


def test_tampered_calibration_is_refused(bundle: Path) -> None:
    calibrate_by_hand(bundle, reference=-1.0, threshold=0.05)
    cal = json.loads((bundle / CALIBRATION_FILE).read_text())
    cal["threshold"] = 1e9
    (bundle / CALIBRATION_FILE).write_text(json.dumps(cal))
    with pytest.raises(TamperedBundleError, match=r"calibration\.json: sha256"):
        DetectorRuntime(bundle)


def test_unlisted_calibration_and_missing_file_are_refused(bundle: Path) -> None:
    (bundle / CALIBRATION_FILE).write_text("{}")
    with pytest.raises(TamperedBundleError, match=r"not listed in bundle\.json"):
        load_bundle(bundle)
    (bundle / CALIBRATION_FILE).unlink()
    (bundle / ONNX_FILE).unlink()
    with pytest.raises(BundleError, match=r"listed in bundle\.json but missing"):
        load_bundle(bundle)


def test_uncalibrated_bundle_needs_calibration(bundle: Path) -> None:
    with pytest.raises(BundleError, match="bundle is not calibrated"):
        DetectorRuntime(bundle)


def test_session_is_single_threaded_sequential(bundle: Path) -> None:
    import onnxruntime as ort

    rt = DetectorRuntime(bundle, require_calibration=False)
    opts = rt.session.get_session_options()
    assert opts.intra_op_num_threads == 1 and opts.inter_op_num_threads == 1
    assert opts.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert opts.get_session_config_entry("session.inter_op.allow_spinning") == "0"


def test_runtime_never_imports_torch(bundle: Path) -> None:
    register_file(bundle, ONNX_FILE)
    code = (
        "import sys, numpy as np\n"
        "from export.runtime.detector import DetectorRuntime\n"
        f"rt = DetectorRuntime({str(bundle)!r}, require_calibration=False)\n"
        "for i in range(100):\n"
        "    d = rt.update(i * 1_000_000, np.zeros(6), np.array([0.0, 0.0, 10.0]))\n"
        "assert rt.ticks > 0, rt.ticks\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'lightning'))\n"
        "print('heavy:', bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "heavy: []" in res.stdout
    assert (bundle / BUNDLE_FILE).is_file()
