"""Tests of the via-point movement primitive: fit, analytic velocity, via-points, re-targeting."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sim_collect.vmp import VMP, MotionError

T0, T1 = 0.5, 2.5  # demonstration time range [s]


def _demo(n: int = 401) -> tuple[np.ndarray, np.ndarray]:
    """A 3-D reaching demonstration with wiggles: t (n,) [s], y (n, 3) [m]."""
    t = np.linspace(T0, T1, n)
    s = (t - T0) / (T1 - T0)
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    y = np.stack(
        [
            0.4 * mj + 0.03 * np.sin(4 * np.pi * s),
            -0.2 * mj + 0.05 * np.sin(2 * np.pi * s) ** 2,
            0.1 + 0.02 * np.sin(6 * np.pi * s),
        ],
        axis=1,
    )
    return t, y


@pytest.fixture(scope="module")
def vmp() -> VMP:
    t, y = _demo()
    return VMP.fit(t, y, n_kernels=30)


def _fd_velocity(p: VMP, t: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central-difference velocity (M, dim) of the primitive's position."""
    return (p.evaluate(t + eps)[0] - p.evaluate(t - eps)[0]) / (2 * eps)


def _interior_times(n: int = 300) -> np.ndarray:
    return np.linspace(T0 + 1e-3, T1 - 1e-3, n)


def test_reproduces_demonstration(vmp: VMP) -> None:
    t, y = _demo()
    pos, _ = vmp.evaluate(t)
    rmse = float(np.sqrt(np.mean(np.sum((pos - y) ** 2, axis=1))))
    assert rmse < 1e-3  # m
    np.testing.assert_allclose(pos[0], y[0], atol=1e-12)
    np.testing.assert_allclose(pos[-1], y[-1], atol=1e-12)
    assert vmp.dim == 3 and vmp.n_kernels == 30
    assert vmp.t_start == T0 and vmp.duration == pytest.approx(T1 - T0)


def test_more_kernels_fit_better() -> None:
    t, y = _demo()
    errors = [
        float(np.sqrt(np.mean((VMP.fit(t, y, n_kernels=k).evaluate(t)[0] - y) ** 2)))
        for k in (8, 16, 32)
    ]
    assert errors[0] > errors[1] > errors[2]


def test_velocity_is_derivative_of_position(vmp: VMP) -> None:
    t = _interior_times()
    _, vel = vmp.evaluate(t)
    np.testing.assert_allclose(vel, _fd_velocity(vmp, t), atol=1e-6)
    t_demo, y_demo = _demo()
    # the demonstration's own velocity is matched too (m/s), not only self-consistency
    v_demo = np.gradient(y_demo, t_demo, axis=0)
    assert np.max(np.abs(vmp.evaluate(t_demo)[1][5:-5] - v_demo[5:-5])) < 0.02


def test_scalar_and_array_paths_agree(vmp: VMP) -> None:
    t = _interior_times(50)
    pos, vel = vmp.evaluate(t)
    for i, ti in enumerate(t):
        p, v = vmp.evaluate(float(ti))
        assert p.shape == (3,) and v.shape == (3,)
        np.testing.assert_allclose(p, pos[i], atol=1e-13)
        np.testing.assert_allclose(v, vel[i], atol=1e-12)
    p0, _ = vmp.evaluate(np.float64(T0 + 0.3))
    np.testing.assert_allclose(p0, vmp.evaluate(T0 + 0.3)[0])


def test_holds_ends_outside_time_range(vmp: VMP) -> None:
    for t, end in ((T0 - 1.0, vmp.start), (T1 + 1.0, vmp.goal)):
        p, v = vmp.evaluate(t)
        np.testing.assert_allclose(p, end, atol=1e-12)
        np.testing.assert_array_equal(v, np.zeros(3))
    pos, vel = vmp.evaluate(np.array([T0 - 1.0, T1 + 1.0]))
    np.testing.assert_allclose(pos, [vmp.start, vmp.goal], atol=1e-12)
    np.testing.assert_array_equal(vel, np.zeros((2, 3)))


def test_end_velocities_and_accelerations_are_imposed() -> None:
    t, y = _demo()
    v0, v1 = np.array([0.1, -0.2, 0.05]), np.array([-0.3, 0.0, 0.2])
    a0, a1 = np.array([1.0, -0.5, 0.0]), np.array([0.2, 0.3, -1.0])
    p = VMP.fit(t, y, n_kernels=30, end_velocities=(v0, v1), end_accelerations=(a0, a1))
    _, vel = p.evaluate(np.array([T0, T1]))
    np.testing.assert_allclose(vel, [v0, v1], atol=1e-9)
    np.testing.assert_allclose(p.acceleration(np.array([T0, T1])), [a0, a1], atol=1e-7)
    # constraints that disagree with the demonstration bend the trajectory mostly near the ends
    err = np.max(np.abs(p.evaluate(t)[0] - y), axis=1)
    span = T1 - T0
    near = (t < T0 + 0.1 * span) | (t > T1 - 0.1 * span)
    middle = (t > T0 + 0.3 * span) & (t < T1 - 0.3 * span)
    assert err[middle].max() < 0.5 * err[near].max() and err.max() < 0.02
    with pytest.raises(MotionError, match="end_accelerations must be two"):
        VMP.fit(t, y, end_accelerations=(a0, a1[:2]))


def test_via_point_inside_range_conditions_shape(vmp: VMP) -> None:
    t_via = 1.3
    before, _ = vmp.evaluate(t_via)
    low, high = vmp.demo_range
    y_via = 0.5 * (low + high)
    assert not np.allclose(before, y_via, atol=1e-3)
    moved = vmp.with_via_point(t_via, y_via)
    assert moved.via_points[0].mode == "shape"
    np.testing.assert_allclose(moved.evaluate(t_via)[0], y_via, atol=1e-9)
    # start and goal stay exact, the velocity stays analytic
    np.testing.assert_allclose(moved.evaluate(T0)[0], vmp.start, atol=1e-12)
    np.testing.assert_allclose(moved.evaluate(T1)[0], vmp.goal, atol=1e-12)
    t = _interior_times()
    np.testing.assert_allclose(moved.evaluate(t)[1], _fd_velocity(moved, t), atol=1e-6)
    # the correction is local: far from the via-point the trajectory barely changes
    far = np.abs(t - t_via) > 0.6
    change = np.abs(moved.evaluate(t)[0] - vmp.evaluate(t)[0])[far]
    assert np.max(change) < 0.02 * np.max(np.abs(y_via - before))
    # the original is untouched (immutable)
    np.testing.assert_allclose(vmp.evaluate(t_via)[0], before)
    assert vmp.via_points == ()


def test_via_point_outside_range_reroutes_elementary(vmp: VMP) -> None:
    t_via = 1.9
    _, high = vmp.demo_range
    y_via = high + np.array([0.3, 0.1, 0.2])
    moved = vmp.with_via_point(t_via, y_via)
    assert moved.via_points[0].mode == "elementary"
    np.testing.assert_allclose(moved.evaluate(t_via)[0], y_via, atol=1e-9)
    np.testing.assert_allclose(moved.evaluate(T0)[0], vmp.start, atol=1e-12)
    np.testing.assert_allclose(moved.evaluate(T1)[0], vmp.goal, atol=1e-12)
    t = _interior_times()
    np.testing.assert_allclose(moved.evaluate(t)[1], _fd_velocity(moved, t), atol=1e-6)
    # the re-routed elementary trajectory is C1: no velocity jump at the via-point knot
    eps = 1e-7
    v_left, v_right = moved.evaluate(np.array([t_via - eps, t_via + eps]))[1]
    np.testing.assert_allclose(v_left, v_right, atol=1e-4)
    # and the velocity at start and goal is that of the unmodified primitive
    np.testing.assert_allclose(
        moved.evaluate(np.array([T0, T1]))[1], vmp.evaluate(np.array([T0, T1]))[1], atol=1e-9
    )


def test_rerouting_through_a_point_on_the_path_changes_nothing(vmp: VMP) -> None:
    t_via = 1.7
    on_path, _ = vmp.evaluate(t_via)
    moved = vmp.with_via_point(t_via, on_path, mode="elementary")
    t = _interior_times()
    # the knot lies on the straight line, so the three-point slopes reproduce that line
    np.testing.assert_allclose(moved.evaluate(t)[0], vmp.evaluate(t)[0], atol=1e-12)
    np.testing.assert_allclose(moved.evaluate(t)[1], vmp.evaluate(t)[1], atol=1e-10)


def test_forced_modes_and_mixed_via_points(vmp: VMP) -> None:
    low, high = vmp.demo_range
    inside = 0.5 * (low + high)
    outside = low - 0.25
    points = [(0.9, inside, "elementary"), (1.5, outside, "shape"), (2.1, inside, "auto")]
    p = vmp
    for t_via, y_via, mode in points:
        p = p.with_via_point(t_via, y_via, mode=mode)  # type: ignore[arg-type]
    assert [v.mode for v in p.via_points] == ["elementary", "shape", "shape"]
    for t_via, y_via, _ in points:
        np.testing.assert_allclose(p.evaluate(t_via)[0], y_via, atol=1e-9)
    # the joint solution does not depend on the insertion order
    q = vmp
    for t_via, y_via, mode in reversed(points):
        q = q.with_via_point(t_via, y_via, mode=mode)
    t = _interior_times()
    np.testing.assert_allclose(p.evaluate(t)[0], q.evaluate(t)[0], atol=1e-9)


def test_via_points_keep_end_velocity_constraints() -> None:
    t, y = _demo()
    v0 = np.array([0.1, -0.2, 0.05])
    p = VMP.fit(t, y, n_kernels=30, end_velocities=(v0, v0))
    low, high = p.demo_range
    q = p.with_via_point(1.2, 0.5 * (low + high)).with_via_point(2.0, high + 0.2)
    assert [v.mode for v in q.via_points] == ["shape", "elementary"]
    np.testing.assert_allclose(q.evaluate(np.array([T0, T1]))[1], [v0, v0], atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    frac=st.floats(min_value=0.05, max_value=0.95),
    offset=st.lists(st.floats(min_value=-0.5, max_value=0.5), min_size=3, max_size=3),
)
def test_any_via_point_is_passed(frac: float, offset: list[float]) -> None:
    t, y = _demo(201)
    p = VMP.fit(t, y, n_kernels=20)
    t_via = T0 + frac * (T1 - T0)
    y_via = p.evaluate(t_via)[0] + np.asarray(offset)
    low, high = p.demo_range
    assume(np.min(np.abs(np.concatenate([y_via - low, y_via - high]))) > 1e-6)  # not ambiguous
    q = p.with_via_point(t_via, y_via)
    inside = bool(np.all(y_via >= low) and np.all(y_via <= high))
    assert q.via_points[0].mode == ("shape" if inside else "elementary")
    np.testing.assert_allclose(q.evaluate(t_via)[0], y_via, atol=1e-8)
    tt = np.linspace(T0 + 1e-3, T1 - 1e-3, 60)
    np.testing.assert_allclose(q.evaluate(tt)[1], _fd_velocity(q, tt), rtol=1e-5, atol=1e-5)


def test_with_start_goal_retargets_exactly(vmp: VMP) -> None:
    start, goal = np.array([1.0, 1.0, 0.5]), np.array([1.5, 0.2, 0.4])
    q = vmp.with_start_goal(start, goal)
    np.testing.assert_allclose(q.evaluate(T0)[0], start, atol=1e-12)
    np.testing.assert_allclose(q.evaluate(T1)[0], goal, atol=1e-12)
    np.testing.assert_allclose(q.start, start)
    np.testing.assert_allclose(q.goal, goal)
    # the shape term is kept: the difference to the original is the change of the straight line
    t = _interior_times()
    x = 1.0 - (t - T0) / (T1 - T0)
    line_change = (goal - vmp.goal) + np.outer(x, (start - goal) - (vmp.start - vmp.goal))
    np.testing.assert_allclose(q.evaluate(t)[0] - vmp.evaluate(t)[0], line_change, atol=1e-12)
    # the range used by mode "auto" moves with the trajectory
    np.testing.assert_array_less(vmp.demo_range[1], q.demo_range[1])


def test_with_start_goal_keeps_via_points(vmp: VMP) -> None:
    low, high = vmp.demo_range
    p = vmp.with_via_point(1.1, 0.5 * (low + high)).with_via_point(2.0, high + 0.3)
    q = p.with_start_goal(vmp.start + 0.1, vmp.goal - 0.1)
    for v in p.via_points:
        np.testing.assert_allclose(q.evaluate(v.t)[0], v.y, atol=1e-9)


@pytest.mark.parametrize(
    ("t", "y", "message"),
    [
        (np.linspace(0, 1, 10), np.zeros(10), "y must have shape"),
        (np.linspace(0, 1, 10), np.zeros((9, 2)), "y must have shape"),
        (np.zeros((10, 1)), np.zeros((10, 2)), "t must have shape"),
        (np.array([0.0, 1.0, 1.0]), np.zeros((3, 2)), "strictly increasing"),
        (np.linspace(0, 1, 3), np.array([[0.0], [np.nan], [1.0]]), "finite"),
    ],
)
def test_fit_rejects_bad_demonstrations(t: np.ndarray, y: np.ndarray, message: str) -> None:
    with pytest.raises(MotionError, match=message):
        VMP.fit(t, y)


def test_fit_rejects_bad_settings() -> None:
    t, y = _demo(50)
    with pytest.raises(MotionError, match="n_kernels must be >= 2"):
        VMP.fit(t, y, n_kernels=1)
    with pytest.raises(MotionError, match="width must be > 0"):
        VMP.fit(t, y, width=0.0)
    with pytest.raises(
        MotionError, match=r"end_velocities must be two finite \(3,\) arrays, got \(2,\), \(2,\)"
    ):
        VMP.fit(t, y, end_velocities=(np.zeros(2), np.zeros(2)))


def test_via_point_errors(vmp: VMP) -> None:
    with pytest.raises(MotionError, match="strictly inside"):
        vmp.with_via_point(T0, vmp.start)
    with pytest.raises(MotionError, match="strictly inside"):
        vmp.with_via_point(T1 + 0.1, vmp.goal)
    with pytest.raises(MotionError, match=r"finite \(3,\) array"):
        vmp.with_via_point(1.0, [0.0, 0.0])
    with pytest.raises(MotionError, match="already has a via-point"):
        vmp.with_via_point(1.0, vmp.start).with_via_point(1.0, vmp.goal)
    with pytest.raises(MotionError, match="mode must be"):
        vmp.with_via_point(1.0, vmp.start, mode="bogus")  # type: ignore[arg-type]
    with pytest.raises(MotionError, match="too close to a constrained end"):
        vmp.with_via_point(T0 + 1e-9, vmp.start, mode="shape")
    with pytest.raises(MotionError, match="too close together"):
        vmp.with_via_point(1.0, vmp.start, mode="shape").with_via_point(
            1.0 + 1e-9, vmp.goal, mode="shape"
        )
    with pytest.raises(MotionError, match="goal must be a finite"):
        vmp.with_start_goal(vmp.start, [0.0, np.inf, 0.0])
    with pytest.raises(MotionError, match="float or an"):
        vmp.evaluate(np.zeros((2, 2)))


def test_acceleration_is_derivative_of_velocity(vmp: VMP) -> None:
    low, high = vmp.demo_range
    p = vmp.with_via_point(1.2, 0.5 * (low + high)).with_via_point(2.0, high + 0.2)
    t = _interior_times()
    t = t[np.min(np.abs(t[:, None] - np.array([2.0])), axis=1) > 1e-3]  # h'' steps at the knot
    eps = 1e-6
    fd = (p.evaluate(t + eps)[1] - p.evaluate(t - eps)[1]) / (2 * eps)
    np.testing.assert_allclose(p.acceleration(t), fd, atol=1e-5)
    assert p.acceleration(1.5).shape == (3,)
    np.testing.assert_allclose(p.acceleration(1.5), p.acceleration(np.array([1.5]))[0])
    np.testing.assert_array_equal(p.acceleration(T1 + 1.0), np.zeros(3))


def test_too_many_via_points_for_the_kernels() -> None:
    t, y = _demo(101)
    p = VMP.fit(t, y, n_kernels=4)  # 2 free weights after pinning start and goal
    low, high = p.demo_range
    inside = 0.5 * (low + high)
    q = p.with_via_point(1.0, inside).with_via_point(1.5, inside)
    for v in q.via_points:
        np.testing.assert_allclose(q.evaluate(v.t)[0], v.y, atol=1e-9)
    # re-routed points alone do not use kernel weights
    r = p.with_via_point(1.0, high + 1.0).with_via_point(1.5, high + 1.0)
    r = r.with_via_point(2.0, high + 1.0)
    assert [v.mode for v in r.via_points] == ["elementary"] * 3
    for v in r.via_points:
        np.testing.assert_allclose(r.evaluate(v.t)[0], v.y, atol=1e-9)
    with pytest.raises(MotionError, match="need 3 free kernel weights but the fit leaves 2 of 4"):
        q.with_via_point(2.0, inside)


def test_evaluate_rejects_non_finite_times(vmp: VMP) -> None:
    with pytest.raises(MotionError, match="t must be finite"):
        vmp.evaluate(float("nan"))
    with pytest.raises(MotionError, match="times must be finite"):
        vmp.evaluate(np.array([1.0, np.inf]))
    with pytest.raises(MotionError, match="times must be finite"):
        vmp.acceleration(np.array([np.nan]))
