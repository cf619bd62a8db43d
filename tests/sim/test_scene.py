"""The MuJoCo cell: arm limits, surfaces where their nominal shape says, F/T compensation."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from sim_collect.errors import SceneError
from sim_collect.runner import EpisodeSim
from sim_collect.scenarios import make_scenario
from sim_collect.scene import (
    JOINT_LOWER,
    JOINT_UPPER,
    N_JOINTS,
    TIMESTEP,
    TORQUE_LIMITS,
    SceneOptions,
    build_model,
)
from sim_collect.surfaces import CENTER_X, CENTER_Y, SURFACE_KINDS, Surface


def test_arm_is_a_torque_controlled_7_dof_arm_at_1_khz() -> None:
    m = build_model(Surface())
    assert m.opt.timestep == TIMESTEP == 0.001
    hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == N_JOINTS
    np.testing.assert_allclose(m.jnt_range[:N_JOINTS, 0], JOINT_LOWER)
    np.testing.assert_allclose(m.jnt_range[:N_JOINTS, 1], JOINT_UPPER)
    np.testing.assert_allclose(m.actuator_ctrlrange[:N_JOINTS, 1], TORQUE_LIMITS)
    assert all(m.actuator_ctrllimited[:N_JOINTS])
    assert (m.dof_damping[:N_JOINTS] > 0).all() and (m.dof_armature[:N_JOINTS] > 0).all()
    masses = m.body_mass[1 : N_JOINTS + 2]
    assert 15.0 < masses.sum() < 25.0  # a Panda-class arm
    for name in ("ft", "tool"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name) >= 0


@pytest.mark.parametrize("kind", SURFACE_KINDS)
def test_surface_geometry_matches_its_nominal_height(kind: str) -> None:
    surface = Surface(kind=kind, angle_deg=15.0, radius=0.6)
    m = build_model(surface, SceneOptions(tray=True, hand=True))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    geomid = np.array([-1], dtype=np.int32)
    robot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link0")
    for dx in (-0.09, -0.05, 0.05, 0.09):
        if kind == "step" and abs(dx) < 0.06:
            continue  # the threshold and its ramps are not part of the nominal shape
        for dy in (-0.1, 0.0, 0.1):
            x, y = CENTER_X + dx, CENTER_Y + dy
            top = np.array([x, y, 0.6])
            dist = mujoco.mj_ray(m, d, top, np.array([0.0, 0.0, -1.0]), None, 1, robot, geomid)
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(geomid[0])) or ""
            assert name.startswith("surface"), (kind, dx, dy, name)
            # Segmented arcs are polygons: allow a millimetre.
            assert 0.6 - dist == pytest.approx(surface.height(x, y), abs=1e-3), (kind, dx, dy)


def test_threshold_rises_by_its_step_height() -> None:
    surface = Surface(kind="step", step_height=0.015)
    m = build_model(surface)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    geomid = np.array([-1], dtype=np.int32)
    dist = mujoco.mj_ray(
        m, d, np.array([CENTER_X, 0.0, 0.6]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid
    )
    assert 0.6 - dist == pytest.approx(surface.height(CENTER_X, 0.0) + 0.015, abs=1e-4)


def test_bad_surface_parameters_are_rejected() -> None:
    with pytest.raises(SceneError, match="surface 'table' is unknown"):
        Surface(kind="table")
    with pytest.raises(SceneError, match="angle_deg 30"):
        Surface(kind="slope", angle_deg=30.0)


def test_normals_are_unit_and_follow_the_slope() -> None:
    s = Surface(kind="slope", angle_deg=15.0)
    n = np.array(s.normal(CENTER_X, 0.0))
    assert np.linalg.norm(n) == pytest.approx(1.0)
    assert math.degrees(math.acos(n[2])) == pytest.approx(15.0, abs=1e-6)


@pytest.mark.parametrize("kind", ["flat", "step"])
def test_drop_table_sits_at_its_nominal_height_while_wiped(kind: str) -> None:
    # The drop slide's servo carries the table's weight: a table that sagged on it (2.0 mm
    # under its 8 kg before) put every contact_loss episode below the path the reference
    # follows, and coming off a step read as a contact loss there only.
    spec = make_scenario("contact_loss", 3, 3.0, surface=kind)
    sim = EpisodeSim(dataclasses.replace(spec, disturbances=()))
    episode = sim.run(None)
    jid = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_JOINT, "table_slide")
    sag = float(sim.data.qpos[sim.model.jnt_qposadr[jid]])
    load = float(np.median(episode.columns["force.z"][-1000:]))
    assert load > 5.0  # the sponge presses on the table
    # 40 kN/m under the wiping force only: at most 15 N / 40 kN/m = 0.4 mm.
    assert -0.0005 < sag <= 0.0, sag
