"""The `sequence` scenario: several disturbances in a row in one long episode, each ending
physically and each with its own ground truth."""

from __future__ import annotations

import itertools
import math

import pytest

from sim_collect.errors import ScenarioError
from sim_collect.runner import EpisodeSim
from sim_collect.scenarios import (
    SEQUENCE_GAP_S,
    SEQUENCE_MIN_S,
    SEQUENCE_TAIL_S,
    make_scenario,
)

KINDS = ("contact_loss", "collision", "blocking", "dragging")


def test_a_sequence_runs_every_kind_in_turn_and_each_ends() -> None:
    # The table drops first, so the tray and the forearm are then put on the lowered table.
    spec = make_scenario("sequence", 3, SEQUENCE_MIN_S, event_kinds=KINDS, surface="convex")
    assert [d.kind for d in spec.disturbances] == list(KINDS)
    sim = EpisodeSim(spec)
    for geom in ("tray", "hand"):
        assert sim.model.geom(geom) is not None  # the scene holds every object of the plan
    ep = sim.run(detector=None)  # raises SimulationError if unstable
    events = ep.events
    assert [e.kind for e in events] == list(KINDS)
    assert ep.metadata["events"] == [e.to_json() for e in events]
    assert ep.metadata["spec"]["disturbances"][0]["kind"] == "contact_loss"
    for ev, plan in zip(events, spec.disturbances, strict=True):
        assert ev.released_ns is not None
        assert round(plan.start_s * 1e3) * 1_000_000 <= ev.start_ns < ev.end_ns <= 40_000_000_000
        assert ev.start_ns <= ev.released_ns
    for (a, pa), (b, pb) in itertools.pairwise(zip(events, spec.disturbances, strict=True)):
        assert a.released_ns is not None
        assert max(a.end_ns, a.released_ns) < b.start_ns  # in time order, no overlap
        # Planned time to get stiff again (an arm lifted with the forearm is off it later).
        assert pb.start_s - (pa.start_s + pa.hold_s) >= SEQUENCE_GAP_S - 1e-9
    # Wiping again after the last release: in contact at the end.
    f_n = ep.columns["force.z"][-500:]
    assert f_n.mean() > 0.3 * ep.columns["target_force.z"][-500:].mean()


def test_sequence_plan_fits_and_leaves_room_to_recover() -> None:
    for seed in range(30):
        spec = make_scenario("sequence", seed, 60.0)
        plan = spec.disturbances
        assert 4 <= len(plan) <= 6
        assert sum(d.kind == "contact_loss" for d in plan) <= 1
        assert spec.surface.drop == any(d.kind == "contact_loss" for d in plan)
        if spec.surface.kind == "moving":
            assert all(d.kind != "contact_loss" for d in plan)
        assert plan[0].start_s >= spec.settle_s + 1.5
        for a, b in itertools.pairwise(plan):
            assert b.start_s - (a.start_s + a.hold_s) >= SEQUENCE_GAP_S - 1e-9
        assert plan[-1].start_s + plan[-1].hold_s + SEQUENCE_TAIL_S <= 60.0 + 1e-9
        assert all(math.isfinite(d.hold_s) for d in plan)
    spec = make_scenario("sequence", 0, 60.0)
    assert spec.disturbance == spec.disturbances[0]  # what single-event callers read
    kinds = {d.kind for s in range(30) for d in make_scenario("sequence", s, 60.0).disturbances}
    assert kinds == set(KINDS)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"duration_s": 30.0}, r"scenario sequence: duration 30.0 s is too short \(at least 40"),
        ({"event_kinds": ("collision",) * 3}, r"scenario sequence: event_kinds .* must hold 4-6"),
        ({"event_kinds": ("collision", "wave", "dragging", "blocking")}, "must hold 4-6 of"),
        (
            {"event_kinds": ("contact_loss", "collision", "contact_loss", "dragging")},
            "scenario sequence: event_kinds has contact_loss more than once",
        ),
        (
            {"event_kinds": KINDS, "surface": "moving"},
            "scenario sequence: event_kinds .* must hold 4-6 of collision, blocking, dragging$",
        ),
        ({"event_stay_s": math.inf}, "scenario sequence: event_stay_s must be finite"),
        (
            {"event_kinds": ("blocking",) * 6, "event_start_s": 20.0},
            r"scenario sequence: duration 40.0 s is too short for its 6 events",
        ),
    ],
)
def test_bad_sequences_are_rejected(overrides: dict[str, object], message: str) -> None:
    duration = float(overrides.pop("duration_s", SEQUENCE_MIN_S))  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match=message):
        make_scenario("sequence", 1, duration, **overrides)


def test_event_kinds_is_for_sequences_only() -> None:
    with pytest.raises(ScenarioError, match="scenario collision: event_kinds applies to sequence"):
        make_scenario("collision", 1, 8.0, event_kinds=KINDS)
