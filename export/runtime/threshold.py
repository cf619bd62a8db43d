"""The abnormal score and its threshold: the integration rule and calibration.json.

Integration rule (one step per model tick, dt = 1 / dataset rate [s]; scores in nats)::

    A_0 = 0
    A_k = min(A_cap, max(0, A_{k-1} + (score_reference - score_k) * dt))
    A_k = 0                      if A_{k-1} >= reset_at > A_k   (the flag clears)
    abnormal_k = A_k >= threshold

A grows while the window's log-likelihood is below the reference and climbs back down at the
rate of the surplus when scores are normal again; the cap bounds how long recovery takes after a
long event. A is in nat*s. The robot of the paper thresholds an integral of the same kind.

`reset_at` (calibrate's `--reset-on-clear`: the threshold; inf: off, the paper's rule and that
of a calibration.json without the key) restarts the integral when the flag clears. Why: after a
long event A decays from the cap through the threshold while the scores are still marginal (the
arm settling after a collision, a step edge), and without the reset A hovered at the threshold
and the flag flickered on and off: 9 rising edges outside events on make all's test suite
(seeds 4 000 037-4 000 201, where the flicker was found), 1 with the reset; on a fresh suite
(4 600 037-) the learned score's 1 (+2 before a release) went to 0; in the closed loop (2
members, seeds 9 000 000-9 000 199) ADAPTIVE entries per event 1.86 -> 1.70 and back in NORMAL
in time 45 -> 47 of 53; detection and latencies unchanged everywhere. A new alarm after the
clear needs a whole threshold of shortfall again, as the first one did.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.errors import CalibrationError
from export.runtime.bundle import atomic_write_json, read_json
from export.runtime.contact_loss import ContactLossRule
from export.runtime.reflex import ReflexRule

CALIBRATION_FORMAT_VERSION = 1
RULE_TEXT = (
    "A_k = min(A_cap, max(0, A_{k-1} + (score_reference - score_k) * dt)); "
    "A_k = 0 when A_{k-1} >= reset_at > A_k; "
    "abnormal when A_k >= threshold; A_0 = 0; dt = 1 / rate_hz"
)
FAILSAFE_TEXT = (
    "non-finite input, a non-finite score, an ONNX Runtime error, or no sample for "
    "more than stale_periods dataset periods (then until L fresh periods refill the "
    "window) count as abnormal"
)


@dataclass(frozen=True)
class IntegrationRule:
    """Parameters of the abnormal-score integral: reference [nat], dt [s], cap [nat*s]."""

    score_reference: float
    dt_s: float
    cap: float
    reset_at: float = math.inf  # nat*s: A falling below it from at or above it restarts at 0

    def to_json(self) -> dict[str, Any]:
        """JSON form with the formula spelled out."""
        return {
            "formula": RULE_TEXT,
            "score_reference": self.score_reference,
            "dt_s": self.dt_s,
            "cap": self.cap,
            "reset_at": self.reset_at if math.isfinite(self.reset_at) else None,
            "units": "nat*s",
            "failsafe": FAILSAFE_TEXT,
        }


class AbnormalIntegrator:
    """Streaming form of the integration rule: `step(score) -> A`."""

    def __init__(self, rule: IntegrationRule) -> None:
        self.rule = rule
        self.value = 0.0

    def reset(self) -> None:
        """A back to 0 (start of an episode)."""
        self.value = 0.0

    def step(self, score: float) -> float:
        """Advance A by one tick with a finite score [nat]; return the new A [nat*s]."""
        r = self.rule
        a = min(r.cap, max(0.0, self.value + (r.score_reference - score) * r.dt_s))
        if self.value >= r.reset_at > a:
            a = 0.0
        self.value = a
        return a


def integrate(scores: NDArray[np.float64], rule: IntegrationRule) -> NDArray[np.float64]:
    """A (K,) for a tick-rate score stream (K,); non-finite scores leave A unchanged."""
    out = np.empty(scores.shape[0], dtype=np.float64)
    a, ref, dt, cap, reset = 0.0, rule.score_reference, rule.dt_s, rule.cap, rule.reset_at
    for k, s in enumerate(scores.tolist()):
        if math.isfinite(s):
            new = min(cap, max(0.0, a + (ref - s) * dt))
            a = 0.0 if a >= reset > new else new
        out[k] = a
    return out


@dataclass(frozen=True)
class Calibration:
    """calibration.json: the rule, the threshold, controller laws (alpha, beta, k_max), figures.

    reflex: an optional force-rate reflex OR'ed with the learned flag (`export.runtime.reflex`).
    contact_loss: an optional contact-loss rule OR'ed with it too (`export.runtime.contact_loss`); a
    calibration.json without the key has none.
    """

    rule: IntegrationRule
    threshold: float
    stale_periods: int = 5
    alpha: float | None = None
    beta: float | None = None
    k_max: float | None = None
    method: dict[str, Any] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)
    reflex: ReflexRule | None = None
    contact_loss: ContactLossRule | None = None

    @staticmethod
    def uncalibrated(rate_hz: float, stale_periods: int = 5) -> Calibration:
        """A calibration that never flags on scores (A stays 0); used while calibrating."""
        return Calibration(
            IntegrationRule(-math.inf, 1.0 / rate_hz, math.inf), math.inf, stale_periods
        )

    def to_json(self) -> dict[str, Any]:
        """The calibration.json object."""
        return {
            "format_version": CALIBRATION_FORMAT_VERSION,
            "score_reference": self.rule.score_reference,
            "threshold": self.threshold,
            "integration_rule": self.rule.to_json(),
            "stale_periods": self.stale_periods,
            "alpha": self.alpha,
            "beta": self.beta,
            "k_max": self.k_max,
            "method": self.method,
            "figures": self.figures,
            "reflex": None if self.reflex is None else self.reflex.to_json(),
            "contact_loss": None if self.contact_loss is None else self.contact_loss.to_json(),
        }

    @staticmethod
    def from_json(data: Mapping[str, Any], source: str) -> Calibration:
        """Parse calibration.json; CalibrationError naming `source` and the bad field."""
        try:
            version = int(data["format_version"])
            if version > CALIBRATION_FORMAT_VERSION:
                raise CalibrationError(f"{source}: format_version {version} is not supported")
            rule = data["integration_rule"]
            cal = Calibration(
                rule=IntegrationRule(
                    float(data["score_reference"]),
                    float(rule["dt_s"]),
                    float(rule["cap"]),
                    math.inf if rule.get("reset_at") is None else float(rule["reset_at"]),
                ),
                threshold=float(data["threshold"]),
                stale_periods=int(data.get("stale_periods", 5)),
                alpha=_opt_float(data.get("alpha")),
                beta=_opt_float(data.get("beta")),
                k_max=_opt_float(data.get("k_max")),
                method=dict(data.get("method", {})),
                figures=dict(data.get("figures", {})),
                reflex=None
                if data.get("reflex") is None
                else ReflexRule.from_json(data["reflex"], source),
                contact_loss=None
                if data.get("contact_loss") is None
                else ContactLossRule.from_json(data["contact_loss"], source),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(
                f"{source}: malformed calibration (bad or missing {exc})"
            ) from exc
        if not (math.isfinite(cal.threshold) and cal.threshold > 0):
            raise CalibrationError(
                f"{source}: threshold must be a positive number, got {cal.threshold}"
            )
        if not (cal.rule.dt_s > 0 and cal.rule.cap >= cal.threshold):
            raise CalibrationError(
                f"{source}: integration_rule needs dt_s > 0 and cap >= threshold"
            )
        if not cal.rule.reset_at > 0:
            raise CalibrationError(
                f"{source}: integration_rule reset_at must be > 0 (or null), got "
                f"{cal.rule.reset_at}"
            )
        return cal

    def save(self, path: Path) -> None:
        """Write calibration.json atomically."""
        atomic_write_json(path, self.to_json())

    @staticmethod
    def load(path: Path) -> Calibration:
        """Read calibration.json."""
        return Calibration.from_json(read_json(path, "calibration"), str(path))


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


__all__ = ["AbnormalIntegrator", "Calibration", "IntegrationRule", "integrate"]
