"""Episode references: the target force law and the wiping path lifted onto the surface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_collect.limit_detector import ForceLimitDetector
from sim_collect.reference import TargetForce, build_tracks, default_pattern
from sim_collect.surfaces import Surface
from sim_collect.wiping_pattern import WipingConfig


def test_target_force_is_the_sine_law_after_a_smooth_ramp() -> None:
    pattern = default_pattern(WipingConfig(period_s=5.0, ramp_in_s=1.0))
    tracks = build_tracks(Surface(), pattern, TargetForce(10.0, 5.0, 5.0), (0.0, 0.0), 9001, 1.0)
    t = np.arange(9001) * 1e-3 - 1.0
    after = t >= 0.0
    expected = 10.0 - 5.0 * np.sin(2.0 * math.pi * t[after] / 5.0)
    np.testing.assert_allclose(tracks.force[after], expected, atol=1e-12)
    assert tracks.force[0] == 0.0 and np.all(np.diff(tracks.force[~after]) >= 0.0)
    # The rate is the derivative of the force (central differences); at t = 0 the ramp (slope 0)
    # meets the sine (slope -A 2 pi / T), a kink the difference quotient averages.
    num = np.gradient(tracks.force, 1e-3)
    smooth = np.abs(t) > 1.5e-3
    np.testing.assert_allclose(tracks.force_rate[smooth][5:-5], num[smooth][5:-5], atol=0.05)
    const = build_tracks(Surface(), pattern, TargetForce(10.0, 0.0, 5.0), (0.0, 0.0), 3001, 1.0)
    assert np.all(const.force[1000:] == 10.0)


@pytest.mark.parametrize("kind", ["slope", "concave", "convex"])
def test_path_lies_on_the_surface_with_consistent_velocity(kind: str) -> None:
    surface = Surface(kind=kind, angle_deg=15.0, radius=0.6)
    pattern = default_pattern(WipingConfig(period_s=6.0, ramp_in_s=1.0))
    tracks = build_tracks(surface, pattern, TargetForce(), (0.01, -0.02), 8001, 1.0)
    heights = [surface.height(float(x), float(y)) for x, y, _ in tracks.pos]
    np.testing.assert_allclose(tracks.pos[:, 2], heights, atol=1e-12)
    # Velocity equals the numerical derivative of position, z included (dh/dx * dx/dt).
    num = np.gradient(tracks.pos, 1e-3, axis=0)
    np.testing.assert_allclose(tracks.vel[5:-5], num[5:-5], atol=2e-3)
    assert np.ptp(tracks.pos[:, 2]) > 0.005  # the path really follows the shape


def test_limit_detector_flags_lateral_force_and_nan_and_releases() -> None:
    det = ForceLimitDetector(lateral_limit=10.0, hold_s=0.02, release_s=0.1)
    v = np.zeros(6)
    flags = [det.update(i * 1_000_000, v, np.array([0.0, 0.0, 10.0])).abnormal for i in range(50)]
    assert not any(flags)
    push = [det.update((50 + i) * 1_000_000, v, np.array([15.0, 0.0, 10.0])) for i in range(40)]
    first = next(i for i, d in enumerate(push) if d.abnormal)
    assert first == 20 and push[-1].abnormal_score > 0.0
    calm = [det.update((90 + i) * 1_000_000, v, np.array([1.0, 0.0, 10.0])) for i in range(150)]
    back = next(i for i, d in enumerate(calm) if not d.abnormal)
    assert back == 99 and calm[-1].abnormal_score == 0.0  # 100 ms after the last excess
    assert det.update(300_000_000, v, np.array([np.nan, 0.0, 0.0])).abnormal
