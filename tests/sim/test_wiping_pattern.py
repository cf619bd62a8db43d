"""Tests of the wiping pattern: learned shape, loop continuity, analytic velocity, anchor moves."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_collect.vmp import MotionError
from sim_collect.wiping_pattern import WipingConfig, WipingPattern, demonstration_curve

SHAPES = ("circles", "zigzag")
DT = 1e-3  # controller period [s]


@pytest.fixture(scope="module", params=SHAPES)
def pattern_config(request: pytest.FixtureRequest) -> WipingConfig:
    return WipingConfig(shape=request.param, period_s=6.0)


def test_reproduces_demonstration_and_size(pattern_config: WipingConfig) -> None:
    pattern = WipingPattern(pattern_config)
    t, y = pattern.demonstration()
    pos, _ = pattern.vmp.evaluate(t)
    rmse = float(np.sqrt(np.mean(np.sum((pos - y) ** 2, axis=1))))
    assert rmse < 1e-3  # m
    extent = pos.max(axis=0) - pos.min(axis=0)
    # about 20 x 30 cm: within the configured box and covering most of it
    assert np.all(extent <= [0.2 + 2e-3, 0.3 + 2e-3])
    assert np.all(extent >= [0.17, 0.27])
    assert pattern.period == 6.0 and pattern.config is pattern_config


def test_demonstration_velocity_is_its_derivative(pattern_config: WipingConfig) -> None:
    t = np.linspace(0.0, pattern_config.period_s, 1001)
    eps = 1e-6
    _, vel, acc = demonstration_curve(pattern_config, t)
    plus, minus = (
        demonstration_curve(pattern_config, t + eps),
        demonstration_curve(pattern_config, t - eps),
    )
    np.testing.assert_allclose(vel, (plus[0] - minus[0]) / (2 * eps), atol=1e-6)
    np.testing.assert_allclose(acc, (plus[1] - minus[1]) / (2 * eps), atol=1e-5)


def test_output_shapes_and_surface_plane(pattern_config: WipingConfig) -> None:
    pattern = WipingPattern(pattern_config, anchor=(0.3, -0.1, 0.0))
    pos, vel = pattern.evaluate(1.234)
    assert pos.shape == (3,) and vel.shape == (3,)
    assert pos[2] == 0.0 and vel[2] == 0.0
    sp, sv = pattern.sample(np.linspace(0, 20, 500))
    assert sp.shape == (500, 3) and sv.shape == (500, 3)
    assert np.all(sp[:, 2] == 0.0) and np.all(sv[:, 2] == 0.0)
    # the pattern is centred on its anchor
    centre = 0.5 * (sp[:, :2].min(axis=0) + sp[:, :2].max(axis=0))
    np.testing.assert_allclose(centre, [0.3, -0.1], atol=0.01)
    np.testing.assert_allclose(pattern.evaluate(0.5)[0], pattern.sample([0.5])[0][0], atol=1e-13)
    np.testing.assert_allclose(pattern.evaluate(0.5)[1], pattern.sample([0.5])[1][0], atol=1e-13)


def test_continuous_at_loop_boundaries(pattern_config: WipingConfig) -> None:
    pattern = WipingPattern(pattern_config)
    period = pattern.period
    eps = 1e-9
    for k in (1, 2, 5):
        p_left, v_left = pattern.evaluate(k * period - eps)
        p_right, v_right = pattern.evaluate(k * period + eps)
        assert np.max(np.abs(p_right - p_left)) < 1e-8
        assert np.max(np.abs(v_right - v_left)) < 1e-6
        a_left, a_right = (
            pattern.acceleration(k * period - eps),
            pattern.acceleration(k * period + eps),
        )
        assert np.max(np.abs(a_right - a_left)) < 1e-4
    # every loop repeats the first one
    t = np.linspace(0.0, period, 200, endpoint=False)
    first, _ = pattern.sample(t)
    third, _ = pattern.sample(t + 2 * period)
    np.testing.assert_allclose(third, first, atol=1e-12)
    assert pattern.phase(2.5 * period) == pytest.approx(0.5)


def test_velocity_is_derivative_over_loops_and_moves(pattern_config: WipingConfig) -> None:
    pattern = WipingPattern(pattern_config)
    pattern.move_anchor([0.1, 0.05], t_now=2.0, duration=1.5)
    pattern.move_anchor([-0.05, 0.0], t_now=2.7, duration=1.0)  # interrupts the first move
    t = np.arange(0.0, 3 * pattern.period, DT)
    pos, vel = pattern.sample(t)
    fd = np.diff(pos, axis=0) / DT
    mid = 0.5 * (vel[1:] + vel[:-1])
    assert np.max(np.abs(fd - mid)) < 1e-5
    # smooth at 1 kHz: no velocity step larger than a plausible acceleration allows
    assert np.max(np.abs(np.diff(vel, axis=0))) / DT < 3.0  # m/s^2


def test_anchor_move_is_smooth_and_reaches_target() -> None:
    pattern = WipingPattern(WipingConfig(period_s=5.0), anchor=(0.0, 0.0))
    target = np.array([0.2, -0.1])
    pattern.move_anchor(target, t_now=1.0, duration=2.0)
    t = np.arange(0.0, 4.0, DT)
    anchors = np.array([pattern.anchor_at(ti)[0] for ti in t])
    speeds = np.array([pattern.anchor_at(ti)[1] for ti in t])
    np.testing.assert_allclose(pattern.anchor_at(0.99)[0], [0.0, 0.0])
    np.testing.assert_allclose(pattern.anchor_at(3.0)[0], target, atol=1e-12)
    np.testing.assert_allclose(pattern.anchor_at(3.5)[0], target)
    np.testing.assert_allclose(pattern.anchor_at(1.0)[1], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pattern.anchor_at(3.0)[1], [0.0, 0.0], atol=1e-12)
    # a rest-to-rest move goes straight along the segment without overshoot
    along = anchors @ target / (target @ target)
    assert np.all(np.diff(along) >= -1e-12) and along.max() <= 1 + 1e-12
    np.testing.assert_allclose(np.outer(along, target), anchors, atol=1e-12)
    # velocity is the derivative of position and acceleration has no jumps
    np.testing.assert_allclose(
        np.diff(anchors, axis=0) / DT, 0.5 * (speeds[1:] + speeds[:-1]), atol=1e-6
    )
    acc = np.diff(speeds, axis=0) / DT
    assert np.max(np.abs(np.diff(acc, axis=0))) < 1e-2  # m/s^2 per step: continuous
    # peak speed of a quintic: 15/8 * distance / duration
    peak = float(np.max(np.linalg.norm(speeds, axis=1)))
    assert peak == pytest.approx(15 / 8 * np.linalg.norm(target) / 2.0, rel=1e-3)


@settings(max_examples=25, deadline=None)
@given(
    t1=st.floats(min_value=0.1, max_value=3.0),
    d1=st.floats(min_value=0.2, max_value=2.0),
    gap=st.floats(min_value=0.0, max_value=2.0),
    d2=st.floats(min_value=0.2, max_value=2.0),
    a1=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
    a2=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
)
def test_interrupted_anchor_moves_stay_smooth(
    t1: float,
    d1: float,
    gap: float,
    d2: float,
    a1: tuple[float, float],
    a2: tuple[float, float],
) -> None:
    pattern = WipingPattern(_SMALL)
    pattern.move_anchor(a1, t1, d1)
    t2 = t1 + gap
    pattern.move_anchor(a2, t2, d2)
    eps = 1e-9  # speeds stay below 10 m/s and accelerations below 500 m/s^2 here
    for tb in (t1, t2, t1 + d1, t2 + d2):
        p_l, v_l = pattern.anchor_at(tb - eps)
        p_r, v_r = pattern.anchor_at(tb + eps)
        assert np.max(np.abs(p_r - p_l)) < 2e-8
        assert np.max(np.abs(v_r - v_l)) < 1e-6
        # acceleration is continuous too (the loop's own acceleration is smooth)
        assert (
            np.max(np.abs(pattern.acceleration(tb + eps) - pattern.acceleration(tb - eps))) < 1e-4
        )
    np.testing.assert_allclose(pattern.anchor_at(t2 + d2)[0], a2, atol=1e-12)


_SMALL = WipingConfig(period_s=4.0, n_strokes=2)


def test_ramp_in_starts_at_rest() -> None:
    cfg = WipingConfig(shape="zigzag", period_s=6.0, ramp_in_s=1.0)
    pattern = WipingPattern(cfg)
    start, _ = pattern.vmp.evaluate(0.0)
    for t in (-1.0, 0.0):
        pos, vel = pattern.evaluate(t)
        np.testing.assert_allclose(pos[:2], start, atol=1e-12)
        np.testing.assert_allclose(vel, np.zeros(3), atol=1e-12)
    times = np.arange(0.0, 2.0, DT)
    pos, vel = pattern.sample(times)
    np.testing.assert_allclose(np.diff(pos, axis=0) / DT, 0.5 * (vel[1:] + vel[:-1]), atol=1e-5)
    speed = np.linalg.norm(vel, axis=1)
    assert speed[10] < 0.01 * speed.max()
    # after the ramp the pattern runs R/2 behind the plain one
    plain = WipingPattern(WipingConfig(shape="zigzag", period_s=6.0))
    np.testing.assert_allclose(pattern.evaluate(3.0)[0], plain.evaluate(2.5)[0], atol=1e-12)
    np.testing.assert_allclose(pattern.evaluate(3.0)[1], plain.evaluate(2.5)[1], atol=1e-12)


def test_move_anchor_errors() -> None:
    pattern = WipingPattern(WipingConfig(period_s=4.0, n_strokes=2))
    with pytest.raises(MotionError, match="duration must be > 0"):
        pattern.move_anchor([0.1, 0.1], 1.0, 0.0)
    with pytest.raises(MotionError, match="surface plane"):
        pattern.move_anchor([0.1, 0.1, 0.2], 1.0, 1.0)
    with pytest.raises(MotionError, match=r"finite \(2,\) array"):
        pattern.move_anchor([0.1, np.nan], 1.0, 1.0)
    pattern.move_anchor([0.1, 0.1], 2.0, 1.0)
    with pytest.raises(MotionError, match="precedes the previous move"):
        pattern.move_anchor([0.0, 0.0], 1.0, 1.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"shape": "spiral"}, "shape must be circles or zigzag"),
        ({"width_m": 0.0}, "width_m must be > 0"),
        ({"period_s": float("nan")}, "period_s must be > 0"),
        ({"n_strokes": 0}, "n_strokes must be >= 1"),
        ({"circle_radius_m": 0.2}, "circle_radius_m must be in"),
        ({"zigzag_sharpness": 1.0}, "zigzag_sharpness must be in"),
        ({"n_kernels": 2}, "n_kernels must be >= 4"),
        ({"ramp_in_s": -1.0}, "ramp_in_s must be >= 0"),
        ({"demo_rate_hz": 5.0}, "demo_rate_hz is too low"),
    ],
)
def test_config_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(MotionError, match=message):
        WipingConfig(**kwargs)  # type: ignore[arg-type]


def test_acceleration_is_derivative_of_velocity() -> None:
    pattern = WipingPattern(WipingConfig(shape="zigzag", period_s=6.0, ramp_in_s=1.0))
    pattern.move_anchor([0.1, 0.1], 0.5, 1.0)
    pattern.move_anchor([0.0, 0.1], 1.2, 1.0)
    eps = 1e-6
    for t in np.linspace(1e-3, 14.0, 400):
        fd = (pattern.evaluate(t + eps)[1] - pattern.evaluate(t - eps)[1]) / (2 * eps)
        acc = pattern.acceleration(t)
        assert acc.shape == (3,) and acc[2] == 0.0
        np.testing.assert_allclose(acc, fd, atol=1e-5)


def test_pattern_follows_its_vmp(pattern_config: WipingConfig) -> None:
    anchor = np.array([0.05, -0.02])
    pattern = WipingPattern(pattern_config, anchor=anchor)
    t = np.linspace(0.0, 2.5 * pattern.period, 777)
    pos, vel = pattern.sample(t)
    ref_pos, ref_vel = pattern.vmp.evaluate(np.mod(t, pattern.period))
    # the hot path interpolates a 1 ms table of the VMP: equal to well below a micrometre
    assert np.max(np.abs(pos[:, :2] - anchor - ref_pos)) < 1e-9
    assert np.max(np.abs(vel[:, :2] - ref_vel)) < 1e-7


def test_sample_equals_evaluate() -> None:
    pattern = WipingPattern(WipingConfig(shape="circles", period_s=5.0, ramp_in_s=0.7))
    pattern.move_anchor([0.1, 0.1], 0.5, 1.0)
    pattern.move_anchor([0.0, 0.1], 1.2, 1.0)
    pattern.move_anchor([0.02, -0.03], 6.0, 0.5)
    t = np.concatenate([np.linspace(-1.0, 12.0, 1301), [0.0, 0.7, 1.2, 2.2, 5.0, 10.0]])
    pos, vel = pattern.sample(t)
    for i, ti in enumerate(t):
        p, v = pattern.evaluate(float(ti))
        np.testing.assert_allclose(pos[i], p, atol=1e-12)
        np.testing.assert_allclose(vel[i], v, atol=1e-12)


def test_rejects_non_finite_times() -> None:
    pattern = WipingPattern(_SMALL)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(MotionError, match="time must be finite"):
            pattern.evaluate(bad)
        with pytest.raises(MotionError, match="time must be finite"):
            pattern.acceleration(bad)
    with pytest.raises(MotionError, match="times must be finite"):
        pattern.sample(np.array([0.0, np.nan]))
