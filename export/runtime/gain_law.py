"""Gain laws of the adaptive controller: modes NORMAL, ADAPTIVE, RECOVERY (DESIGN.md eqs. 7/8).

Every adaptable gain k (impedance stiffness and damping, force and orientation PID gains) follows
    ADAPTIVE:  k(t) = max(k(t0) - alpha_k (t - t0), 0)
    RECOVERY:  k(t) = min(k(t0) + beta_k (t - t0), k_max)
with t0 the time the mode was entered. The rates are proportional to each gain's k_max
(alpha_k = alpha * k_max, beta_k = beta * k_max), so all gains share one scale
sigma = k / k_max in [0, 1], which is what the `stiffness_scale` channel records.
"""

from __future__ import annotations

from dataclasses import dataclass

from export.errors import GainLawError
from pipeline.schema import Mode

# The members as module constants: an Enum attribute read costs ~0.25 us, and update() runs at
# 1 kHz.
_NORMAL, _ADAPTIVE, _RECOVERY = Mode.NORMAL, Mode.ADAPTIVE, Mode.RECOVERY


@dataclass(frozen=True)
class GainLaw:
    """Rates of eqs. (7)/(8) as fractions of k_max per second.

    alpha: 4.0 /s reaches 2 % of k_max 245 ms after entering ADAPTIVE (0 % at 250 ms).
    beta: 0.4 /s brings the gains from 0 back to k_max in 2.5 s (recovery is deliberately slow).
    release_s: ADAPTIVE is left for RECOVERY only once the detector has said normal, and the
    tool has moved slower than `rest_speed` [m/s], for this long without a break. Hysteresis:
    a flag that flickers at the end of an event, or clears while a person still moves the soft
    arm, would otherwise start RECOVERY, raise the gains against the person and re-enter
    ADAPTIVE (chatter).
    release_backoff, release_max_s: each re-entry into ADAPTIVE from RECOVERY (the disturbance
    was still there) multiplies the hold by release_backoff, up to release_max_s; back in
    NORMAL it is release_s again. Fewer probes against an obstacle that stays a while.
    These are departures from the paper's mode switch (RECOVERY as soon as the flag clears).
    """

    alpha: float = 4.0
    beta: float = 0.4
    release_s: float = 0.2
    rest_speed: float = 0.03
    release_backoff: float = 2.0
    release_max_s: float = 1.6

    def __post_init__(self) -> None:
        if not (self.alpha > 0.0 and self.beta > 0.0):
            raise GainLawError(
                f"GainLaw: alpha ({self.alpha}) and beta ({self.beta}) must be > 0 /s"
            )
        if not (0.0 <= self.release_s <= self.release_max_s):
            raise GainLawError(
                f"GainLaw: release_s ({self.release_s}) must be in [0, release_max_s "
                f"({self.release_max_s})] s"
            )
        if not (self.rest_speed > 0.0 and self.release_backoff >= 1.0):
            raise GainLawError(
                f"GainLaw: rest_speed ({self.rest_speed}) must be > 0 m/s and release_backoff "
                f"({self.release_backoff}) >= 1"
            )

    def time_to_fraction(self, fraction: float) -> float:
        """Seconds from k_max to `fraction` of k_max in ADAPTIVE mode."""
        return (1.0 - fraction) / self.alpha


class GainSchedule:
    """The controller's mode machine and the gain scale sigma(t) it implies.

    `update(t, abnormal, tool_speed)` is called every control step: NORMAL -> ADAPTIVE when
    abnormal; ADAPTIVE -> RECOVERY once normal again and at rest for the current release hold
    (`GainLaw`); RECOVERY -> ADAPTIVE when abnormal, -> NORMAL when the gains are back at k_max.
    With `abnormal=None` (no detector) the mode never changes. `entries` counts the ADAPTIVE
    entries so far.
    """

    __slots__ = (
        "_hold",
        "_law",
        "_mode",
        "_normal_since",
        "_sigma",
        "_sigma0",
        "_t0",
        "entries",
    )

    def __init__(self, law: GainLaw | None = None) -> None:
        self._law = law if law is not None else GainLaw()
        self._mode = _NORMAL
        self._t0 = 0.0
        self._sigma0 = 1.0
        self._sigma = 1.0
        self._normal_since: float | None = None
        self._hold = self._law.release_s
        self.entries = 0

    @property
    def law(self) -> GainLaw:
        """The rates in use."""
        return self._law

    @property
    def mode(self) -> Mode:
        """The current mode."""
        return self._mode

    @property
    def sigma(self) -> float:
        """Current gain scale k / k_max in [0, 1]."""
        return self._sigma

    def enter(self, mode: Mode, t: float) -> None:
        """Switch to `mode` at time t [s]; the law restarts from the current gains (k(t0))."""
        self._mode = mode
        self._t0 = t
        self._sigma0 = self._sigma

    def scale_at(self, t: float) -> float:
        """Gain scale at t [s] under the current mode (eq. 7 in ADAPTIVE, eq. 8 in RECOVERY)."""
        if self._mode == _ADAPTIVE:
            return max(self._sigma0 - self._law.alpha * (t - self._t0), 0.0)
        if self._mode == _RECOVERY:
            return min(self._sigma0 + self._law.beta * (t - self._t0), 1.0)
        return self._sigma

    def update(self, t: float, abnormal: bool | None, tool_speed: float = 0.0) -> float:
        """Advance the mode machine to time t [s] given the detector's flag and the tool's speed
        [m/s]; return sigma."""
        mode = self._mode
        law = self._law
        if abnormal is not None:
            if abnormal:
                self._normal_since = None
                if mode != _ADAPTIVE:
                    if mode == _RECOVERY:  # still there: wait longer before the next try
                        self._hold = min(self._hold * law.release_backoff, law.release_max_s)
                    self.enter(_ADAPTIVE, t)
                    self.entries += 1
            elif mode == _ADAPTIVE:
                if tool_speed > law.rest_speed:
                    self._normal_since = None
                elif self._normal_since is None:
                    self._normal_since = t
                if self._normal_since is not None and t - self._normal_since >= self._hold - 1e-9:
                    self.enter(_RECOVERY, t)
                    self._normal_since = None
        self._sigma = self.scale_at(t)
        if self._mode == _RECOVERY and self._sigma >= 1.0:
            self._mode = _NORMAL
            self._sigma = 1.0
            self._hold = law.release_s
        return self._sigma
