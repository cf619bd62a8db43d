"""Scenarios of the wiping cell, randomised by seed, and the suites that group them.

Normal wiping: one scenario per surface (`flat`, `slope`, `step`, `concave`, `convex`, `moving`)
and `friction_change` (the surface's friction jumps mid-episode; normal, but different).
Disturbances with ground truth, each of which ends within a few seconds by default (as in the
paper's Fig. 7), on a surface drawn uniformly from SURFACE_KINDS unless `surface=` overrides it
(`contact_loss` never on `moving`: both need the table's one slide):
- `collision`: a tray is put down on the path ahead of the sponge and taken away again
  stay_s ~ U(1, 3) s later; event = robot-tray contact.
- `blocking`: a person's forearm slides in onto the path (HAND_ARRIVAL_S = 1.33 s), stays
  U(1, 3) s and is withdrawn; event = robot-arm contact.
  `event_stay_s` fixes the time from the start to the removal; `event_stay_s=math.inf` keeps the
  tray / forearm for good (Disturbance.stay_s None).
- `dragging`: a person pulls the wrist (ramped external force on link 7); event = force on;
  released at the end of the ramp-down.
- `contact_loss`: the table drops by a few cm; event = from the drop until contact is back.
- `table_edge` (always on the flat table, cut short at a chamfered side edge beside the pattern,
  `sim_collect.table_edge`): the path runs past the edge and back; event (kind contact_loss) =
  from the sponge's loss of contact past the edge until contact is back on the top.
  It came after the suites were fixed: `calibration`, `test`, `eval` and `sequence` keep the
  four older event scenarios (SUITE_EVENT_SCENARIOS), so their episodes are unchanged.
`sequence` (not in the single-event suites): one long episode (at least SEQUENCE_MIN_S, 60 s or
more is the intended use) with 4-6 of those disturbances in a row on one random surface, each
ending physically, at least SEQUENCE_GAP_S apart (release to next start), so that a closed-loop
controller must get back to stiff wiping between them. `ScenarioSpec.disturbances` holds the
plan; `ScenarioSpec.disturbance` is its first entry (or none) for single-disturbance callers.

The normal scenarios draw exactly what they drew before events ended and moved surfaces: every
new number comes after the old draws or from its own generator (`scenario_rng(name + "/...")`),
so their episodes stay bit-identical.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from sim_collect.controller import ControllerConfig
from sim_collect.errors import ScenarioError
from sim_collect.reference import TargetForce
from sim_collect.scene import HAND_ARRIVAL_S
from sim_collect.surfaces import EDGE_KEY, SURFACE_KINDS, Surface
from sim_collect.table_edge import BACK_MAX_S, BACK_RANGE_S, OUT_S, OVERSHOOT_RANGE, plan_edge
from sim_collect.wiping_pattern import WipingConfig

# The event scenarios the fixed suites (and `sequence`'s draws) cycle over, as before table_edge.
SUITE_EVENT_SCENARIOS: tuple[str, ...] = ("collision", "blocking", "dragging", "contact_loss")
TABLE_EDGE = "table_edge"
EVENT_SCENARIOS: tuple[str, ...] = (*SUITE_EVENT_SCENARIOS, TABLE_EDGE)
NORMAL_SCENARIOS: tuple[str, ...] = (*SURFACE_KINDS, "friction_change")
SEQUENCE = "sequence"
# One scenario, at most one disturbance.
SINGLE_SCENARIOS: tuple[str, ...] = NORMAL_SCENARIOS + EVENT_SCENARIOS
# What the calibration and test suites cycle over (fixed: their episodes must not change).
SUITE_SINGLE_SCENARIOS: tuple[str, ...] = NORMAL_SCENARIOS + SUITE_EVENT_SCENARIOS
SCENARIOS: tuple[str, ...] = (*SINGLE_SCENARIOS, SEQUENCE)

# Suites: scenarios cycled over the episodes; eval seeds are offset so they are held out.
SUITES: dict[str, tuple[str, ...]] = {
    "train": ("flat", "slope", "step", "concave", "convex", "moving", "friction_change", "flat"),
    "eval": (
        "flat",
        "collision",
        "blocking",
        "dragging",
        "contact_loss",
        "slope",
        "friction_change",
        "convex",
    ),
    "events": EVENT_SCENARIOS,
    # Threshold calibration: every normal scenario, then every event kind (7 of 11 normal).
    "calibration": SUITE_SINGLE_SCENARIOS,
    # Held-out judging (`forcewatch evaluate`, bench_detection): the same cycle, other seeds.
    "test": SUITE_SINGLE_SCENARIOS,
    # Long closed-loop episodes with several disturbances (needs --duration >= SEQUENCE_MIN_S).
    "sequence": (SEQUENCE,),
}
SUITE_SEED_OFFSET: dict[str, int] = {
    "train": 0,
    "eval": 1_000_003,
    "events": 2_000_003,
    "calibration": 3_000_017,
    "test": 4_000_037,
    "sequence": 5_000_011,
}

OVERRIDE_KEYS: tuple[str, ...] = (
    "surface",
    "friction",
    "angle_deg",
    "step_height",
    "radius",
    "shape",
    "period_s",
    "target",
    "event_start_s",
    "event_stay_s",
    "event_kinds",
    "sensor_noise",
    "settle_s",
    "controller",
)

STAY_RANGE_S = (1.0, 3.0)  # s the tray lies / the forearm stays in place before it is removed
SEQUENCE_MIN_S = 40.0  # s: 4 events of the longest kind (blocking, 4.3 s) with their gaps fit
SEQUENCE_EVENTS = (4, 6)  # fewest and most disturbances of a sequence
# s from a release to the next start: the gains need 1/beta + 1 s = 3.5 s back to full stiffness.
SEQUENCE_GAP_S = 5.0
SEQUENCE_TAIL_S = 4.0  # s after the last release, to see the return to stiff wiping
# s planned from a table drop to contact back (it takes about 0.3-0.6 s; the real time is
# measured and recorded as released_ns).
CONTACT_BACK_S = 2.0


@dataclass(frozen=True)
class Disturbance:
    """One disturbance of the scenario's plan (times in s from the episode start).

    kind: "" (none) or a scenario name of EVENT_SCENARIOS or "friction_change".
    start_s: when it begins. lead_s: how far ahead on the path an object is put (collision,
    blocking). stay_s: how long the tray / forearm stays after start_s before the person takes
    it away (None: for good). duration_s: dragging hold time; table_edge: the anchor's move
    out [s]. ramp_s: dragging ramp time; table_edge: the anchor's move back [s]. magnitude:
    drag force [N], table drop [m], new friction coefficient or table_edge's anchor shift [m].
    direction: unit drag direction (world); table_edge: (0, +-1, 0), the side of the edge.
    """

    kind: str = ""
    start_s: float = 0.0
    lead_s: float = 0.5
    stay_s: float | None = None
    duration_s: float = 1.5
    ramp_s: float = 0.6
    magnitude: float = 0.0
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)

    @property
    def hold_s(self) -> float:
        """Planned time [s] from start_s to the physical end (inf: never ends)."""
        if self.kind in ("collision", "blocking"):
            return math.inf if self.stay_s is None else self.stay_s
        if self.kind == "dragging":
            return 2.0 * self.ramp_s + self.duration_s
        if self.kind == "contact_loss":
            return CONTACT_BACK_S
        if self.kind == TABLE_EDGE:
            return self.duration_s + self.ramp_s
        return math.inf if self.kind == "friction_change" else 0.0


@dataclass(frozen=True)
class ScenarioSpec:
    """Everything that defines one episode; `to_json` goes into the episode metadata.

    disturbances: the plan in time order (empty for normal wiping; one entry for a single-event
    scenario; several for `sequence`).
    """

    name: str
    seed: int
    duration_s: float
    surface: Surface
    pattern: WipingConfig
    target: TargetForce
    anchor: tuple[float, float] = (0.0, 0.0)
    settle_s: float = 1.0
    disturbances: tuple[Disturbance, ...] = ()
    sensor_noise: tuple[float, float] = (0.05, 0.002)  # N, N*m (white, per sample)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    @property
    def disturbance(self) -> Disturbance:
        """The first disturbance of the plan, or an empty one (kind "") without any."""
        return self.disturbances[0] if self.disturbances else Disturbance()

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-ready dict of the spec: `disturbance` (the first, as before the plan could
        hold several) and, only for a plan of several, `disturbances` (all of them)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "disturbances":
                out["disturbance"] = dataclasses.asdict(self.disturbance)
                if len(self.disturbances) > 1:
                    out["disturbances"] = [dataclasses.asdict(d) for d in self.disturbances]
            else:
                out[f.name] = _plain(getattr(self, f.name))
        return out


def _plain(value: Any) -> Any:
    """A field value as `dataclasses.asdict` gives it (dataclasses to dicts, recursively)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return value


def scenario_rng(name: str, seed: int) -> np.random.Generator:
    """Random generator of a (scenario, seed) pair, independent across scenario names."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(name.encode())]))


def _stay_override(name: str, overrides: dict[str, Any]) -> tuple[bool, float | None]:
    """The checked `event_stay_s` override: (given, seconds or None for good from math.inf)."""
    if overrides.get("event_stay_s") is None:
        return False, None
    if name not in ("collision", "blocking", SEQUENCE):
        raise ScenarioError(f"scenario {name}: event_stay_s applies to collision and blocking only")
    try:
        stay = float(overrides["event_stay_s"])
    except (TypeError, ValueError):
        raise ScenarioError(
            f"scenario {name}: event_stay_s {overrides['event_stay_s']!r} is not a number"
        ) from None
    if not stay > 0.0:
        raise ScenarioError(
            f"scenario {name}: event_stay_s {overrides['event_stay_s']} s is not > 0"
        )
    if math.isinf(stay):
        if name == SEQUENCE:
            raise ScenarioError(f"scenario {name}: event_stay_s must be finite (every event ends)")
        return True, None
    return True, stay


def _event(
    kind: str, start: float, rng: np.random.Generator, stay: tuple[bool, float | None]
) -> Disturbance:
    """A disturbance of event `kind` at `start` [s], its parameters drawn from `rng` (in the order
    the single-event scenarios have always drawn them, the stay last); `stay` as
    `_stay_override` gives it."""
    u = rng.uniform
    if kind in ("collision", "blocking"):
        lead = u(0.35, 0.6)
        drawn = u(*STAY_RANGE_S) + (HAND_ARRIVAL_S if kind == "blocking" else 0.0)
        return Disturbance(kind, start, lead_s=lead, stay_s=stay[1] if stay[0] else drawn)
    if kind == "dragging":
        ang = u(-math.pi, math.pi)
        d = np.array([math.cos(ang), math.sin(ang), u(0.0, 0.4)])
        d /= np.linalg.norm(d)
        return Disturbance(
            "dragging",
            start,
            duration_s=u(1.0, 1.8),
            ramp_s=u(0.4, 0.8),
            magnitude=u(25.0, 45.0),
            direction=(float(d[0]), float(d[1]), float(d[2])),
        )
    if kind == TABLE_EDGE:
        # The side, the anchor shift (magnitude) and the move out (duration_s) are solved by
        # make_scenario once the pattern is known; lead_s carries the drawn overshoot past the
        # edge [m] and ramp_s the drawn move back [s] until then.
        return Disturbance(TABLE_EDGE, start, lead_s=u(*OVERSHOOT_RANGE), ramp_s=u(*BACK_RANGE_S))
    return Disturbance("contact_loss", start, magnitude=u(0.025, 0.04))


def _edge_plan(
    dist: Disturbance, pattern: WipingConfig, anchor: tuple[float, float], settle_s: float
) -> tuple[Disturbance, float]:
    """table_edge's disturbance with its solved anchor shift, and the edge's world y [m]."""
    edge = plan_edge(pattern, anchor, dist.start_s, settle_s, dist.ramp_s, dist.lead_s)
    planned = dataclasses.replace(
        dist,
        lead_s=0.0,
        duration_s=edge.out_s,
        ramp_s=edge.back_s,
        magnitude=edge.shift,
        direction=(0.0, edge.side, 0.0),
    )
    return planned, edge.edge_y


def _event_surface(name: str, seed: int, overrides: dict[str, Any], can_drop: bool) -> str:
    """The surface kind of an event scenario: `surface=` or one drawn uniformly from its own
    generator (never `moving` when the table must drop)."""
    kinds = tuple(k for k in SURFACE_KINDS if not (can_drop and k == "moving"))
    if "surface" in overrides:
        kind = str(overrides["surface"])
        if can_drop and kind == "moving":
            raise ScenarioError(
                f"scenario {name}: surface moving cannot drop (its slide drives the table along y)"
            )
        return kind
    return str(kinds[int(scenario_rng(name + "/surface", seed).integers(len(kinds)))])


def _sequence_plan(
    seed: int, duration_s: float, first_s: float, surface: str, overrides: dict[str, Any]
) -> tuple[Disturbance, ...]:
    """4-6 disturbances that fit into the episode: kinds drawn at random (contact_loss at most
    once, never on `moving`), release to next start SEQUENCE_GAP_S plus a random share of the
    room left, the first at `first_s` plus its share, SEQUENCE_TAIL_S after the last release."""
    rng = scenario_rng(SEQUENCE + "/events", seed)
    stay = _stay_override(SEQUENCE, overrides)
    pool = [k for k in SUITE_EVENT_SCENARIOS if not (surface == "moving" and k == "contact_loss")]
    given = overrides.get("event_kinds")
    if given is not None:
        kinds = [str(k) for k in given]
        bad = [k for k in kinds if k not in pool]
        if bad or not SEQUENCE_EVENTS[0] <= len(kinds) <= SEQUENCE_EVENTS[1]:
            raise ScenarioError(
                f"scenario {SEQUENCE}: event_kinds {tuple(kinds)} must hold "
                f"{SEQUENCE_EVENTS[0]}-{SEQUENCE_EVENTS[1]} of {', '.join(pool)}"
            )
        if kinds.count("contact_loss") > 1:
            raise ScenarioError(f"scenario {SEQUENCE}: event_kinds has contact_loss more than once")
    else:
        kinds = []
        for _ in range(int(rng.integers(SEQUENCE_EVENTS[0], SEQUENCE_EVENTS[1] + 1))):
            kinds.append(str(pool[int(rng.integers(len(pool)))]))
            if kinds[-1] == "contact_loss":
                pool.remove("contact_loss")
    plan = [_event(k, 0.0, rng, stay) for k in kinds]

    def needed(events: list[Disturbance]) -> float:
        gaps = SEQUENCE_GAP_S * (len(events) - 1)
        return first_s + sum(e.hold_s for e in events) + gaps + SEQUENCE_TAIL_S

    while given is None and len(plan) > SEQUENCE_EVENTS[0] and needed(plan) > duration_s:
        plan.pop()
    room = duration_s - needed(plan)
    if room < 0.0:
        raise ScenarioError(
            f"scenario {SEQUENCE}: duration {duration_s} s is too short for its "
            f"{len(plan)} events (they need {needed(plan):.1f} s)"
        )
    share = rng.dirichlet(np.ones(len(plan) + 1)) * room
    out, t = [], first_s
    for j, ev in enumerate(plan):
        t += float(share[j])
        out.append(dataclasses.replace(ev, start_s=t))
        t += ev.hold_s + SEQUENCE_GAP_S
    return tuple(out)


def make_scenario(name: str, seed: int, duration_s: float, **overrides: Any) -> ScenarioSpec:
    """The randomised spec of scenario `name` for `seed`; `overrides` fix chosen parameters."""
    if name not in SCENARIOS:
        raise ScenarioError(f"scenario {name!r} is unknown (have: {', '.join(SCENARIOS)})")
    unknown = sorted(set(overrides) - set(OVERRIDE_KEYS))
    if unknown:
        raise ScenarioError(
            f"scenario {name}: unknown override(s) {', '.join(unknown)} "
            f"(have: {', '.join(OVERRIDE_KEYS)})"
        )
    if "event_kinds" in overrides and name != SEQUENCE:
        raise ScenarioError(f"scenario {name}: event_kinds applies to {SEQUENCE} only")
    min_s = 1.0 if name in NORMAL_SCENARIOS else SEQUENCE_MIN_S if name == SEQUENCE else 3.0
    if not (math.isfinite(duration_s) and duration_s >= min_s):
        raise ScenarioError(
            f"scenario {name}: duration {duration_s} s is too short (at least {min_s} s)"
        )
    has_events = name in EVENT_SCENARIOS or name == SEQUENCE
    rng = scenario_rng(name, seed)
    u = rng.uniform
    if name == TABLE_EDGE:
        kind = str(overrides.get("surface", "flat"))
        if kind != "flat":
            raise ScenarioError(f"scenario {name}: surface {kind} has no table edge (only flat)")
    elif has_events:
        kind = _event_surface(name, seed, overrides, name == "contact_loss")
    else:
        kind = str(overrides.get("surface", name if name in SURFACE_KINDS else "flat"))
    friction = float(overrides.get("friction", u(0.25, 0.65)))
    surface_kw: dict[str, Any] = {
        "kind": kind,
        "friction": friction,
        "angle_deg": float(overrides.get("angle_deg", u(5.0, 20.0))),
        "step_height": float(overrides.get("step_height", u(0.01, 0.02))),
        "radius": float(overrides.get("radius", u(0.5, 0.9))),
        "drive_amplitude": u(0.03, 0.05),
        "drive_period": u(4.0, 7.0),
        "drop": name == "contact_loss",
    }
    surface = Surface(**surface_kw)
    shape_name = str(overrides.get("shape", "circles" if u() < 0.6 else "zigzag"))
    if shape_name not in ("circles", "zigzag"):
        raise ScenarioError(f"scenario {name}: shape {shape_name!r} is not circles or zigzag")
    shape: Literal["circles", "zigzag"] = "circles" if shape_name == "circles" else "zigzag"
    period = float(overrides.get("period_s", u(5.0, 8.0)))
    pattern = WipingConfig(
        shape=shape,
        width_m=u(0.14, 0.18),
        length_m=u(0.2, 0.26),
        period_s=period,
        n_strokes=int(rng.integers(3, 5)),
        circle_radius_m=u(0.03, 0.05),
        zigzag_sharpness=0.6,
        ramp_in_s=1.0,
    )
    target_kind = str(overrides.get("target", "sine" if u() < 0.75 else "constant"))
    if target_kind not in ("sine", "constant"):
        raise ScenarioError(f"scenario {name}: target {target_kind!r} is not sine or constant")
    target = TargetForce(10.0, 5.0 if target_kind == "sine" else 0.0, period)
    anchor = (u(-0.03, 0.03), u(-0.03, 0.03))
    settle = float(overrides.get("settle_s", 1.0))
    t_lo = settle + 1.5
    # table_edge: the excursion (out and back) ends inside the episode.
    tail = max(OUT_S) + BACK_MAX_S + 1.5 if name == TABLE_EDGE else 2.5
    t_hi = max(t_lo, duration_s - tail)
    start = float(overrides.get("event_start_s", u(t_lo, t_hi)))
    if name not in SURFACE_KINDS and not 0.0 < start < duration_s:
        raise ScenarioError(
            f"scenario {name}: event_start_s {start} s is not inside the episode (0, {duration_s})"
        )
    stay = _stay_override(name, overrides)
    plan: tuple[Disturbance, ...] = ()
    if name == "friction_change":
        new = friction + (1.0 if u() < 0.5 else -1.0) * u(0.15, 0.3)
        new = min(max(new, 0.1), 0.9)
        plan = (Disturbance("friction_change", start, magnitude=new),)
    elif name == TABLE_EDGE:
        edge, edge_y = _edge_plan(_event(name, start, rng, stay), pattern, anchor, settle)
        plan = (edge,)
        surface = dataclasses.replace(surface, extra={EDGE_KEY: edge_y})
    elif name in EVENT_SCENARIOS:
        plan = (_event(name, start, rng, stay),)
    elif name == SEQUENCE:
        first = float(overrides.get("event_start_s", t_lo))
        plan = _sequence_plan(seed, float(duration_s), first, kind, overrides)
        if any(d.kind == "contact_loss" for d in plan):
            surface = dataclasses.replace(surface, drop=True)
    noise = overrides.get("sensor_noise", (0.05, 0.002))
    controller = overrides.get("controller", ControllerConfig())
    return ScenarioSpec(
        name=name,
        seed=seed,
        duration_s=float(duration_s),
        surface=surface,
        pattern=pattern,
        target=target,
        anchor=anchor,
        settle_s=settle,
        disturbances=plan,
        sensor_noise=(float(noise[0]), float(noise[1])),
        controller=controller,
    )


def suite_episodes(suite: str, episodes: int, seed: int) -> list[tuple[str, int]]:
    """(scenario, seed) of each episode of `suite`: the suite's scenarios cycled."""
    if suite not in SUITES:
        raise ScenarioError(f"suite {suite!r} is unknown (have: {', '.join(SUITES)})")
    names = SUITES[suite]
    base = seed + SUITE_SEED_OFFSET[suite]
    return [(names[i % len(names)], base + i) for i in range(episodes)]
