"""A model-free baseline detector: abnormal while the contact force leaves fixed limits.

It implements `export.runtime.detection.Detector` without a learned model: the force is abnormal
when its tangential part exceeds `lateral_limit` or its normal part leaves
[normal_low, normal_high] for longer than `hold_s`. Its abnormal score integrates the excess
[N*s]. It is what the learned detector is compared with, and it drives the controller's mode
machine in tests and demos without a bundle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from export.runtime.detection import Detection


class ForceLimitDetector:
    """Abnormal when |force_xy| > lateral_limit or force_z outside [normal_low, normal_high] [N]."""

    def __init__(
        self,
        lateral_limit: float = 12.0,
        normal_low: float = -math.inf,
        normal_high: float = 30.0,
        hold_s: float = 0.02,
        release_s: float = 0.3,
    ) -> None:
        self.lateral_limit = lateral_limit
        self.normal_low = normal_low
        self.normal_high = normal_high
        self.hold_ns = round(hold_s * 1e9)
        self.release_ns = round(release_s * 1e9)
        self.reset()

    def reset(self) -> None:
        """Forget the history (start of an episode)."""
        self._score = 0.0
        self._since: int | None = None
        self._last_bad: int | None = None
        self._abnormal = False
        self._t_prev: int | None = None

    def update(
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
        aux: Sequence[float] | None = None,
    ) -> Detection:
        """Take one sample (command is ignored); NaN input counts as abnormal (the safe side is
        soft)."""
        # Python floats: at 1 kHz, numpy's per-call cost on 3 and 6 values would dominate.
        f = np.asarray(force_tool, dtype=np.float64).ravel().tolist()
        dt = 0.0 if self._t_prev is None else (t_ns - self._t_prev) * 1e-9
        self._t_prev = t_ns
        if not (_finite(f) and _finite(np.asarray(velocity_tool).ravel().tolist())):
            self._abnormal = True
            self._last_bad = t_ns
            return Detection(math.nan, math.inf, True)
        lateral = math.hypot(f[0], f[1])
        normal = f[2]
        excess = max(
            lateral - self.lateral_limit, normal - self.normal_high, self.normal_low - normal, 0.0
        )
        if excess > 0.0:
            self._score += excess * dt
            if self._since is None:
                self._since = t_ns
            self._last_bad = t_ns
            if t_ns - self._since >= self.hold_ns:
                self._abnormal = True
        else:
            self._since = None
            if self._abnormal and (
                self._last_bad is None or t_ns - self._last_bad >= self.release_ns
            ):
                self._abnormal = False
                self._score = 0.0
        return Detection(-excess, self._score, self._abnormal)


def _finite(values: list[float]) -> bool:
    """Whether every value is finite (np.all(np.isfinite(...)) on a flat list of floats)."""
    return all(map(math.isfinite, values))
