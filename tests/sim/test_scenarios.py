"""Scenarios: every surface and event kind runs stably and carries its ground truth."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from pipeline.schema import ABNORMAL_EVENT_KINDS, CHANNELS_BY_NAME, NORMAL_EVENT_KINDS
from sim_collect.errors import ScenarioError
from sim_collect.runner import run_episode
from sim_collect.scenarios import (
    EVENT_SCENARIOS,
    NORMAL_SCENARIOS,
    SCENARIOS,
    SEQUENCE,
    SINGLE_SCENARIOS,
    SUITE_EVENT_SCENARIOS,
    SUITE_SINGLE_SCENARIOS,
    SUITES,
    make_scenario,
    suite_episodes,
)
from sim_collect.surfaces import SURFACE_KINDS


@pytest.mark.parametrize("kind", SURFACE_KINDS)
def test_normal_wiping_on_every_surface(kind: str) -> None:
    ep = run_episode(kind, 3, 2.0)
    ep.validate(f"{kind} episode")
    assert len(ep) == 2000 and ep.metadata["surface"] == kind
    assert set(ep.columns) <= set(CHANNELS_BY_NAME)
    f = ep.columns["force.z"][1200:]
    assert f.min() > 2.0 and f.max() < 25.0  # in contact, no impact spikes
    assert ep.events == [] and not ep.labels().any()
    assert ep.metadata["stability"]["min_joint_limit_margin_rad"] > 0.1


# (scenario, seed, duration, event_start_s): seeds whose obstacle is reached in the episode, on
# the flat table.
EVENT_CASES = [
    ("collision", 2, 3.5, 1.6),
    ("blocking", 3, 4.0, 1.6),
    ("dragging", 2, 3.0, 1.6),
    ("contact_loss", 2, 3.0, 1.6),
]


@pytest.mark.parametrize(("scenario", "seed", "duration", "start"), EVENT_CASES)
def test_every_event_kind_has_its_ground_truth(
    scenario: str, seed: int, duration: float, start: float
) -> None:
    ep = run_episode(scenario, seed, duration, event_start_s=start, surface="flat")
    (event,) = ep.events
    assert event.kind == scenario and event.kind in ABNORMAL_EVENT_KINDS
    assert start * 1e9 <= event.start_ns < event.end_ns <= duration * 1e9
    labels = ep.labels()
    inside = (ep.t_ns >= event.start_ns) & (ep.t_ns < event.end_ns)
    assert labels[inside].all() and not labels[~inside].any()
    f = np.stack([ep.columns[c] for c in ("force.x", "force.y", "force.z")], axis=1)
    before = f[(ep.t_ns > 1.2e9) & (ep.t_ns < event.start_ns)]
    during = f[inside]
    if scenario == "contact_loss":
        assert during[:, 2].min() < 1.0  # the sponge leaves the surface
    else:
        # The disturbance shows in the measured force.
        assert np.abs(during).max() > np.abs(before).max() + 3.0


# (scenario, surface, seed): every surface carries an event that ends in the episode.
SURFACE_CASES = [
    ("collision", "slope", 1),
    ("collision", "moving", 2),
    ("blocking", "step", 1),
    ("blocking", "convex", 2),
    ("dragging", "concave", 1),
    ("contact_loss", "step", 1),
]


@pytest.mark.parametrize(("scenario", "surface", "seed"), SURFACE_CASES)
def test_events_end_physically_on_every_surface(scenario: str, surface: str, seed: int) -> None:
    duration, start = 6.5, 1.8
    spec = make_scenario(scenario, seed, duration, event_start_s=start, surface=surface)
    ep = run_episode(scenario, seed, duration, event_start_s=start, surface=surface)
    assert ep.metadata["surface"] == surface
    (event,) = ep.events
    assert event.kind == scenario and start * 1e9 <= event.start_ns < event.end_ns
    assert event.released_ns is not None and event.start_ns <= event.released_ns < duration * 1e9
    if scenario in ("collision", "blocking"):
        # Taken away at the drawn time after it was put down, and off the robot from then on.
        stay = spec.disturbance.stay_s
        assert stay is not None
        assert event.released_ns == max(round((start + stay) * 1000) * 1_000_000, event.end_ns)
    else:  # the pull is released / the contact is back: the end of the event
        assert event.released_ns == event.end_ns
    assert ep.metadata["events"] == [event.to_json()]
    # Wiping again after the release: in contact at the end.
    f_n, target = ep.columns["force.z"], ep.columns["target_force.z"]
    assert float(np.mean(f_n[-300:])) > 0.3 * float(np.mean(target[-300:]))


def test_a_forearm_lifted_with_the_tool_on_it_is_released_when_it_is_off() -> None:
    # The force-controlled tool climbs onto the forearm it runs into; when the person lifts the
    # forearm away (at 2 + 2 s) the tool rides up with it. The disturbance ends when the forearm
    # is off the robot (seed 5), or not within the episode when the tool still sits on it at the
    # last step (seed 4).
    removal_ns = 4_000_000_000
    for seed, released in ((5, True), (4, False)):
        ep = run_episode("blocking", seed, 8.0, event_start_s=2.0, event_stay_s=2.0, surface="flat")
        (event,) = ep.events
        hop = ep.columns["height_over_path"]
        t_ns = ep.t_ns - ep.t_ns[0]
        assert hop[(t_ns >= removal_ns) & (t_ns < event.end_ns)].max() > 0.1  # lifted >10 cm
        if released:
            assert event.released_ns == event.end_ns > removal_ns + 2_000_000_000
            # Off the forearm, the tool comes back down toward its path.
            off = int(np.searchsorted(t_ns, event.end_ns))
            assert float(hop[-1]) < float(hop[off]) - 0.02
        else:
            assert event.end_ns == 8_000_000_000 and event.released_ns is None


def test_event_scenarios_draw_every_surface_and_normal_ones_keep_their_draws() -> None:
    for name in SUITE_EVENT_SCENARIOS:  # table_edge: the flat table only (test_sim_table_edge)
        kinds = {make_scenario(name, seed, 8.0).surface.kind for seed in range(60)}
        expected = set(SURFACE_KINDS) - ({"moving"} if name == "contact_loss" else set())
        assert kinds == expected, name
    assert make_scenario("dragging", 3, 8.0, surface="step").surface.kind == "step"
    with pytest.raises(ScenarioError, match="scenario contact_loss: surface moving cannot drop"):
        make_scenario("contact_loss", 0, 8.0, surface="moving")
    # The normal scenarios' specs (so their episodes) are what they were before events ended
    # and moved surfaces: the hash was taken from the code before that change (26b63bf). The
    # controller's config is left out: it gained fields that act only out of NORMAL (damping
    # floor, speed brake, joint-limit guard, release hold), which normal wiping never enters.
    specs = [
        {k: v for k, v in make_scenario(n, s, 12.0).to_json().items() if k != "controller"}
        for n in NORMAL_SCENARIOS
        for s in (0, 5)
    ]
    text = json.dumps(specs, sort_keys=True)
    digest = hashlib.sha256(text.encode()).hexdigest()
    assert digest == "be0ca11bd847e5327a7821eb800331a85875f5ebe7affe690b3cb433729c75ce"
    step = make_scenario("step", 5, 12.0)
    assert step.surface.friction == 0.4380709092542183 and step.disturbances == ()
    assert step.surface.step_height == 0.016944529160577048
    assert "disturbances" not in step.to_json() and step.to_json()["disturbance"]["kind"] == ""


def test_friction_change_is_a_normal_event() -> None:
    ep = run_episode("friction_change", 4, 3.0, event_start_s=1.8)
    (event,) = ep.events
    assert event.kind == "friction_change" and event.kind in NORMAL_EVENT_KINDS
    assert event.start_ns == 1_800_000_000 and event.end_ns == 3_000_000_000
    assert not ep.labels().any()
    spec = ep.metadata["spec"]
    assert abs(spec["disturbance"]["magnitude"] - spec["surface"]["friction"]) >= 0.1


def test_same_seed_same_episode_other_seed_other_episode() -> None:
    a = run_episode("slope", 11, 1.2)
    b = run_episode("slope", 11, 1.2)
    c = run_episode("slope", 12, 1.2)
    for name in ("force.z", "pos.x", "lin_vel.y"):
        np.testing.assert_array_equal(a.columns[name], b.columns[name])
    assert a.metadata["spec"]["surface"]["angle_deg"] != c.metadata["spec"]["surface"]["angle_deg"]


def test_bad_scenarios_and_overrides_are_rejected() -> None:
    with pytest.raises(ScenarioError, match="scenario 'wipe' is unknown"):
        make_scenario("wipe", 0, 5.0)
    with pytest.raises(ScenarioError, match="unknown override"):
        make_scenario("flat", 0, 5.0, colour="red")
    with pytest.raises(ScenarioError, match="too short"):
        make_scenario("collision", 0, 1.0)
    with pytest.raises(ScenarioError, match="not inside the episode"):
        make_scenario("dragging", 0, 4.0, event_start_s=5.0)
    with pytest.raises(ScenarioError, match="suite 'holdout' is unknown"):
        suite_episodes("holdout", 3, 0)


def test_suites_keep_events_out_of_training_and_hold_out_eval_seeds() -> None:
    train = suite_episodes("train", 16, 0)
    evals = suite_episodes("eval", 16, 0)
    assert not {s for s, _ in train} & set(EVENT_SCENARIOS)
    assert set(SUITE_EVENT_SCENARIOS) <= {s for s, _ in evals}
    assert set(SURFACE_KINDS) <= {s for s, _ in train}
    assert not {seed for _, seed in train} & {seed for _, seed in evals}
    assert set(SUITES) >= {"train", "eval"}


def test_calibration_and_test_suites_cover_every_scenario_on_disjoint_seeds() -> None:
    n = 2 * len(SCENARIOS)
    names = ("train", "eval", "calibration", "test", "sequence")
    suites = {name: suite_episodes(name, n, 0) for name in names}
    for name in ("calibration", "test"):
        # Fixed before table_edge came: the older scenarios only, no sequence in them.
        assert {s for s, _ in suites[name]} == set(SUITE_SINGLE_SCENARIOS)
        assert SUITES[name] == (
            *NORMAL_SCENARIOS,
            "collision",
            "blocking",
            "dragging",
            "contact_loss",
        )
    assert (*SINGLE_SCENARIOS, SEQUENCE) == SCENARIOS and SEQUENCE not in EVENT_SCENARIOS
    assert {s for s, _ in suites["sequence"]} == {SEQUENCE}
    seeds = [{seed for _, seed in eps} for eps in suites.values()]
    for i, a in enumerate(seeds):
        for b in seeds[i + 1 :]:
            assert not a & b


def test_logged_quaternions_match_mujoco_and_the_tool_axis() -> None:
    import mujoco

    from sim_collect.runner import mats_to_quats

    rng = np.random.default_rng(0)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    mats = np.zeros((500, 9))
    for i in range(500):
        mujoco.mju_quat2Mat(mats[i], q[i])
    expected = q * np.where(q[:, :1] < 0.0, -1.0, 1.0)
    np.testing.assert_allclose(mats_to_quats(mats.reshape(-1, 3, 3)), expected, atol=1e-12)
    # In an episode the tool axis (z of quat.*) points into the flat table.
    ep = run_episode("flat", 1, 1.0)
    x, y = ep.columns["quat.x"], ep.columns["quat.y"]
    assert np.all(1.0 - 2.0 * (x * x + y * y) < -0.99)
