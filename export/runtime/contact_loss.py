"""A model-free contact-loss rule the runtime ORs with the learned flag (torch-free).

At the controller rate each sample is *unloaded* when F_z < unload_fraction * command_z (the
commanded target force, `command`, when the bundle is fed one) or else F_z < unload_n [N];
*loaded* when it is not unloaded and F_z >= unload_n (the tool really carries load; a sample
that is neither, a small command with a small force, counts for neither run).

The rule is armed once the tool has been loaded continuously for `arm_s`: neither the start of
an episode (approach and touch-down) nor the time after the rule fired counts. While armed it
reads two statistics of an unloaded sample and fires when either reaches its threshold:
- the length [s] of the current unloaded run (`threshold`): slow, but it catches any loss;
- the *drop*: the force lost over the last `drop_window_s`, max(F_z over the window) - F_z, as a
  fraction of max(command_z, drop_floor_n) (`drop_threshold`; inf: off). When the table falls
  away the sponge unloads at once (about 30 % of the command per 10 ms in the simulated cell),
  while sliding over a normal step edge unloads it gradually (measured on the calibration
  normals: at most about 0.35 of the command per 20 ms). The drop fires 20-40 ms after the loss
  starts; the run length, which must wait out the 1-2 cm step downs, about 175 ms.
*Explained* unloaded samples (the gate, `gate` names a channel, e.g. `height_over_path`, the
tool's height above its reference path [m]): an unloaded sample while the tool rides at least
`gate_m` above its usual height counts for neither statistic and ends the unloaded run; after
arm_s of such samples in a row the tool is taken to be airborne and the rule disarms (armed
again once loaded for arm_s, as at the start). Why: a tool lifted off (carried up by an
obstacle while the soft arm yields) comes back down through the gate before it loads, 10-20 ms
of unloaded, unexplained samples, and an armed rule took that touch-down for a contact loss
(closed loop, blocking seed 501 with bundle 3: an ADAPTIVE re-entry 1.2 s after the tray
left). Why not on the first explained sample: a table that falls away under a tool riding on
a raised step's top is explained for its first ~100 ms, until the tool has followed it below
the gate (contact-loss seeds 613 and 633 were missed when any explained sample disarmed). The
usual height `gate_offset` is calibrated: the median of the gate channel over the loaded samples
of the normal calibration episodes (the sponge pressed in: about -4.5 mm in the simulated cell).
Coming off a step or an obstacle the tool was riding on unloads it exactly like a falling table
does, but only then is it above its path; a table that falls away leaves it at or below it.
Why a calibrated constant and not a running average of the episode's own heights: a running
average (an EMA over loaded samples, tried first) takes a plateau the tool dwells on, or starts
on, for the usual height, and then coming off it is not explained (a closed-loop step episode,
seed 7 100 001, alarmed so).
*The floor* (`gate_floor_s`, None: off): the usual height follows a surface that has gone
*down*, never up. The floor is the lowest gate value over the loaded samples of the last
gate_floor_s; while it is below its calibrated level `gate_floor` (the median floor over the
normal episodes' loaded samples) the usual height is lowered by the difference. Why: after the
table has dropped (or on a table set lower than the path was planned for) the tool wipes 2-3 cm
below its path, every unloading when it comes off a step there was unexplained, and the rule
fired on each step down (contact_loss seeds 4 700 146 and 4 700 179, where it was found: 11
alarms after the drop had ended, all of that suite's outside-event alarms, 2 with the floor; on
60 unseen contact_loss episodes, seeds 8 100 000-8 100 059: 16 -> 1, detection 59 -> 60 of 60,
latencies unchanged). Down only, because coming off a plateau is told from a fall by being
above the usual height: a floor that rose onto a plateau would lose that.
*The explained drop* (`explained_drop_threshold`, inf: off): an explained unloaded sample
still fires the armed rule when it has lost that much of the command within the drop window.
Why: a table that falls away under a tool riding on a step's top is explained until the tool
has sunk below the gate, so those contact losses were caught only after 94-189 ms (10 of the 16
step-surface contact_loss episodes of seeds 8 100 000-8 100 059, 3 of 3 on 4 700 037-); their
explained samples lose 0.51-0.76 of the command within 20 ms, while coming off a step on the 22
normal step episodes of the calibration suite loses at most 0.33. Calibrated like the drop
threshold, on the normals' explained samples, and never below MIN_EXPLAINED_DROP. Opt-in
(`calibrate --contact-loss-explained-drop`, not in make all): on 60 unseen contact_loss
episodes (seeds 8 200 000-8 200 059) it took contact losses within 70 ms from 51 to 59, and
added 3 outside-event alarms in one step episode, where coming off the step at the sine's low
command (5 N, the drop's floor) lost 0.44 in 20 ms, above the calibrated 0.41: the margin
between the two is thin.
On firing the flag stays on for `hold_s`, then clears and the rule disarms until the tool has
been loaded for arm_s again. Why hold-and-disarm rather than "on while unloaded": in the closed
loop the controller goes compliant on the alarm and may lift off, and a flag that stayed on
while the tool is unloaded would keep it compliant for ever.

Why the run length at all: when the surface drops away the force controller descends at most
about 0.15 m/s, so the unloaded time grows with the drop depth, while a normal step down
(1-2 cm) is found again within about 130 ms. Both thresholds are calibrated like the force-rate
reflex (`export.runtime.reflex`): the split-conformal quantile of the normal calibration episodes'
per-episode maxima of the statistic at the bundle's per-episode false-alarm target, times
1 + margin (`export.calibration.calibrate`).

`ContactLoss` is the streaming form (one `update` per sample) and `contact_loss_stream` the
batch form; they agree sample for sample on a uniform feed.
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

FORCE_Z = "force.z"
COMMAND_Z = "target_force.z"
HEIGHT_OVER_PATH = "height_over_path"
# Channels a rule may gate on (evaluate keeps those an episode has for calibration).
GATE_CHANNELS: tuple[str, ...] = (HEIGHT_OVER_PATH,)
FloatArray = NDArray[np.float64]
# Calibration never sets the threshold below this [s]: a normal set that never unloads while
# armed (q = 0) must not give a rule that fires on the first unloaded sample.
MIN_THRESHOLD_S = 0.02
# Nor the drop threshold below this fraction of the command, for the same reason.
MIN_DROP = 0.1
# Nor the explained drop's below this: without step episodes among the normals (q = 0) an
# explained drop of 0.1 would fire on every step down the gate is there to explain.
MIN_EXPLAINED_DROP = 0.4


@dataclass(frozen=True)
class ContactLossRule:
    """threshold [s] of unloaded time while armed; unload_fraction of command_z; unload_n [N]
    (fallback without a command, and the least force that counts as loaded); arm_s, hold_s [s];
    feed_rate_hz: the controller rate; force, command: the channels it reads (command None: a
    velocity-only bundle, the absolute unload_n); drop_threshold: the drop [fraction of
    max(command_z, drop_floor_n)] over drop_window_s [s] that fires on an unloaded sample
    (inf: the drop trigger is off); gate: the channel whose excess over gate_offset of at least
    gate_m [its unit, m for height_over_path] explains an unloaded sample (None: no gate);
    gate_floor_s [s], gate_floor [the gate's unit]: the floor's window (None: off) and its usual
    level; explained_drop_threshold: the drop that fires on an explained sample (inf: off)."""

    threshold: float = math.inf
    unload_fraction: float = 0.3
    unload_n: float = 1.5
    arm_s: float = 0.3
    hold_s: float = 0.25
    feed_rate_hz: float = 1000.0
    force: str = FORCE_Z
    command: str | None = None
    drop_threshold: float = math.inf
    drop_window_s: float = 0.02
    drop_floor_n: float = 5.0
    gate: str | None = None
    gate_m: float = 0.005
    gate_offset: float = 0.0
    gate_floor_s: float | None = None
    gate_floor: float = 0.0
    explained_drop_threshold: float = math.inf

    @property
    def arm(self) -> int:
        """Loaded samples needed to arm."""
        return max(1, round(self.arm_s * self.feed_rate_hz))

    @property
    def hold(self) -> int:
        """Samples the flag stays on after firing (the firing sample included)."""
        return max(1, round(self.hold_s * self.feed_rate_hz))

    @property
    def drop_window(self) -> int:
        """Samples back the drop is measured over."""
        return max(1, round(self.drop_window_s * self.feed_rate_hz))

    @property
    def floor_window(self) -> int | None:
        """Samples (the current one included) the gate's floor is the minimum over (None: off)."""
        if self.gate_floor_s is None:
            return None
        return max(1, round(self.gate_floor_s * self.feed_rate_hz))

    def with_threshold(
        self, threshold: float, drop_threshold: float | None = None
    ) -> ContactLossRule:
        """The same rule with another threshold [s] (and drop threshold, when given)."""
        if drop_threshold is None:
            return replace(self, threshold=threshold)
        return replace(self, threshold=threshold, drop_threshold=drop_threshold)

    def never_firing(self) -> ContactLossRule:
        """Every threshold inf: the rule whose statistics calibration takes maxima of."""
        return replace(
            self, threshold=math.inf, drop_threshold=math.inf, explained_drop_threshold=math.inf
        )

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
            "drop_threshold": self.drop_threshold if math.isfinite(self.drop_threshold) else None,
            "drop_window_s": self.drop_window_s,
            "drop_floor_n": self.drop_floor_n,
            "gate": self.gate,
            "gate_m": self.gate_m,
            "gate_offset": self.gate_offset,
            "gate_floor_s": self.gate_floor_s,
            "gate_floor": self.gate_floor,
            "explained_drop_threshold": self.explained_drop_threshold
            if math.isfinite(self.explained_drop_threshold)
            else None,
            "units": "s",
            "rule": "after arm_s loaded, on for hold_s once F_z < unload_fraction * command "
            "(else < unload_n) for threshold s, or once such a sample has lost drop_threshold "
            "* max(command, drop_floor_n) within drop_window_s; unloaded samples while the gate "
            "channel exceeds gate_offset by gate_m count for neither (gate_offset lowered by "
            "as much as the least loaded gate value of the last gate_floor_s is below "
            "gate_floor), unless such a sample lost explained_drop_threshold * max(command, "
            "drop_floor_n) within drop_window_s; then disarmed until loaded arm_s again",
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
            gate = data.get("gate")
            if gate is not None and not isinstance(gate, str):
                raise TypeError("'gate'")
            rule = ContactLossRule(
                threshold=float(data["threshold"]),
                unload_fraction=float(data["unload_fraction"]),
                unload_n=float(data["unload_n"]),
                arm_s=float(data["arm_s"]),
                hold_s=float(data["hold_s"]),
                feed_rate_hz=float(data["feed_rate_hz"]),
                force=force,
                command=command,
                # Calibrations written before the drop trigger existed have none of its keys.
                drop_threshold=math.inf
                if data.get("drop_threshold") is None
                else float(data["drop_threshold"]),
                drop_window_s=float(data.get("drop_window_s", 0.02)),
                drop_floor_n=float(data.get("drop_floor_n", 5.0)),
                # ... nor before the gate did.
                gate=gate,
                gate_m=float(data.get("gate_m", 0.005)),
                gate_offset=float(data.get("gate_offset", 0.0)),
                # ... nor before the floor did (null: off).
                gate_floor_s=None
                if data.get("gate_floor_s") is None
                else float(data["gate_floor_s"]),
                gate_floor=float(data.get("gate_floor", 0.0)),
                # ... nor before the explained drop did (null: off).
                explained_drop_threshold=math.inf
                if data.get("explained_drop_threshold") is None
                else float(data["explained_drop_threshold"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: contact_loss: bad or missing {exc}") from exc
        names = ("threshold", "unload_fraction", "unload_n", "arm_s", "hold_s", "feed_rate_hz")
        for name in ("gate_offset", "gate_floor"):
            if not math.isfinite(getattr(rule, name)):
                raise CalibrationError(
                    f"{source}: contact_loss: {name} must be finite, got {getattr(rule, name)}"
                )
        if rule.gate_floor_s is not None and not (
            math.isfinite(rule.gate_floor_s) and rule.gate_floor_s > 0
        ):
            raise CalibrationError(
                f"{source}: contact_loss: gate_floor_s must be positive and finite or null, "
                f"got {rule.gate_floor_s}"
            )
        for name in (*names, "drop_window_s", "drop_floor_n", "gate_m"):
            value = getattr(rule, name)
            if not (math.isfinite(value) and value > 0):
                raise CalibrationError(
                    f"{source}: contact_loss: {name} must be positive and finite, got {value}"
                )
        for name in ("drop_threshold", "explained_drop_threshold"):
            if not getattr(rule, name) > 0:
                raise CalibrationError(
                    f"{source}: contact_loss: {name} must be positive, got {getattr(rule, name)}"
                )
        return rule


def drop_fraction(
    force_z: FloatArray, command_z: FloatArray | None, rule: ContactLossRule
) -> FloatArray:
    """(N,) force lost over the last drop_window samples, max(F_z[i-W..i]) - F_z[i] >= 0, as a
    fraction of max(command_z[i], drop_floor_n) (of drop_floor_n without a command)."""
    fz = np.asarray(force_z, dtype=np.float64)
    w = rule.drop_window
    padded = np.concatenate([np.full(w, -np.inf), fz])
    peak = np.lib.stride_tricks.sliding_window_view(padded, w + 1).max(axis=1)
    if command_z is None or rule.command is None:
        scale: FloatArray | float = rule.drop_floor_n
    else:
        scale = np.maximum(np.asarray(command_z, dtype=np.float64), rule.drop_floor_n)
    return np.asarray((peak - fz) / scale, dtype=np.float64)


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


def trailing_min(x: FloatArray, window: int) -> FloatArray:
    """(N,) min(x[max(0, i - window + 1) .. i]) of x (N,), in O(N) (van Herk / Gil-Werman:
    prefix and suffix minima of blocks of `window` samples)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    out = np.minimum.accumulate(x)
    if n <= window:
        return out
    blocks = np.concatenate([x, np.full(-n % window, np.inf)]).reshape(-1, window)
    prefix = np.minimum.accumulate(blocks, axis=1).reshape(-1)[:n]
    suffix = np.minimum.accumulate(blocks[:, ::-1], axis=1)[:, ::-1].reshape(-1)[:n]
    # The window [i - window + 1, i] spans the end of one block and the start of the next.
    out[window:] = np.minimum(suffix[1 : n - window + 1], prefix[window:])
    return out


def gate_floor_series(
    gate: FloatArray, loaded: NDArray[np.bool_], rule: ContactLossRule
) -> FloatArray:
    """(N,) the floor: the least gate value (N,) over the loaded (N,) samples among the last
    floor_window samples (inf where there is none); all inf when the floor is off."""
    g = np.asarray(gate, dtype=np.float64)
    w = rule.floor_window
    if w is None:
        return np.full(g.shape[0], np.inf)
    return trailing_min(np.where(loaded, g, np.inf), w)


def explained(
    gate: FloatArray | None, rule: ContactLossRule, loaded: NDArray[np.bool_]
) -> NDArray[np.bool_] | None:
    """(N,) samples whose gate channel gate (N,) is at least gate_m above the usual height:
    gate_offset, lowered by the floor's shortfall below gate_floor when the rule has a floor
    (which reads the loaded (N,) samples); None without a gate channel or rule gate."""
    if gate is None or rule.gate is None:
        return None
    g = np.asarray(gate, dtype=np.float64)
    usual: FloatArray | float = rule.gate_offset
    if rule.floor_window is not None:
        floor = gate_floor_series(g, loaded, rule)
        usual = rule.gate_offset + np.minimum(0.0, floor - rule.gate_floor)
    return np.asarray(g - usual >= rule.gate_m)


def gate_offset(gates: Sequence[FloatArray], loaded: Sequence[NDArray[np.bool_]]) -> float:
    """The usual height: the median of the gate channels gates (N_i,) over their loaded samples
    loaded (N_i,) of the normal episodes; CalibrationError when no sample is loaded."""
    values = [np.asarray(g, dtype=np.float64)[m] for g, m in zip(gates, loaded, strict=True)]
    pooled = np.concatenate(values) if values else np.zeros(0)
    if pooled.size == 0:
        raise CalibrationError("the contact-loss gate needs loaded samples in the normal episodes")
    return float(np.median(pooled))


def gate_floor_level(
    gates: Sequence[FloatArray],
    loaded: Sequence[NDArray[np.bool_]],
    counted: Sequence[NDArray[np.bool_]],
    rule: ContactLossRule,
) -> float:
    """The floor's usual level `gate_floor`: the median of the floor (`gate_floor_series`, from
    the gate channels gates (N_i,) and loaded (N_i,)) over the loaded samples of counted
    (N_i,) of the normal episodes; CalibrationError when there are none."""
    values = [
        gate_floor_series(g, m, rule)[m & c] for g, m, c in zip(gates, loaded, counted, strict=True)
    ]
    pooled = np.concatenate(values) if values else np.zeros(0)
    if pooled.size == 0:
        raise CalibrationError("the contact-loss gate needs loaded samples in the normal episodes")
    return float(np.median(pooled))


def contact_loss_stream(
    force_z: FloatArray,
    command_z: FloatArray | None,
    rule: ContactLossRule,
    gate: FloatArray | None = None,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Batch form: (statistic (N,) [s], flag (N,)) for samples force_z, command_z (N,) [N]
    and the gate channel gate (N,) (None: ungated); the statistic is the unloaded run length
    while armed.

    With both thresholds inf (`never_firing`) the rule never fires and the statistic is the one
    to calibrate on (`contact_loss_statistics` gives the drop's too).
    """
    stat, flag, _, _ = _stream(force_z, command_z, rule, gate)
    return stat, flag


def contact_loss_statistics(
    force_z: FloatArray,
    command_z: FloatArray | None,
    rule: ContactLossRule,
    gate: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """(unloaded run [s] (N,), drop (N,)) of the never-firing rule, 0 until it first arms and
    the drop 0 on loaded (and explained) samples: what calibration takes per-episode maxima
    of."""
    stat, drop, _ = never_firing_statistics(force_z, command_z, rule, gate)
    return stat, drop


def explained_drops(
    force_z: FloatArray,
    command_z: FloatArray | None,
    rule: ContactLossRule,
    gate: FloatArray | None = None,
) -> FloatArray:
    """(N,) the drop of the never-firing rule on its explained unloaded samples while armed (0
    elsewhere): what calibration takes per-episode maxima of for explained_drop_threshold."""
    return never_firing_statistics(force_z, command_z, rule, gate)[2]


def never_firing_statistics(
    force_z: FloatArray,
    command_z: FloatArray | None,
    rule: ContactLossRule,
    gate: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(unloaded run [s] (N,), drop (N,), explained drop (N,)) of the never-firing rule in one
    pass: `contact_loss_statistics` and `explained_drops` together."""
    stat, _, drop, xdrop = _stream(force_z, command_z, rule.never_firing(), gate)
    return stat, drop, xdrop


def _stream(
    force_z: FloatArray,
    command_z: FloatArray | None,
    rule: ContactLossRule,
    gate: FloatArray | None,
) -> tuple[FloatArray, NDArray[np.bool_], FloatArray, FloatArray]:
    """(run statistic (N,) [s], flag (N,), drop statistic (N,), explained drop (N,)) of the
    batch rule."""
    unloaded, loaded = unloaded_loaded(force_z, command_z, rule)
    ex = explained(gate, rule, loaded)
    if ex is not None:  # an explained unloaded sample is neither unloaded nor loaded
        ex = ex & unloaded
        unloaded = unloaded & ~ex
    n = unloaded.shape[0]
    run_u, run_l = _run_lengths(unloaded), _run_lengths(loaded)
    run_x = None if ex is None else _run_lengths(ex)
    fraction = drop_fraction(force_z, command_z, rule)
    drop_all = np.where(unloaded, fraction, 0.0)
    xdrop_all = np.zeros(n) if ex is None else np.where(ex, fraction, 0.0)
    idx = np.arange(n, dtype=np.int64)
    stat = np.zeros(n, dtype=np.float64)
    drop = np.zeros(n, dtype=np.float64)
    xdrop = np.zeros(n, dtype=np.float64)
    flag = np.zeros(n, dtype=bool)
    start = 0  # disarmed, nothing loaded counted before `start`
    while start < n:
        since = np.minimum(run_l[start:], idx[start:] - start + 1)
        armed = np.flatnonzero(since >= rule.arm)
        if armed.size == 0:
            break
        a = start + int(armed[0]) + 1  # first sample judged armed
        stat[a:] = run_u[a:] / rule.feed_rate_hz
        drop[a:] = drop_all[a:]
        xdrop[a:] = xdrop_all[a:]
        fired = np.flatnonzero(
            (stat[a:] >= rule.threshold)
            | (drop[a:] >= rule.drop_threshold)
            | (xdrop[a:] >= rule.explained_drop_threshold)
        )
        lifted = (
            np.flatnonzero(run_x[a:] >= rule.arm)
            if run_x is not None
            else np.zeros(0, dtype=np.int64)
        )
        if lifted.size and (fired.size == 0 or lifted[0] < fired[0]):
            e = a + int(lifted[0])  # airborne for arm_s: disarmed until loaded for arm_s again
            stat[e:] = 0.0
            drop[e:] = 0.0
            xdrop[e:] = 0.0
            start = e + 1
            continue
        if fired.size == 0:
            break
        f = a + int(fired[0])
        stat[f + 1 :] = 0.0
        drop[f + 1 :] = 0.0
        xdrop[f + 1 :] = 0.0
        flag[f : f + rule.hold] = True
        start = f + rule.hold
    return stat, flag, drop, xdrop


class ContactLoss:
    """Streaming rule: `update(force_z [N], command_z [N] | None, gate | None) -> bool`, once
    per sample."""

    def __init__(self, rule: ContactLossRule) -> None:
        self.rule = rule
        # Without a drop trigger (the default) no window of past forces is kept per sample.
        self._drop_on = math.isfinite(rule.drop_threshold) or math.isfinite(
            rule.explained_drop_threshold
        )
        self._floor_window = rule.floor_window  # per sample, so not recomputed there
        self.reset()

    def reset(self) -> None:
        """Disarm and forget the runs (start of an episode, or after stale data)."""
        self._armed = False
        self._loaded = 0
        self._unloaded = 0
        self._lifted = 0  # explained samples in a row
        self._hold = 0
        self._recent: deque[float] = deque(maxlen=self.rule.drop_window + 1)
        # The floor: (sample index, gate) of loaded samples, gate increasing, the last
        # floor_window samples only (a monotonic queue: the minimum is its head).
        self._tick = 0
        self._floor: deque[tuple[int, float]] = deque()
        self.statistic = 0.0  # [s] the current unloaded run while armed
        self.drop = 0.0  # the drop of the current sample while armed and unloaded (0: off)
        self.explained_drop = 0.0  # ... while armed and explained

    def update(
        self, force_z: float, command_z: float | None = None, gate: float | None = None
    ) -> bool:
        """True on the sample the unloaded run or the drop reaches its threshold and for hold_s
        after it; gate: the sample's gate channel (None: ungated)."""
        rule = self.rule
        if self._drop_on:
            self._recent.append(force_z)
        if command_z is None or rule.command is None:
            unloaded = force_z < rule.unload_n
            scale = rule.drop_floor_n
        else:
            unloaded = force_z < rule.unload_fraction * command_z
            scale = max(command_z, rule.drop_floor_n)
        usual = rule.gate_offset
        window = self._floor_window
        if window is not None and gate is not None:
            floor = self._floor
            while floor and floor[0][0] <= self._tick - window:
                floor.popleft()
            if not unloaded and force_z >= rule.unload_n:  # loaded
                while floor and floor[-1][1] >= gate:
                    floor.pop()
                floor.append((self._tick, gate))
            if floor:
                usual += min(0.0, floor[0][1] - rule.gate_floor)
        self._tick += 1
        raw = force_z
        explained = (
            unloaded and gate is not None and rule.gate is not None and gate - usual >= rule.gate_m
        )
        if explained:
            unloaded = False  # explained: counts for neither run
            force_z = -math.inf  # ... nor as loaded
            self._lifted += 1
            if self._lifted >= rule.arm:  # airborne: disarmed until loaded for arm_s again
                self._armed = False
        else:
            self._lifted = 0
        if self._hold > 0:
            self._hold -= 1
            self.statistic = 0.0
            self.drop = 0.0
            self.explained_drop = 0.0
            return True
        self.drop = 0.0
        self.explained_drop = 0.0
        if explained and self._armed and self._drop_on:
            self.explained_drop = (max(self._recent) - raw) / scale
        if unloaded:
            self._loaded = 0
            self._unloaded = self._unloaded + 1 if self._armed else 0
            if self._armed and self._drop_on:
                self.drop = (max(self._recent) - force_z) / scale
        else:
            self._unloaded = 0
            self._loaded = self._loaded + 1 if force_z >= rule.unload_n else 0
            if self._loaded >= rule.arm:
                self._armed = True
        self.statistic = self._unloaded / rule.feed_rate_hz
        if (
            self.statistic >= rule.threshold
            or self.drop >= rule.drop_threshold
            or self.explained_drop >= rule.explained_drop_threshold
        ):
            self._armed = False
            self._loaded = 0
            self._unloaded = 0
            self._hold = rule.hold - 1
            return True
        return False
