"""Scenarios: every surface and event kind runs stably and carries its ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.schema import ABNORMAL_EVENT_KINDS, CHANNELS_BY_NAME, NORMAL_EVENT_KINDS
from sim_collect.errors import ScenarioError
from sim_collect.runner import run_episode
from sim_collect.scenarios import (
    EVENT_SCENARIOS,
    SCENARIOS,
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


# (scenario, seed, duration, event_start_s): seeds whose obstacle is reached in the episode.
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
    ep = run_episode(scenario, seed, duration, event_start_s=start)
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
    assert set(EVENT_SCENARIOS) <= {s for s, _ in evals}
    assert set(SURFACE_KINDS) <= {s for s, _ in train}
    assert not {seed for _, seed in train} & {seed for _, seed in evals}
    assert set(SUITES) >= {"train", "eval"}


def test_calibration_and_test_suites_cover_every_scenario_on_disjoint_seeds() -> None:
    n = 2 * len(SCENARIOS)
    suites = {name: suite_episodes(name, n, 0) for name in ("train", "eval", "calibration", "test")}
    for name in ("calibration", "test"):
        assert {s for s, _ in suites[name]} == set(SCENARIOS)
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
