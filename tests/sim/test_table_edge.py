"""Wiping over a table edge: the cut, chamfered table, the planned excursion, the ground truth."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim_collect.errors import ScenarioError, SceneError
from sim_collect.runner import EpisodeSim
from sim_collect.scenarios import SUITES, TABLE_EDGE, make_scenario
from sim_collect.scene import build_model
from sim_collect.surfaces import EDGE_ANGLE_DEG, EDGE_DEPTH, EDGE_KEY, TOP_Z, Surface
from sim_collect.table_edge import EDGE_MARGIN, OVERSHOOT_RANGE


def _surface_z(model: mujoco.MjModel, data: mujoco.MjData, x: float, y: float) -> float:
    """Height [m] of the first geom a ray straight down from 0.5 m meets at world (x, y)."""
    geom = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(
        model, data, np.array([x, y, 0.5]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geom
    )
    return 0.5 - float(dist)


@pytest.mark.parametrize("edge_y", [0.2, -0.15])
def test_the_table_ends_in_a_chamfer_that_falls_below_the_force_loops_reach(edge_y: float) -> None:
    surface = Surface("flat", extra={EDGE_KEY: edge_y})
    model = build_model(surface)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    side = math.copysign(1.0, edge_y)
    assert _surface_z(model, data, 0.52, edge_y - side * 0.01) == pytest.approx(TOP_Z, abs=1e-6)
    slope = math.tan(math.radians(EDGE_ANGLE_DEG))
    for out in (0.002, 0.02, 0.04):  # on the chamfer face: no step where it meets the top
        z = _surface_z(model, data, 0.52, edge_y + side * out)
        assert z == pytest.approx(TOP_Z - slope * out, abs=1e-4)
    # Beyond the chamfer's foot, deeper than the 6 cm offset bound, nothing but the floor.
    assert _surface_z(model, data, 0.52, edge_y + side * (EDGE_DEPTH / slope + 0.01)) < -0.5


def test_table_edge_is_planned_on_the_flat_table_and_old_suites_keep_their_scenarios() -> None:
    for seed in range(3):
        spec = make_scenario(TABLE_EDGE, seed, 9.0)
        dist = spec.disturbance
        assert spec.surface.kind == "flat" and not spec.surface.drop
        edge_y, side = spec.surface.extra[EDGE_KEY], dist.direction[1]
        sim = EpisodeSim(spec)
        path_y = sim.tracks.pos[:, 1]
        before = round(dist.start_s * 1000)
        # Normal wiping stays EDGE_MARGIN inside the edge; the excursion runs past it by the
        # drawn overshoot, then the path is back on the table.
        assert float(np.max(side * (path_y[:before] - edge_y))) <= -EDGE_MARGIN + 1e-3
        past = float(np.max(side * (path_y - edge_y)))
        assert OVERSHOOT_RANGE[0] - 1e-3 <= past <= OVERSHOOT_RANGE[1] + 1e-3
        end = round((dist.start_s + dist.duration_s + dist.ramp_s) * 1000)
        assert float(np.max(side * (path_y[end:] - edge_y))) <= -EDGE_MARGIN + 1e-3
        assert spec.to_json()["surface"]["extra"] == {EDGE_KEY: edge_y}
    with pytest.raises(ScenarioError, match="scenario table_edge: surface step has no table edge"):
        make_scenario(TABLE_EDGE, 0, 9.0, surface="step")
    with pytest.raises(SceneError, match="a table edge needs the fixed flat table"):
        Surface("slope", extra={EDGE_KEY: 0.2})
    assert TABLE_EDGE in SUITES["events"]
    assert not any(TABLE_EDGE in SUITES[s] for s in ("train", "eval", "calibration", "test"))


def test_wiping_over_the_edge_loses_contact_and_comes_back_on_the_table() -> None:
    spec = make_scenario(TABLE_EDGE, 3, 8.0, event_start_s=2.5)
    ep = EpisodeSim(spec).run()
    edge_y, side = spec.surface.extra[EDGE_KEY], spec.disturbance.direction[1]
    (event,) = ep.events
    assert event.kind == "contact_loss" and event.released_ns is not None
    a, r, b = (v // 1_000_000 for v in (event.start_ns, event.released_ns, event.end_ns))
    f_n, target = ep.columns["force.z"], ep.columns["target_force.z"]
    y, height = ep.columns["pos.y"], ep.columns["height_over_path"]
    # Start: the tool point past the edge and the force below half the target, for the first time.
    assert side * (y[a] - edge_y) > 0.0 and f_n[a] < 0.5 * target[a]
    earlier = (side * (y[:a] - edge_y) > 0.0) & (f_n[:a] < 0.5 * target[:a])
    assert not earlier.any()
    # Released: back over the top; end: loaded again there.
    assert side * (y[r - 1] - edge_y) > 0.0 >= side * (y[r] - edge_y)
    assert r <= b and f_n[b] > 0.5 * target[b] and side * (y[b] - edge_y) <= 0.0
    assert 0.3 < (b - a) / 1000 < 3.0
    assert float(np.min(f_n[a:r])) < 1.0  # really off the surface at some point
    # The tool stays at or below its path while off the table, so the contact-loss rule's
    # height gate (5 mm above the usual -4.5 mm) never explains these unloaded samples.
    assert float(np.max(height[a:b])) < 0.0
    assert float(np.min(height[a:b])) < -0.04
    # Wiping on the table again at the end, stably.
    assert float(np.mean(f_n[-500:])) > 0.5 * float(np.mean(target[-500:]))
    assert float(np.max(side * (y[-1000:] - edge_y))) < 0.0
    stab = ep.metadata["stability"]
    assert stab["min_joint_limit_margin_rad"] > 0.2 and stab["max_abs_force_n"] < 150.0
    assert stab["limit_guard_steps"] == 0
