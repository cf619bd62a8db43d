"""Scenarios of the wiping cell, randomised by seed, and the suites that group them.

Normal wiping: one scenario per surface (`flat`, `slope`, `step`, `concave`, `convex`, `moving`)
and `friction_change` (the surface's friction jumps mid-episode; normal, but different).
Disturbances with ground truth (on the flat table unless `surface=` overrides it):
- `collision`: a tray is put down on the path ahead of the sponge; event = robot-tray contact.
- `blocking`: a person's forearm moves in onto the path and stays; event = robot-arm contact.
  With `event_stay_s` the tray / forearm is taken away again after that time (so wiping can
  resume); without it, it stays to the end.
- `dragging`: a person pulls the wrist (ramped external force on link 7); event = force on.
- `contact_loss`: the table drops by a few cm; event = from the drop until contact is back.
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
from sim_collect.surfaces import SURFACE_KINDS, Surface
from sim_collect.wiping_pattern import WipingConfig

EVENT_SCENARIOS: tuple[str, ...] = ("collision", "blocking", "dragging", "contact_loss")
NORMAL_SCENARIOS: tuple[str, ...] = (*SURFACE_KINDS, "friction_change")
SCENARIOS: tuple[str, ...] = NORMAL_SCENARIOS + EVENT_SCENARIOS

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
    "calibration": SCENARIOS,
    # Held-out judging (`forcewatch evaluate`, bench_detection): the same cycle, other seeds.
    "test": SCENARIOS,
}
SUITE_SEED_OFFSET: dict[str, int] = {
    "train": 0,
    "eval": 1_000_003,
    "events": 2_000_003,
    "calibration": 3_000_017,
    "test": 4_000_037,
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
    "sensor_noise",
    "settle_s",
    "controller",
)


@dataclass(frozen=True)
class Disturbance:
    """The scenario's disturbance plan (times in s from the episode start).

    kind: "" (none) or a scenario name of EVENT_SCENARIOS or "friction_change".
    start_s: when it begins. lead_s: how far ahead on the path an object is put (collision,
    blocking). stay_s: how long the tray / forearm stays after start_s before the person takes
    it away (None: for good). duration_s: dragging hold time. ramp_s: dragging ramp time.
    magnitude: drag force [N], table drop [m] or new friction coefficient. direction: unit drag
    direction (world).
    """

    kind: str = ""
    start_s: float = 0.0
    lead_s: float = 0.5
    stay_s: float | None = None
    duration_s: float = 1.5
    ramp_s: float = 0.6
    magnitude: float = 0.0
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)


@dataclass(frozen=True)
class ScenarioSpec:
    """Everything that defines one episode; `to_json` goes into the episode metadata."""

    name: str
    seed: int
    duration_s: float
    surface: Surface
    pattern: WipingConfig
    target: TargetForce
    anchor: tuple[float, float] = (0.0, 0.0)
    settle_s: float = 1.0
    disturbance: Disturbance = field(default_factory=Disturbance)
    sensor_noise: tuple[float, float] = (0.05, 0.002)  # N, N*m (white, per sample)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-ready dict of the spec."""
        out = dataclasses.asdict(self)
        out["surface"] = dataclasses.asdict(self.surface)
        return out


def scenario_rng(name: str, seed: int) -> np.random.Generator:
    """Random generator of a (scenario, seed) pair, independent across scenario names."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(name.encode())]))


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
    min_s = 1.0 if name in NORMAL_SCENARIOS else 3.0
    if not (math.isfinite(duration_s) and duration_s >= min_s):
        raise ScenarioError(
            f"scenario {name}: duration {duration_s} s is too short (at least {min_s} s)"
        )
    rng = scenario_rng(name, seed)
    u = rng.uniform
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
    t_hi = max(t_lo, duration_s - 2.5)
    start = float(overrides.get("event_start_s", u(t_lo, t_hi)))
    if name not in SURFACE_KINDS and not 0.0 < start < duration_s:
        raise ScenarioError(
            f"scenario {name}: event_start_s {start} s is not inside the episode (0, {duration_s})"
        )
    dist = Disturbance()
    if overrides.get("event_stay_s") is not None and name not in ("collision", "blocking"):
        raise ScenarioError(f"scenario {name}: event_stay_s applies to collision and blocking only")
    if name == "friction_change":
        new = friction + (1.0 if u() < 0.5 else -1.0) * u(0.15, 0.3)
        new = min(max(new, 0.1), 0.9)
        dist = Disturbance("friction_change", start, magnitude=new)
    elif name in ("collision", "blocking"):
        stay = overrides.get("event_stay_s")
        if stay is not None and not (math.isfinite(float(stay)) and float(stay) > 0.0):
            raise ScenarioError(f"scenario {name}: event_stay_s {stay} s is not > 0")
        dist = Disturbance(
            name, start, lead_s=u(0.35, 0.6), stay_s=None if stay is None else float(stay)
        )
    elif name == "dragging":
        ang = u(-math.pi, math.pi)
        d = np.array([math.cos(ang), math.sin(ang), u(0.0, 0.4)])
        d /= np.linalg.norm(d)
        dist = Disturbance(
            "dragging",
            start,
            duration_s=u(1.0, 1.8),
            ramp_s=u(0.4, 0.8),
            magnitude=u(25.0, 45.0),
            direction=(float(d[0]), float(d[1]), float(d[2])),
        )
    elif name == "contact_loss":
        dist = Disturbance("contact_loss", start, magnitude=u(0.025, 0.04))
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
        disturbance=dist,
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
