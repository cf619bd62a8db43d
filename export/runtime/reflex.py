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
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.errors import CalibrationError


@dataclass(frozen=True)
class ReflexRule:
    """threshold [N/s]; lag_s, persist_s [s]; feed_rate_hz: the controller rate it runs at."""

    threshold: float
    lag_s: float = 0.01
    persist_s: float = 0.01
    feed_rate_hz: float = 1000.0

    @property
    def lag(self) -> int:
        """Lag in samples of the feed rate."""
        return max(1, round(self.lag_s * self.feed_rate_hz))

    @property
    def persist(self) -> int:
        """Persistence in samples of the feed rate."""
        return max(1, round(self.persist_s * self.feed_rate_hz))

    def to_json(self) -> dict[str, Any]:
        """JSON form (calibration.json `reflex`)."""
        return {
            "kind": "force_rate",
            "threshold": self.threshold,
            "lag_s": self.lag_s,
            "persist_s": self.persist_s,
            "feed_rate_hz": self.feed_rate_hz,
            "units": "N/s",
            "rule": "abnormal while |F_k - F_{k-lag}| / (lag dt) >= threshold for persist samples",
        }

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
        return rule


class ForceRateReflex:
    """Streaming reflex: `update(force (D,) [N]) -> bool`, one call per controller sample."""

    def __init__(self, rule: ReflexRule) -> None:
        self.rule = rule
        self._scale = 1.0 / (rule.lag / rule.feed_rate_hz)
        self.reset()

    def reset(self) -> None:
        """Forget the history (start of an episode, or after stale data)."""
        self._past: deque[list[float]] = deque(maxlen=self.rule.lag + 1)
        self._run = 0

    def update(self, force: Sequence[float] | NDArray[np.float64]) -> bool:
        """True while the force rate stayed above threshold for the last `persist` samples;
        force (D,) [N].

        In Python floats, not numpy: a call per 1 kHz sample, where numpy's per-call overhead
        on 3-vectors cost about 25 us. The squares are summed in channel order, the same IEEE
        sequence as the batch form's np.linalg.norm(axis=1) (`export.calibration.baselines`).
        """
        past = self._past
        past.append(force.tolist() if isinstance(force, np.ndarray) else list(force))
        if len(past) <= self.rule.lag:
            self._run = 0
            return False
        sq = 0.0
        for new, old in zip(past[-1], past[0], strict=True):
            d = new - old
            sq += d * d
        rate = math.sqrt(sq) * self._scale
        self._run = self._run + 1 if rate >= self.rule.threshold else 0
        return self._run >= self.rule.persist
