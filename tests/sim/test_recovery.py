"""Closed-loop safety of the mode transitions: yield in ADAPTIVE, gentle return in RECOVERY.

Each episode runs the reference controller with the model-free `ForceLimitDetector` through a
dragging, collision or blocking event on the flat table (tray / forearm taken away again after
`event_stay_s`, so that the wiping can resume). After the event the tool must come back onto the
table gently: the normal force stays below target + 10 N (a stiff set-point left on the path used
to slam the tool back with tens to hundreds of newtons) and the mode goes NORMAL -> ADAPTIVE ->
... -> NORMAL.
"""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from pipeline.episode import EpisodeLog
from pipeline.schema import Mode
from sim_collect.closed_loop.recovery import judge_events
from sim_collect.controller import ReferenceController
from sim_collect.errors import ScenarioError
from sim_collect.ik import solve_ik, tool_rotation
from sim_collect.limit_detector import ForceLimitDetector
from sim_collect.runner import EpisodeSim, run_episode
from sim_collect.scenarios import make_scenario
from sim_collect.scene import HAND_ARRIVAL_S, build_model
from sim_collect.surfaces import CENTER_X, TOP_Z, Surface

DURATION_S = 10.0
ONSET_S = 2.0
RECONTACT_MARGIN_N = 10.0  # peak normal force after the event: at most target + this


def _closed_loop(kind: str, seed: int) -> EpisodeLog:
    extra = {} if kind == "dragging" else {"event_stay_s": 2.0}
    return run_episode(
        kind,
        seed,
        DURATION_S,
        detector=ForceLimitDetector(),
        event_start_s=ONSET_S,
        surface="flat",
        **extra,
    )


@pytest.mark.parametrize(
    ("kind", "seed"),
    [("dragging", 1), ("dragging", 4), ("collision", 2), ("collision", 3), ("blocking", 1)],
)
def test_recovery_is_gentle_and_returns_to_normal(kind: str, seed: int) -> None:
    ep = _closed_loop(kind, seed)
    (event,) = ep.events
    assert event.kind == kind
    t = ep.t_ns / 1e9
    mode, sigma = ep.columns["mode"], ep.columns["stiffness_scale"]
    f_n, target = ep.columns["force.z"], ep.columns["target_force.z"]
    onset, end = event.start_ns / 1e9, event.end_ns / 1e9
    assert end < DURATION_S - 1.0, "the event must end inside the episode"
    assert np.all(mode[t < onset] == Mode.NORMAL)
    adaptive = np.flatnonzero(mode == Mode.ADAPTIVE)
    assert adaptive.size and onset <= t[adaptive[0]] <= onset + 0.6
    recovery = mode == Mode.RECOVERY
    assert recovery.any()
    # Gentle re-contact: from the end of the event on (plus the F/T filter's settling after
    # the obstacle's last touch), within the bound.
    excess = (f_n - target)[t >= end + 0.05]
    assert excess.max() < RECONTACT_MARGIN_N, (kind, seed, float(excess.max()))
    # No slam while the obstacle is still there either (the old set-point gave 100-600 N).
    assert f_n[recovery].max() < 40.0, float(f_n[recovery].max())
    # Back to NORMAL at full stiffness by the end, and wiping again (in contact).
    assert mode[-1] == Mode.NORMAL and sigma[-1] == 1.0
    assert np.all(mode[-300:] == Mode.NORMAL)
    assert float(np.mean(f_n[-500:])) > 0.5 * float(np.mean(target[-500:]))
    # In time: NORMAL at full stiffness from 1/beta + 1 s after the disturbance ended (the tray
    # or forearm taken away, the pull released) to the end, and little chatter on the way.
    (verdict,) = judge_events(ep)["events"]
    assert verdict["released_s"] is not None and verdict["judgeable"]
    assert verdict["detected"] and verdict["back_to_normal"], verdict
    assert verdict["adaptive_entries"] <= 2, verdict


def test_adaptive_set_point_follows_the_arm_and_returns_at_bounded_speed() -> None:
    """Open loop on the controller: pushed away in ADAPTIVE, it keeps no stored error; then its
    set-point comes back no faster than `return_speed` and reattaches."""
    m = build_model(Surface())
    d = mujoco.MjData(m)
    solve_ik(
        m,
        d,
        np.array([CENTER_X, 0.0, TOP_Z + 0.08]),
        tool_rotation(np.array([0.0, 0.0, -1.0]), np.array([1.0, -1.0, 0.0])),
    )
    mujoco.mj_forward(m, d)
    ctl = ReferenceController(m, d)
    cfg = ctl.config
    home = d.site_xpos[ctl.site_id].tolist()
    body = int(m.site_bodyid[ctl.site_id])

    def run(steps: int, sigma: float, adaptive: bool, push: float = 0.0) -> None:
        for _ in range(steps):
            d.xfrc_applied[body, :3] = (push, 0.0, 0.0)
            mujoco.mj_step1(m, d)
            ctl.step(0.0, 0.0, home, [0.0, 0.0, 0.0], sigma, None, adaptive)
            mujoco.mj_step2(m, d)

    run(300, 1.0, False)
    assert ctl.attached
    run(300, 0.0, True, push=15.0)  # soft and pushed 15 N along x
    moved = d.site_xpos[ctl.site_id] - np.array(home)
    assert float(np.linalg.norm(moved)) > 0.05, moved
    assert not ctl.attached
    run(300, 0.0, True)  # let go, still soft: nothing stored pulls it back
    # The set-point followed the arm: its deviation is the displacement (yield_tau = 20 ms).
    moved = d.site_xpos[ctl.site_id] - np.array(home)
    assert np.linalg.norm(ctl.setpoint_deviation - moved) < 0.01
    before = float(np.linalg.norm(ctl.setpoint_deviation))
    run(500, 1.0, False)  # stiff again: the set-point walks back at return_speed
    after = float(np.linalg.norm(ctl.setpoint_deviation))
    assert cfg.return_speed_contact * 0.5 - 1e-6 <= before - after <= cfg.return_speed * 0.5 + 1e-6
    # Free space, so the error the spring sees stays small: the arm follows the slow set-point.
    err = np.linalg.norm(np.array(home) + ctl.setpoint_deviation - d.site_xpos[ctl.site_id])
    assert err < 0.01, err
    run(int(after / cfg.return_speed * 1000) + 800, 1.0, False)
    assert ctl.attached
    nominal = np.array(home) + ctl.force_offset  # the force loop's (small) free-space drift
    assert np.linalg.norm(d.site_xpos[ctl.site_id] - nominal) < 0.003


def test_event_stay_is_checked() -> None:
    assert make_scenario("collision", 1, 5.0, event_stay_s=1.5).disturbance.stay_s == 1.5
    # By default the tray / forearm is taken away again: 1-3 s after it is put down, or after
    # the forearm has slid in; math.inf keeps it for good.
    for seed in range(20):
        stay = make_scenario("collision", seed, 5.0).disturbance.stay_s
        assert stay is not None and 1.0 <= stay <= 3.0
        stay = make_scenario("blocking", seed, 5.0).disturbance.stay_s
        assert stay is not None and 1.0 + HAND_ARRIVAL_S <= stay <= 3.0 + HAND_ARRIVAL_S
    assert make_scenario("blocking", 1, 5.0, event_stay_s=math.inf).disturbance.stay_s is None
    with pytest.raises(ScenarioError, match=r"scenario collision: event_stay_s 'x' is not a"):
        make_scenario("collision", 1, 5.0, event_stay_s="x")
    with pytest.raises(ScenarioError, match=r"scenario blocking: event_stay_s 0 s is not > 0"):
        make_scenario("blocking", 1, 5.0, event_stay_s=0)
    with pytest.raises(
        ScenarioError, match="scenario dragging: event_stay_s applies to collision and blocking"
    ):
        make_scenario("dragging", 1, 5.0, event_stay_s=1.0)


def test_a_tray_kept_for_good_is_never_released() -> None:
    ep = run_episode("collision", 2, 3.5, event_start_s=1.6, event_stay_s=math.inf, surface="flat")
    (event,) = ep.events
    assert event.kind == "collision" and event.released_ns is None
    assert ep.metadata["spec"]["disturbance"]["stay_s"] is None


def test_stiffness_feedforward_keeps_the_growing_gains_from_pressing_harder() -> None:
    # Collision on a concave table (seed 4, tray taken away after 2 s): back in contact while
    # the gains grow, eq. 8 alone presses up to 5.6 N over the target (the force loop's depth
    # was set for a softer spring); the feed-forward halves that. Until the first RECOVERY
    # step (sigma never grows before) both runs are the same.
    runs = []
    for ff in (False, True):
        spec = make_scenario("collision", 4, 10.0, event_start_s=2.0, event_stay_s=2.0)
        spec = replace(spec, controller=replace(spec.controller, stiffness_feedforward=ff))
        runs.append(EpisodeSim(spec).run(ForceLimitDetector()))
    off, on = runs
    first = int(np.flatnonzero(off.columns["mode"] == Mode.RECOVERY)[0])
    for name in ("force.z", "pos.z", "mode"):
        assert np.array_equal(off.columns[name][:first], on.columns[name][:first]), name
    excess = []
    for ep in runs:
        c = ep.columns
        recovery = c["mode"] == Mode.RECOVERY
        excess.append(float((c["force.z"] - c["target_force.z"])[recovery].max()))
    assert excess[0] > 4.0 and excess[1] < 0.6 * excess[0], excess
    # Both back in NORMAL at full stiffness and wiping.
    for ep in runs:
        assert ep.columns["mode"][-1] == Mode.NORMAL and ep.columns["stiffness_scale"][-1] == 1.0
