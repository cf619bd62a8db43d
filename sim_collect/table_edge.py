"""Wiping over a table edge (`table_edge`): where the edge goes and how the path runs past it.

The flat table is cut short on one side (y) at `edge_y` (world, m), EDGE_MARGIN beyond the
wiping pattern's reach, and that edge is chamfered (`sim_collect.surfaces`): a smooth face at
EDGE_ANGLE_DEG (60 degrees) falls from the top down to EDGE_DEPTH (9 cm), deeper than the force
loop's offset bound (`ControllerConfig.max_force_offset`, 6 cm), so a sponge that lost contact
past the edge meets the chamfer coming back and slides up it instead of hitting a vertical face.
The excursion: the pattern's anchor moves toward the edge by `shift` (m) over `out_s` and back
over `back_s` (two rest-to-rest quintics, `WipingPattern.move_anchor`), while the pattern goes
on; `shift` is solved so that the path's farthest point runs `overshoot` (m) past the edge,
beyond where the chamfer lies at the offset bound's depth (3.5 cm out), so the sponge always
leaves the surface; preferably the path crosses the edge fast (then it leaves at the edge: a
chamfer the sponge can climb back is one a slow force loop could follow down) and comes back
slowly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim_collect.surfaces import CENTER_Y
from sim_collect.wiping_pattern import WipingConfig, WipingPattern

FloatArray = NDArray[np.float64]
EDGE_MARGIN = 0.06  # m from the pattern's reach to the edge (the sponge's half length: 4.5 cm)
OVERSHOOT_RANGE = (0.09, 0.12)  # m: how far the path's farthest point runs past the edge
BACK_RANGE_S = (1.6, 2.4)  # s: the anchor's move back onto the table, drawn
BACK_MAX_S = 3.0  # s: the longest move back once slowed to BACK_SPEED
BACK_SPEED = 0.1  # m/s: the move back's peak anchor speed, at most (when BACK_MAX_S allows)
OUT_S = (1.6, 1.2, 0.9, 0.6)  # s: the candidate moves out
OUT_SPEED = 0.3  # m/s: the move out's peak anchor speed, at most (when a plan allows)
CROSS_SPEED = 0.2  # m/s: the path's outward speed at the edge it is planned to reach
_DT = 0.005  # s: the planning grid
QUINTIC_PEAK = 1.875  # peak speed of a rest-to-rest quintic, in units of distance / duration


@dataclass(frozen=True)
class EdgePlan:
    """The excursion of one episode: side (+1 or -1 along y), edge_y [m, world], shift [m],
    out_s and back_s [s] (the anchor's moves), cross_speed [m/s] (the path's outward speed where
    it crosses the edge, as planned)."""

    side: float
    edge_y: float
    shift: float
    out_s: float
    back_s: float
    cross_speed: float


def bump(t: FloatArray, out_s: float, back_s: float) -> FloatArray:
    """The excursion's shape at t [s] from its start: 0 -> 1 over out_s, back to 0 over back_s
    (two rest-to-rest quintics, as move_anchor builds them)."""
    s = np.where(t <= out_s, t / out_s, 1.0 - (t - out_s) / back_s)
    s = np.clip(s, 0.0, 1.0)
    return np.asarray(s**3 * (10.0 - 15.0 * s + 6.0 * s * s))


def plan_edge(
    pattern: WipingConfig,
    anchor: tuple[float, float],
    start_s: float,
    settle_s: float,
    back_s: float,
    overshoot: float,
) -> EdgePlan:
    """The excursion starting at start_s [s] (episode time; the pattern starts at settle_s):
    the edge EDGE_MARGIN beyond the pattern's reach on a side (+-y), a move out of OUT_S and the
    shift that takes the path `overshoot` [m] past the edge, the move back slowed toward
    BACK_SPEED. Of those, one that crosses the edge at CROSS_SPEED or more (the force loop
    descends at most 0.15 m/s, so past the steep chamfer the sponge leaves the surface) with
    the anchor no faster than OUT_SPEED, and the smallest shift."""
    wiping = WipingPattern(pattern)
    loop = np.arange(0.0, pattern.period_s, _DT) + pattern.ramp_in_s
    y_loop = wiping.sample(loop)[0][:, 1]
    y0 = CENTER_Y + anchor[1]
    # The path without the excursion over the longest window a plan may take (world y, m).
    t = np.arange(0.0, max(OUT_S) + BACK_MAX_S, _DT)
    y_path = y0 + wiping.sample(t + start_s - settle_s)[0][:, 1]
    plans: list[EdgePlan] = []
    for side in (1.0, -1.0):
        edge_y = y0 + side * (float(np.max(side * y_loop)) + EDGE_MARGIN)
        beyond = side * (y_path - edge_y)  # m past the edge, without the excursion
        for out_s in OUT_S:
            plan = _solve(beyond, side, edge_y, out_s, back_s, overshoot)
            slow = min(max(back_s, QUINTIC_PEAK * plan.shift / BACK_SPEED), BACK_MAX_S)
            if slow > back_s:
                plan = _solve(beyond, side, edge_y, out_s, slow, overshoot)
            plans.append(plan)

    def rank(p: EdgePlan) -> tuple[bool, bool, float]:
        """Fast enough at the edge, not too fast out, then the smallest shift."""
        calm = QUINTIC_PEAK * p.shift / p.out_s <= OUT_SPEED
        return (p.cross_speed < CROSS_SPEED or not calm, not calm, p.shift)

    return min(plans, key=rank)


def _solve(
    beyond: FloatArray, side: float, edge_y: float, out_s: float, back_s: float, overshoot: float
) -> EdgePlan:
    """The plan whose shift takes the path's farthest point `overshoot` [m] past the edge;
    beyond (M,) [m]: how far the path without the excursion lies past the edge, every _DT from
    the excursion's start (bisection: the peak grows with the shift)."""
    n = round((out_s + back_s) / _DT)
    path = beyond[:n]
    shape = bump(np.arange(n, dtype=np.float64) * _DT, out_s, back_s)
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if float(np.max(path + mid * shape)) < overshoot:
            lo = mid
        else:
            hi = mid
    shift = 0.5 * (lo + hi)
    reach = path + shift * shape
    k = int(np.argmax(reach > 0.0))
    speed = float(np.gradient(reach, _DT)[k])
    return EdgePlan(side, edge_y, shift, out_s, back_s, speed)


def add_excursion(
    wiping: WipingPattern,
    side: float,
    shift: float,
    start_s: float,
    settle_s: float,
    out_s: float,
    back_s: float,
) -> None:
    """Put the excursion (module docstring) into `wiping`'s anchor moves (pattern time)."""
    t0 = start_s - settle_s
    wiping.move_anchor((0.0, side * shift), t0, out_s)
    wiping.move_anchor((0.0, 0.0), t0 + out_s, back_s)


def past_edge(y: float, edge_y: float, side: float) -> bool:
    """Whether world y [m] lies beyond the edge (off the table top)."""
    return side * (y - edge_y) > 0.0
