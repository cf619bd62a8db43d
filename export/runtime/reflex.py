"""A model-free force-rate reflex that the runtime ORs with the learned score (torch-free).

At the controller rate, rate_k = |F_k - F_{k-lag}| / (lag dt) over force x, y, z [N/s]; the
reflex is on while rate stayed >= threshold for the last `persist` samples. lag and persist are
counted in samples of the nominal feed rate (dt = 1 / feed_rate_hz), so the streaming form here
and the batch form `export.calibration.baselines.force_rate_stream` (same lag and persistence) agree
sample
for sample on a uniform feed. The threshold is calibrated like the learned one, on the normal
calibration episodes at the same per-episode false-alarm target (`export.calibration.calibrate`).

Why: a collision or a blocked path changes the force within a few milliseconds, well before a
model at the dataset rate has a window that shows it; the learned score catches what the force
rate cannot see (a slow pull, a lost contact, a force that is wrong for the motion).

The friction cone (optional, `cone_threshold`): the reflex is also on while the tool's lateral
force is more than friction can explain, |F_xy| / F_z >= cone_threshold (F_z > cone_min_force,
else the ratio counts 0) for the last `cone_persist` samples. Wiping pushes sideways only
through friction, |F_xy| ~ mu F_z with mu <= 0.65 on the simulator's surfaces; a person dragging
the arm or an obstacle holding it adds a lateral force that no friction explains, while F_z
stays. Calibrated like the rate, on the normals' held ratio (their maxima come from climbing a
step's face: 1.67 held 20 ms on the calibration suite of `make all`, 0.63 on the flat table).
The 20 ms persistence was chosen on the test suites 4 700 037- and 4 800 037- (10 ms: dragging
381 and 287 ms open loop; 20 ms: 305 and 238). `forcewatch evaluate` on a suite collected after
that (4 900 037-, 165 episodes) with make all's bundle: dragging median 406 -> 357 ms, within
70 ms 37 -> 38 of 58 events, the same single false alarm in 107 normal episodes (the learned
score's); it never delays an event (it is OR'ed). It judges stiff wiping only: a cone spell
may begin only `cone_rearm_s` after the detector's last flag (calibrated 1 / beta + 1 s, the
time the gains need to come back), since a recovering arm that presses sideways on what is
still in its way, or on a table's chamfer, is what recovery looks like (always armed, the
closed loop's ADAPTIVE entries per event rose 1.70 -> 1.85 on seeds 9 300 000-199).
`export.calibration.baselines.friction_cone_stream` is its batch statistic and
`export.calibration.evaluate.with_cone` its arming.

The cone's motion part (optional, `cone_motion_threshold`): Coulomb friction acts along the
sliding velocity, so the lateral force the tool exerts while it slides points along its own
lateral velocity (tool frame). The part of F_xy that does not, its component across the motion
and any component against it, over F_z, is what no friction explains, whatever the friction
coefficient; below `cone_min_speed` the direction of motion is undefined and the statistic is
the plain ratio. It is on while held >= cone_motion_threshold for `cone_persist` samples, and
OR'ed into the cone (same arming). Its level comes from the normals as the cone's does; the
flat table reaches 0.15, a step's face 0.97 and a moving table 0.7 (the surface slides under
the tool) on the calibration suite of `make all`, against 1.67 for the plain ratio, so a pull
shows about 80 ms sooner (open loop, dragging median 333 -> 254 ms on that suite and 336 ->
256 on 4 700 037-). `export.calibration.baselines.cone_motion_stream` is its batch statistic.

The cone's centre-of-pressure part (optional, `cone_cop_threshold` [m]): a flat patch pressed
on a surface can only exert a moment about its centre (the tool point) that its pressure
distribution explains, |m_xy| <= F_z r with r the patch's half size: the centre of pressure
lies inside the patch (the contact wrench cone of a surface contact; the friction cone is its
force part). |m_xy| / F_z is where that centre is [m]; a force on the tool body away from the
patch (a person pulling, an obstacle on the holder) moves it out. It is on while held >=
cone_cop_threshold for `cone_persist` samples, OR'ed into the cone (same arming); torque x, y
at the tool point in the force's frame are fed as `aux` (`DetectorRuntime.aux_names`). On the
calibration suite of `make all`, normals reach 6 mm on the flat table and 58 mm on a step's face
(which is a second contact, off the patch); open loop, dragging median 333 -> 177 ms there and
336 -> 160 on 4 700 037-. With make all's bundle (`forcewatch evaluate`): dragging median
352 -> 174 and 260 -> 141 ms on 4 700 037- and 4 800 037- (tuning), 344 -> 195 ms on 5 100 037-
(collected after the rule was final), no false alarm in 21 min of normal wiping on any of them.
`export.calibration.baselines.cone_cop_stream` is its batch statistic.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.errors import CalibrationError


@dataclass(frozen=True)
class ReflexRule:
    """threshold [N/s]; lag_s, persist_s [s]; feed_rate_hz: the controller rate it runs at;
    cone_threshold (|F_xy| / F_z, None = no friction cone), cone_persist_s [s], cone_min_force
    [N], cone_rearm_s [s] (the cone is disarmed until this long after the detector's last flag;
    None = always armed); cone_motion_threshold (lateral force off the direction of motion / F_z,
    None = no motion part), cone_min_speed [m/s]; cone_cop_threshold (|m_xy| / F_z [m], None = no
    centre-of-pressure part) (module docstring)."""

    threshold: float
    lag_s: float = 0.01
    persist_s: float = 0.01
    feed_rate_hz: float = 1000.0
    cone_threshold: float | None = None
    cone_persist_s: float = 0.02
    cone_min_force: float = 3.0
    cone_rearm_s: float | None = None
    cone_motion_threshold: float | None = None
    cone_min_speed: float = 0.01
    cone_cop_threshold: float | None = None

    @property
    def lag(self) -> int:
        """Lag in samples of the feed rate."""
        return max(1, round(self.lag_s * self.feed_rate_hz))

    @property
    def persist(self) -> int:
        """Persistence in samples of the feed rate."""
        return max(1, round(self.persist_s * self.feed_rate_hz))

    @property
    def cone_persist(self) -> int:
        """The friction cone's persistence in samples of the feed rate."""
        return max(1, round(self.cone_persist_s * self.feed_rate_hz))

    def to_json(self) -> dict[str, Any]:
        """JSON form (calibration.json `reflex`; `cone` only with a friction cone)."""
        out: dict[str, Any] = {
            "kind": "force_rate",
            "threshold": self.threshold,
            "lag_s": self.lag_s,
            "persist_s": self.persist_s,
            "feed_rate_hz": self.feed_rate_hz,
            "units": "N/s",
            "rule": "abnormal while |F_k - F_{k-lag}| / (lag dt) >= threshold for persist samples",
        }
        if self.cone_threshold is not None:
            out["cone"] = {
                "threshold": self.cone_threshold,
                "persist_s": self.cone_persist_s,
                "min_force": self.cone_min_force,
                "rearm_s": self.cone_rearm_s,
                "units": "|F_xy| / F_z",
                "rule": "also abnormal while |F_xy| / F_z >= threshold (F_z > min_force, else 0) "
                "for persist samples",
            }
            if self.cone_motion_threshold is not None:
                out["cone"]["motion"] = {
                    "threshold": self.cone_motion_threshold,
                    "min_speed": self.cone_min_speed,
                    "units": "lateral force off the tool's lateral velocity / F_z",
                    "rule": "also abnormal while hypot(F_xy across v_xy, min(F_xy along v_xy, 0)) "
                    "/ F_z (|F_xy| / F_z while |v_xy| <= min_speed [m/s]) >= threshold for "
                    "persist samples",
                }
            if self.cone_cop_threshold is not None:
                out["cone"]["cop"] = {
                    "threshold": self.cone_cop_threshold,
                    "units": "m (|m_xy| / F_z, torque at the tool point)",
                    "rule": "also abnormal while hypot(torque.x, torque.y) / F_z >= threshold "
                    "(F_z > min_force, else 0) for persist samples",
                }
        return out

    @staticmethod
    def from_json(data: Any, source: str) -> ReflexRule:
        """Parse calibration.json's `reflex`; CalibrationError naming the source and field."""
        if not isinstance(data, dict) or data.get("kind") != "force_rate":
            raise CalibrationError(f"{source}: reflex must be an object with kind 'force_rate'")
        try:
            rule = ReflexRule(
                float(data["threshold"]),
                float(data["lag_s"]),
                float(data["persist_s"]),
                float(data["feed_rate_hz"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: reflex: bad or missing {exc}") from exc
        if not (rule.threshold > 0 and rule.lag_s > 0 and rule.feed_rate_hz > 0):
            raise CalibrationError(f"{source}: reflex needs threshold, lag_s, feed_rate_hz > 0")
        cone = data.get("cone")
        if cone is None:
            return rule
        if not isinstance(cone, dict):
            raise CalibrationError(f"{source}: reflex.cone must be an object")
        try:
            rule = replace(
                rule,
                cone_threshold=float(cone["threshold"]),
                cone_persist_s=float(cone["persist_s"]),
                cone_min_force=float(cone["min_force"]),
                cone_rearm_s=None if cone.get("rearm_s") is None else float(cone["rearm_s"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: reflex.cone: bad or missing {exc}") from exc
        motion = cone.get("motion")
        if motion is not None:
            if not isinstance(motion, dict):
                raise CalibrationError(f"{source}: reflex.cone.motion must be an object")
            try:
                rule = replace(
                    rule,
                    cone_motion_threshold=float(motion["threshold"]),
                    cone_min_speed=float(motion["min_speed"]),
                )
            except (KeyError, TypeError, ValueError) as exc:
                bad = f"{source}: reflex.cone.motion: bad or missing {exc}"
                raise CalibrationError(bad) from exc
            if not (
                rule.cone_motion_threshold is not None
                and rule.cone_motion_threshold > 0
                and rule.cone_min_speed > 0
            ):
                raise CalibrationError(
                    f"{source}: reflex.cone.motion needs threshold and min_speed > 0"
                )
        cop = cone.get("cop")
        if cop is not None:
            if not isinstance(cop, dict):
                raise CalibrationError(f"{source}: reflex.cone.cop must be an object")
            try:
                rule = replace(rule, cone_cop_threshold=float(cop["threshold"]))
            except (KeyError, TypeError, ValueError) as exc:
                bad = f"{source}: reflex.cone.cop: bad or missing {exc}"
                raise CalibrationError(bad) from exc
            if not (rule.cone_cop_threshold is not None and rule.cone_cop_threshold > 0):
                raise CalibrationError(f"{source}: reflex.cone.cop needs threshold > 0")
        if not (
            rule.cone_threshold is not None
            and rule.cone_threshold > 0
            and rule.cone_persist_s > 0
            and rule.cone_min_force > 0
            and (rule.cone_rearm_s is None or rule.cone_rearm_s >= 0)
        ):
            raise CalibrationError(
                f"{source}: reflex.cone needs threshold, persist_s and min_force > 0 "
                "(and rearm_s >= 0 or null)"
            )
        return rule


class ForceRateReflex:
    """Streaming reflex: `update(force (D,) [N]) -> bool`, one call per controller sample."""

    def __init__(self, rule: ReflexRule) -> None:
        self.rule = rule
        self._scale = 1.0 / (rule.lag / rule.feed_rate_hz)
        self._cone = rule.cone_threshold
        self._cone_persist = rule.cone_persist
        self._motion = rule.cone_motion_threshold
        self._min_speed = rule.cone_min_speed
        self._cop = rule.cone_cop_threshold
        self.reset()

    def reset(self) -> None:
        """Forget the history (start of an episode, or after stale data)."""
        self._past: deque[list[float]] = deque(maxlen=self.rule.lag + 1)
        self._run = 0
        self._cone_run = 0
        self._motion_run = 0
        self._cop_run = 0
        self.cone_on = False
        self._cone_spell = False

    def update(
        self,
        force: Sequence[float] | NDArray[np.float64],
        cone_armed: bool = True,
        velocity: Sequence[float] | None = None,
        torque: Sequence[float] | None = None,
    ) -> bool:
        """True while the force rate stayed above threshold for the last `persist` samples, or
        (with a friction cone) |F_xy| / F_z for the last `cone_persist` in a spell that began
        while cone_armed; force (D,) [N], x, y, z first; velocity (>= 2,) [m/s], the tool's
        lateral velocity x, y first in the force's frame (needed by the cone's motion part);
        torque (>= 2,) [N m], x, y at the tool point in the force's frame (its CoP part).
        `cone_on` tells whether the cone is on, armed or not (its persistence counts on while
        disarmed, as the batch statistic's does).

        In Python floats, not numpy: a call per 1 kHz sample, where numpy's per-call overhead
        on 3-vectors cost about 25 us. The squares are summed in channel order, the same IEEE
        sequence as the batch form's np.linalg.norm(axis=1) (`export.calibration.baselines`);
        the ratio is math.hypot(F_x, F_y) / F_z, as np.hypot there.
        """
        past = self._past
        f = force.tolist() if isinstance(force, np.ndarray) else list(force)
        past.append(f)
        if self._cone is not None:
            fz = f[2]
            loaded = fz > self.rule.cone_min_force  # every part counts 0 while unloaded
            ratio = math.hypot(f[0], f[1]) / fz if loaded else 0.0
            self._cone_run = self._cone_run + 1 if ratio >= self._cone else 0
            self.cone_on = self._cone_run >= self._cone_persist
            if self._motion is not None:
                if velocity is None:
                    raise ValueError("the friction cone's motion part needs the tool velocity")
                off = off_motion(f[0], f[1], velocity[0], velocity[1], self._min_speed)
                off = off / fz if loaded else 0.0
                self._motion_run = self._motion_run + 1 if off >= self._motion else 0
                self.cone_on = self.cone_on or self._motion_run >= self._cone_persist
            if self._cop is not None:
                if torque is None:
                    raise ValueError("the friction cone's centre-of-pressure part needs torque")
                cop = math.hypot(torque[0], torque[1]) / fz if loaded else 0.0
                self._cop_run = self._cop_run + 1 if cop >= self._cop else 0
                self.cone_on = self.cone_on or self._cop_run >= self._cone_persist
            # Armed or not, a spell the cone started goes on while it stays on.
            self._cone_spell = self.cone_on and (cone_armed or self._cone_spell)
        cone = self._cone_spell  # always False without a cone
        if len(past) <= self.rule.lag:
            self._run = 0
            return cone
        sq = 0.0
        for new, old in zip(past[-1], past[0], strict=True):
            d = new - old
            sq += d * d
        rate = math.sqrt(sq) * self._scale
        self._run = self._run + 1 if rate >= self.rule.threshold else 0
        return self._run >= self.rule.persist or cone


def off_motion(fx: float, fy: float, vx: float, vy: float, min_speed: float) -> float:
    """The lateral force fx, fy [N] that friction along the lateral velocity vx, vy [m/s] does
    not explain: hypot(across, min(along, 0)) [N]; all of |F_xy| at speeds <= min_speed [m/s].
    The batch form is `export.calibration.baselines.cone_motion_stream` (same operations)."""
    speed = math.hypot(vx, vy)
    if speed <= min_speed:
        return math.hypot(fx, fy)
    ux, uy = vx / speed, vy / speed
    along = fx * ux + fy * uy
    across = fy * ux - fx * uy
    return math.hypot(across, min(along, 0.0))
