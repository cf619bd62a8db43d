"""A model-free contact-loss rule the runtime ORs with the learned flag (torch-free).

At the controller rate each sample is *unloaded* when F_z < unload_fraction * command_z (the
commanded target force, `command`, when the bundle is fed one) or else F_z < unload_n [N];
*loaded* when it is not unloaded and F_z >= unload_n (the tool really carries load; a sample
that is neither, a small command with a small force, counts for neither run).

The rule is armed once the tool has been loaded continuously for `arm_s`: neither the start of
an episode (approach and touch-down) nor the time after the rule fired counts. While armed, the
statistic is the length [s] of the current unloaded run; the rule fires when it reaches
`threshold` [s], stays on for `hold_s`, then clears and disarms until the tool has been loaded
for arm_s again. Why hold-and-disarm rather than "on while unloaded": in the closed loop the
controller goes compliant on the alarm and may lift off, and a flag that stayed on while the
tool is unloaded would keep it compliant for ever.

Why: when the surface drops away the force controller descends at most about 0.15 m/s, so the
unloaded time grows with the drop depth, while a normal step down (1-2 cm) is found again within
about 130 ms. The threshold is calibrated like the force-rate reflex (`export.reflex`): the
split-conformal quantile of the normal calibration episodes' per-episode maxima of the
statistic at the bundle's per-episode false-alarm target, times 1 + margin (`export.calibrate`).

`ContactLoss` is the streaming form (one `update` per sample) and `contact_loss_stream` the
batch form; they agree sample for sample on a uniform feed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.errors import CalibrationError

FORCE_Z = "force.z"
COMMAND_Z = "target_force.z"
FloatArray = NDArray[np.float64]
# Calibration never sets the threshold below this [s]: a normal set that never unloads while
# armed (q = 0) must not give a rule that fires on the first unloaded sample.
MIN_THRESHOLD_S = 0.02


@dataclass(frozen=True)
class ContactLossRule:
    """threshold [s] of unloaded time while armed; unload_fraction of command_z; unload_n [N]
    (fallback without a command, and the least force that counts as loaded); arm_s, hold_s [s];
    feed_rate_hz: the controller rate; force, command: the channels it reads (command None: a
    velocity-only bundle, the absolute unload_n)."""

    threshold: float = math.inf
    unload_fraction: float = 0.3
    unload_n: float = 1.5
    arm_s: float = 0.3
    hold_s: float = 0.25
    feed_rate_hz: float = 1000.0
    force: str = FORCE_Z
    command: str | None = None

    @property
    def arm(self) -> int:
        """Loaded samples needed to arm."""
        return max(1, round(self.arm_s * self.feed_rate_hz))

    @property
    def hold(self) -> int:
        """Samples the flag stays on after firing (the firing sample included)."""
        return max(1, round(self.hold_s * self.feed_rate_hz))

    def with_threshold(self, threshold: float) -> ContactLossRule:
        """The same rule with another threshold [s]."""
        return replace(self, threshold=threshold)

    def to_json(self) -> dict[str, Any]:
        """JSON form (calibration.json `contact_loss`)."""
        return {
            "kind": "contact_loss",
            "threshold": self.threshold,
            "unload_fraction": self.unload_fraction,
            "unload_n": self.unload_n,
            "arm_s": self.arm_s,
            "hold_s": self.hold_s,
            "feed_rate_hz": self.feed_rate_hz,
            "force": self.force,
            "command": self.command,
            "units": "s",
            "rule": "after arm_s loaded, on for hold_s once F_z < unload_fraction * command "
            "(else < unload_n) for threshold s; then disarmed until loaded arm_s again",
        }

    @staticmethod
    def from_json(data: Any, source: str) -> ContactLossRule:
        """Parse calibration.json's `contact_loss`; CalibrationError naming source and field."""
        if not isinstance(data, dict) or data.get("kind") != "contact_loss":
            raise CalibrationError(
                f"{source}: contact_loss must be an object with kind 'contact_loss'"
            )
        try:
            command = data["command"]
            if command is not None and not isinstance(command, str):
                raise TypeError("'command'")
            force = data["force"]
            if not isinstance(force, str):
                raise TypeError("'force'")
            rule = ContactLossRule(
                threshold=float(data["threshold"]),
                unload_fraction=float(data["unload_fraction"]),
                unload_n=float(data["unload_n"]),
                arm_s=float(data["arm_s"]),
                hold_s=float(data["hold_s"]),
                feed_rate_hz=float(data["feed_rate_hz"]),
                force=force,
                command=command,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: contact_loss: bad or missing {exc}") from exc
        for name in ("threshold", "unload_fraction", "unload_n", "arm_s", "hold_s", "feed_rate_hz"):
            value = getattr(rule, name)
            if not (math.isfinite(value) and value > 0):
                raise CalibrationError(
                    f"{source}: contact_loss: {name} must be positive and finite, got {value}"
                )
        return rule


def unloaded_loaded(
    force_z: FloatArray, command_z: FloatArray | None, rule: ContactLossRule
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(unloaded (N,), loaded (N,)) masks of samples force_z (N,) [N], command_z (N,) [N]
    (ignored, the absolute unload_n used, when None or the rule reads no command)."""
    fz = np.asarray(force_z, dtype=np.float64)
    if command_z is None or rule.command is None:
        unloaded = fz < rule.unload_n
    else:
        unloaded = fz < rule.unload_fraction * np.asarray(command_z, dtype=np.float64)
    return unloaded, ~unloaded & (fz >= rule.unload_n)


def _run_lengths(mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Length (N,) of the run of True ending at each sample (0 where mask is False)."""
    idx = np.arange(mask.shape[0], dtype=np.int64)
    last_false = np.maximum.accumulate(np.where(mask, -1, idx))
    return idx - last_false


def contact_loss_stream(
    force_z: FloatArray, command_z: FloatArray | None, rule: ContactLossRule
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Batch form: (statistic (N,) [s], flag (N,)) for samples force_z, command_z (N,) [N].

    With threshold inf the rule never fires and the statistic is the one to calibrate on.
    """
    unloaded, loaded = unloaded_loaded(force_z, command_z, rule)
    n = unloaded.shape[0]
    run_u, run_l = _run_lengths(unloaded), _run_lengths(loaded)
    idx = np.arange(n, dtype=np.int64)
    stat = np.zeros(n, dtype=np.float64)
    flag = np.zeros(n, dtype=bool)
    start = 0  # disarmed, nothing loaded counted before `start`
    while start < n:
        since = np.minimum(run_l[start:], idx[start:] - start + 1)
        armed = np.flatnonzero(since >= rule.arm)
        if armed.size == 0:
            break
        a = start + int(armed[0]) + 1  # first sample judged armed
        stat[a:] = run_u[a:] / rule.feed_rate_hz
        fired = np.flatnonzero(stat[a:] >= rule.threshold)
        if fired.size == 0:
            break
        f = a + int(fired[0])
        stat[f + 1 :] = 0.0
        flag[f : f + rule.hold] = True
        start = f + rule.hold
    return stat, flag


class ContactLoss:
    """Streaming rule: `update(force_z [N], command_z [N] | None) -> bool`, once per sample."""

    def __init__(self, rule: ContactLossRule) -> None:
        self.rule = rule
        self.reset()

    def reset(self) -> None:
        """Disarm and forget the runs (start of an episode, or after stale data)."""
        self._armed = False
        self._loaded = 0
        self._unloaded = 0
        self._hold = 0
        self.statistic = 0.0  # [s] the current unloaded run while armed

    def update(self, force_z: float, command_z: float | None = None) -> bool:
        """True on the sample the unloaded run reaches threshold and for hold_s after it."""
        rule = self.rule
        if self._hold > 0:
            self._hold -= 1
            self.statistic = 0.0
            return True
        if command_z is None or rule.command is None:
            unloaded = force_z < rule.unload_n
        else:
            unloaded = force_z < rule.unload_fraction * command_z
        if unloaded:
            self._loaded = 0
            self._unloaded = self._unloaded + 1 if self._armed else 0
        else:
            self._unloaded = 0
            self._loaded = self._loaded + 1 if force_z >= rule.unload_n else 0
            if self._loaded >= rule.arm:
                self._armed = True
        self.statistic = self._unloaded / rule.feed_rate_hz
        if self.statistic >= rule.threshold:
            self._armed = False
            self._loaded = 0
            self._unloaded = 0
            self._hold = rule.hold - 1
            return True
        return False
