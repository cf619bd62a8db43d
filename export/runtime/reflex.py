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
    None = always armed) (module docstring)."""

    threshold: float
    lag_s: float = 0.01
    persist_s: float = 0.01
    feed_rate_hz: float = 1000.0
    cone_threshold: float | None = None
    cone_persist_s: float = 0.02
    cone_min_force: float = 3.0
    cone_rearm_s: float | None = None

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
        self.reset()

    def reset(self) -> None:
        """Forget the history (start of an episode, or after stale data)."""
        self._past: deque[list[float]] = deque(maxlen=self.rule.lag + 1)
        self._run = 0
        self._cone_run = 0
        self.cone_on = False
        self._cone_spell = False

    def update(self, force: Sequence[float] | NDArray[np.float64], cone_armed: bool = True) -> bool:
        """True while the force rate stayed above threshold for the last `persist` samples, or
        (with a friction cone) |F_xy| / F_z for the last `cone_persist` in a spell that began
        while cone_armed; force (D,) [N], x, y, z first. `cone_on` tells whether the cone is on,
        armed or not (its persistence counts on while disarmed, as the batch statistic's does).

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
            ratio = math.hypot(f[0], f[1]) / fz if fz > self.rule.cone_min_force else 0.0
            self._cone_run = self._cone_run + 1 if ratio >= self._cone else 0
            self.cone_on = self._cone_run >= self._cone_persist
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
