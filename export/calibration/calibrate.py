"""Threshold calibration: run the runtime over held-out episodes, choose reference and threshold.

1. Every episode is fed sample by sample (at its recorded rate) to an uncalibrated
   `DetectorRuntime`, giving the score at each model tick (dataset rate).
2. score_reference = the `reference_quantile` quantile of all normal-episode tick scores.
3. A is integrated per episode (export.runtime.threshold); m_i = max A over normal episode i.
4. Threshold (split-conformal over episodes): with n normal episodes and the per-episode
   false-alarm probability alpha = target_far_per_hour * mean episode length [h], take
   q = the ceil((n + 1)(1 - alpha))-th smallest m_i, so a new exchangeable normal episode
   exceeds q with probability <= alpha. When n is too small for that alpha, q = max m_i, which
   only guarantees alpha = 1 / (n + 1) (reported as `alpha_guaranteed`). The threshold is
   max(q * (1 + margin), floor) with floor = floor_ticks ticks at one "spread" of shortfall
   (spread = median normal score - reference), so a zero q never gives a hair trigger.
5. Figures: per event the latency from onset to the first flagged tick (a miss when none comes
   before the event's end + grace), false alarms (rising edges of the flag outside events) per
   hour on normal episodes and on event episodes outside their events.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.errors import CalibrationError
from export.runtime.bundle import CALIBRATION_FILE, load_bundle, register_file
from export.runtime.contact_loss import (
    MIN_DROP,
    MIN_EXPLAINED_DROP,
    MIN_THRESHOLD_S,
    ContactLossRule,
)
from export.runtime.detector import DetectorRuntime
from export.runtime.reflex import ReflexRule
from export.runtime.threshold import Calibration, IntegrationRule, integrate
from pipeline.episode import EpisodeLog
from pipeline.schema import is_abnormal_event

CONE_REARM_MARGIN_S = 1.0  # s after RECOVERY's 1 / beta before the friction cone rearms


@dataclass(frozen=True)
class CalibrationSettings:
    """Knobs of the threshold choice (module docstring); far in false alarms per hour."""

    target_far_per_hour: float = 1.0
    reference_quantile: float = 0.01
    margin: float = 0.25
    floor_ticks: float = 3.0
    cap_factor: float = 2.0
    # A restarts at 0 when the flag clears (export.runtime.threshold, reset_at = threshold).
    reset_on_clear: bool = False
    grace_s: float = 0.5
    stale_periods: int = 5
    reflex: bool = (
        False  # calibrate a force-rate reflex OR'ed with the score (export.runtime.reflex)
    )
    reflex_margin: float = 0.25  # relative margin on the reflex's conformal quantile
    # The reflex's friction cone too (needs reflex; export.runtime.reflex), with its margin.
    reflex_cone: bool = False
    reflex_cone_margin: float = 0.1
    # ... and the cone's motion part (lateral force off the direction of motion), same margin.
    reflex_cone_motion: bool = False
    # ... and its centre-of-pressure part (|m_xy| / F_z), same margin.
    reflex_cone_cop: bool = False
    # A contact-loss rule OR'ed with the score (export.runtime.contact_loss): its knobs, threshold
    # unset.
    contact_loss: ContactLossRule | None = None
    contact_loss_margin: float = 0.25  # relative margin on its conformal quantile
    # Calibrate the rule's drop trigger too (its drop_threshold), with this relative margin.
    contact_loss_drop: bool = False
    contact_loss_drop_margin: float = 0.25
    # ... and its explained drop (explained_drop_threshold, gated rules), with the same margin.
    contact_loss_explained_drop: bool = False
    feed_rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        if not self.cap_factor > 1.0:
            raise CalibrationError(
                f"cap factor {self.cap_factor} must be > 1 (the cap of A is cap factor x "
                "threshold, so A could never reach the threshold)"
            )


@dataclass
class ScoredEpisode:
    """Tick-rate output of the runtime on one episode.

    tick_s: (K,) tick times [s] from the episode's first sample; score: (K,) [nat], nan where
    the runtime faulted; fault: (K,) bool; events: abnormal events with times in s from start;
    released_s: per event, when the disturbance physically ended [s] (None: not known).
    """

    name: str
    tick_s: NDArray[np.float64]
    score: NDArray[np.float64]
    fault: NDArray[np.bool_]
    duration_s: float
    events: list[tuple[str, float, float]] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    released_s: list[float | None] = field(default_factory=list)


def _channel_samples(
    episode: EpisodeLog, names: Sequence[str], name: str, needed_by: str
) -> NDArray[np.float64] | None:
    """(N, len(names)) samples of channels `names` (None when there are none);
    CalibrationError naming the episode, the channel and what needs it when one is missing."""
    if not names:
        return None
    for channel in names:
        if channel not in episode.columns:
            raise CalibrationError(
                f"episode {name!r} has no channel {channel!r}, which {needed_by} needs "
                "(map it in the recipe's extras)"
            )
    return episode.stack(list(names))


def command_samples(
    runtime: DetectorRuntime, episode: EpisodeLog, name: str
) -> NDArray[np.float64] | None:
    """(N, C) command samples the bundle's `command` input needs (None for a velocity-only
    bundle); CalibrationError naming the episode and the channel when one is missing."""
    return _channel_samples(
        episode, runtime.bundle.command_names, name, "the bundle's command input"
    )


def aux_samples(
    runtime: DetectorRuntime, episode: EpisodeLog, name: str
) -> NDArray[np.float64] | None:
    """(N, A) samples of the channels the runtime's rules read beyond the graph
    (`DetectorRuntime.aux_names`; None when it names none); CalibrationError as for
    `command_samples`."""
    return _channel_samples(
        episode, runtime.aux_names, name, "the runtime's rules (contact-loss gate, cone's CoP part)"
    )


def score_episode(runtime: DetectorRuntime, episode: EpisodeLog, name: str) -> ScoredEpisode:
    """Feed every sample of `episode` to `runtime` and record each model tick's score.

    A bundle with a command input is fed the episode's command channels (e.g. target_force.z).
    """
    vel = episode.stack(list(runtime.bundle.input_names))
    force = episode.stack(list(runtime.bundle.target_names))
    command = command_samples(runtime, episode, name)
    aux = aux_samples(runtime, episode, name)
    t_ns = np.asarray(episode.t_ns, dtype=np.int64)
    runtime.reset()
    ticks: list[int] = []
    scores: list[float] = []
    faults: list[bool] = []
    last_ticks = 0
    for i in range(t_ns.shape[0]):
        det = runtime.update(
            int(t_ns[i]),
            vel[i],
            force[i],
            None if command is None else command[i],
            None if aux is None else aux[i],
        )
        if runtime.ticks != last_ticks:  # a window was scored (or its scoring faulted)
            last_ticks = runtime.ticks
            ticks.append(int(runtime.last_tick_ns or t_ns[i]))
            scores.append(det.score)
            faults.append(not math.isfinite(det.score))
    t0 = int(t_ns[0])
    abnormal = [ev for ev in episode.events if is_abnormal_event(ev.kind)]
    events = [(ev.kind, (ev.start_ns - t0) / 1e9, (ev.end_ns - t0) / 1e9) for ev in abnormal]
    released = [None if ev.released_ns is None else (ev.released_ns - t0) / 1e9 for ev in abnormal]
    return ScoredEpisode(
        name=name,
        tick_s=(np.asarray(ticks, dtype=np.int64) - t0) / 1e9,
        score=np.asarray(scores, dtype=np.float64),
        fault=np.asarray(faults, dtype=bool),
        duration_s=float(t_ns[-1] - t0) / 1e9,
        events=events,
        metadata=dict(episode.metadata),
        released_s=released,
    )


def conformal_quantile(values: NDArray[np.float64], alpha: float) -> tuple[float, float]:
    """(q, guaranteed alpha): the ceil((n+1)(1-alpha))-th smallest value, else the maximum."""
    n = int(values.shape[0])
    if n == 0:
        raise CalibrationError("no normal episodes to calibrate on")
    k = math.ceil((n + 1) * (1.0 - alpha))
    ordered = np.sort(values)
    if k <= n:
        return float(ordered[k - 1]), alpha
    return float(ordered[-1]), 1.0 / (n + 1)


def flags_of(
    episode: ScoredEpisode, rule: IntegrationRule, threshold: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(A (K,), abnormal flag (K,)) of an episode under a rule and threshold (faults flag too)."""
    a = integrate(episode.score, rule)
    return a, (a >= threshold) | episode.fault


def rising_edges(flag: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Indices (E,) where the flag turns on (including at index 0)."""
    f = flag.astype(np.int8)
    return np.flatnonzero(np.diff(np.concatenate([[0], f])) == 1).astype(np.int64)


def event_figures(
    episode: ScoredEpisode, flag: NDArray[np.bool_], grace_s: float
) -> tuple[list[dict[str, Any]], int, float]:
    """(per-event results, false alarms outside events, hours outside events) of an episode."""
    results = []
    inside = np.zeros(flag.shape[0], dtype=bool)
    for kind, start, end in episode.events:
        window = (episode.tick_s >= start) & (episode.tick_s < end + grace_s)
        inside |= window
        hits = np.flatnonzero(window & flag)
        latency = float(episode.tick_s[hits[0]] - start) if hits.size else None
        already = bool(np.any(flag[(episode.tick_s < start) & (episode.tick_s >= start - 0.05)]))
        results.append(
            {
                "episode": episode.name,
                "kind": kind,
                "onset_s": start,
                "end_s": end,
                "detected": latency is not None,
                "latency_ms": None if latency is None else 1000.0 * latency,
                "flagged_before_onset": already,
            }
        )
    edges = rising_edges(flag)
    false_alarms = int(np.sum(~inside[edges])) if edges.size else 0
    outside_s = episode.duration_s - sum(
        min(e + grace_s, episode.duration_s) - s for _, s, e in episode.events
    )
    return results, false_alarms, max(outside_s, 0.0) / 3600.0


def choose_calibration(
    normal: Sequence[ScoredEpisode], rate_hz: float, settings: CalibrationSettings
) -> Calibration:
    """Reference and threshold from normal episodes (module docstring, steps 2-4)."""
    pooled = np.concatenate([e.score[np.isfinite(e.score)] for e in normal]) if normal else None
    if pooled is None or pooled.size == 0:
        raise CalibrationError(
            "the normal episodes gave no finite scores (too short for one "
            "window, or every tick faulted)"
        )
    dt = 1.0 / rate_hz
    ref = float(np.quantile(pooled, settings.reference_quantile))
    spread = max(float(np.median(pooled)) - ref, 1e-6)
    provisional = IntegrationRule(ref, dt, math.inf)
    maxima = np.array([float(integrate(e.score, provisional).max(initial=0.0)) for e in normal])
    hours = np.array([e.duration_s / 3600.0 for e in normal])
    alpha = min(1.0, settings.target_far_per_hour * float(hours.mean()))
    q, alpha_guaranteed = conformal_quantile(maxima, alpha)
    floor = settings.floor_ticks * spread * dt
    threshold = max(q * (1.0 + settings.margin), floor)
    rule = IntegrationRule(
        ref,
        dt,
        settings.cap_factor * threshold,
        threshold if settings.reset_on_clear else math.inf,
    )
    return Calibration(
        rule=rule,
        threshold=threshold,
        stale_periods=settings.stale_periods,
        method={
            "name": "split-conformal quantile of per-episode max A over normal episodes",
            "target_far_per_hour": settings.target_far_per_hour,
            "reference_quantile": settings.reference_quantile,
            "margin": settings.margin,
            "reflex_margin": settings.reflex_margin if settings.reflex else None,
            "reflex_cone_margin": settings.reflex_cone_margin
            if settings.reflex and settings.reflex_cone
            else None,
            "contact_loss_margin": settings.contact_loss_margin
            if settings.contact_loss is not None
            else None,
            "contact_loss_drop_margin": settings.contact_loss_drop_margin
            if settings.contact_loss is not None and settings.contact_loss_drop
            else None,
            "floor_ticks": settings.floor_ticks,
            "floor": floor,
            "cap_factor": settings.cap_factor,
            "reset_on_clear": settings.reset_on_clear,
            "n_normal_episodes": len(normal),
            "mean_episode_s": float(hours.mean() * 3600.0),
            "alpha_episode_target": alpha,
            "alpha_guaranteed": alpha_guaranteed,
            "far_bound_per_hour": alpha_guaranteed / float(hours.mean()),
            "conformal_q": q,
            "normal_max_A": [float(m) for m in maxima],
            "score_median": float(np.median(pooled)),
            "score_spread": spread,
            "recovery_s_from_cap": (rule.cap - threshold) / spread + dt,
        },
    )


def evaluate(
    calibration: Calibration,
    normal: Sequence[ScoredEpisode],
    events: Sequence[ScoredEpisode],
    grace_s: float,
) -> dict[str, Any]:
    """Detection latency per event, misses and false alarms per hour under a calibration."""
    rule, thr = calibration.rule, calibration.threshold
    fa_normal, normal_h = 0, 0.0
    for ep in normal:
        _, flag = flags_of(ep, rule, thr)
        fa_normal += int(rising_edges(flag).size)
        normal_h += ep.duration_s / 3600.0
    per_event: list[dict[str, Any]] = []
    fa_events, outside_h = 0, 0.0
    for ep in events:
        _, flag = flags_of(ep, rule, thr)
        res, fa, hrs = event_figures(ep, flag, grace_s)
        per_event += res
        fa_events += fa
        outside_h += hrs
    lat = [r["latency_ms"] for r in per_event if r["latency_ms"] is not None]
    return {
        "normal_episodes": len(normal),
        "normal_hours": normal_h,
        "false_alarms_normal": fa_normal,
        "false_alarms_per_hour_normal": fa_normal / normal_h if normal_h > 0 else None,
        "event_episodes": len(events),
        "events": per_event,
        "n_events": len(per_event),
        "misses": sum(1 for r in per_event if not r["detected"]),
        "detection_latency_ms": {
            "median": float(np.median(lat)) if lat else None,
            "max": float(np.max(lat)) if lat else None,
            "mean": float(np.mean(lat)) if lat else None,
        },
        "false_alarms_outside_events": fa_events,
        "hours_outside_events": outside_h,
        "grace_s": grace_s,
    }


MIN_NORMAL_EPISODES = 10  # fewer: the guaranteed per-episode alpha 1/(n+1) exceeds 0.09


def normal_shortfall(method: dict[str, Any]) -> str | None:
    """What the normal episodes lack for the conformal guarantee at the false-alarm target
    (None when it holds): how many more episodes of their mean length, in minutes."""
    alpha = float(method["alpha_episode_target"])
    if float(method["alpha_guaranteed"]) <= alpha + 1e-12:
        return None
    n, mean_s = int(method["n_normal_episodes"]), float(method["mean_episode_s"])
    need = math.ceil(1.0 / alpha - 1.0 - 1e-9)  # smallest n with (n + 1)(1 - alpha) <= n
    bound = float(method["far_bound_per_hour"])
    return (
        f"{n} normal episode{'s' if n != 1 else ''} ({n * mean_s / 60:.1f} min of normal work) "
        f"bound false alarms to {bound:.3g}/h, not the {method['target_far_per_hour']:g}/h "
        f"target: add {need - n} more normal episodes of about {mean_s:.0f} s "
        f"({(need - n) * mean_s / 60:.0f} min), or raise --target-far"
    )


def gain_law_of(episodes: Sequence[ScoredEpisode]) -> tuple[float, float, float]:
    """(alpha, beta, k_max) of the controller: from the episodes' metadata, else GainLaw's."""
    from export.runtime.gain_law import GainLaw

    law = GainLaw()
    for ep in episodes:
        gains = ep.metadata.get("gains")
        if isinstance(gains, dict):
            rates = gains.get("gain_law", gains)
            if isinstance(rates, dict) and "alpha" in rates and "beta" in rates:
                # Rates are fractions of k_max per second; k_max is the scale 1 (full gains).
                return float(rates["alpha"]), float(rates["beta"]), 1.0
    return law.alpha, law.beta, 1.0


def _maxima_quantile(
    statistics: Sequence[NDArray[np.float64]], chosen: Calibration
) -> tuple[float, NDArray[np.float64]]:
    """(conformal quantile, per-episode maxima (E,)) of a model-free rule's statistic on the
    normal episodes, at the chosen calibration's per-episode alpha (reflex, contact loss)."""
    maxima = np.array([float(np.max(r, initial=0.0)) for r in statistics])
    q, _ = conformal_quantile(maxima, float(chosen.method["alpha_episode_target"]))
    return q, maxima


def _rule_level(
    statistics: Sequence[NDArray[np.float64]] | None,
    chosen: Calibration,
    margin: float,
    missing: str,
) -> float:
    """A model-free rule's level: the normals' conformal quantile times 1 + margin (above 0);
    CalibrationError(missing) without statistics."""
    if not statistics:
        raise CalibrationError(missing)
    q, _ = _maxima_quantile(statistics, chosen)
    return max(q * (1.0 + margin), 1e-9)


def calibrate_scored(
    bundle_dir: Path,
    rate_hz: float,
    normal: Sequence[ScoredEpisode],
    events: Sequence[ScoredEpisode],
    settings: CalibrationSettings,
    provenance: dict[str, Any] | None = None,
    reflex_normal: Sequence[NDArray[np.float64]] | None = None,
    contact_normal: Sequence[NDArray[np.float64]] | None = None,
    contact_drop_normal: Sequence[NDArray[np.float64]] | None = None,
    contact_xdrop_normal: Sequence[NDArray[np.float64]] | None = None,
    cone_normal: Sequence[NDArray[np.float64]] | None = None,
    cone_motion_normal: Sequence[NDArray[np.float64]] | None = None,
    cone_cop_normal: Sequence[NDArray[np.float64]] | None = None,
) -> Calibration:
    """Choose the calibration, evaluate it, write calibration.json into the bundle.

    provenance: extra `method` entries, e.g. the calibration files (`normal_files`) that
    `forcewatch evaluate` sets its baselines' thresholds on. reflex_normal: with
    settings.reflex, the force-rate statistic (K_i,) [N/s] of every normal episode (as
    `export.calibration.baselines.force_rate_stream` gives it); the reflex threshold is their
    conformal
    quantile at the same per-episode alpha, times 1 + reflex_margin. contact_normal: with
    settings.contact_loss, the never-firing contact-loss statistic (N_i,) [s] of every normal
    episode (`export.runtime.contact_loss.contact_loss_stream` at threshold inf); its threshold is
    set
    the same way, times 1 + contact_loss_margin. contact_drop_normal: with
    settings.contact_loss_drop, the never-firing drop statistic (N_i,) of every normal episode
    (`export.runtime.contact_loss.contact_loss_statistics`), for the drop threshold, times
    1 + contact_loss_drop_margin; contact_xdrop_normal, with
    settings.contact_loss_explained_drop, the explained drop (N_i,) the same way, for the
    explained drop threshold (never below MIN_EXPLAINED_DROP). cone_normal: with
    settings.reflex_cone, the held friction-cone ratio (K_i,) of every normal episode
    (`export.calibration.baselines.friction_cone_stream`), for the reflex's cone_threshold,
    times 1 + reflex_cone_margin; cone_motion_normal, with settings.reflex_cone_motion, the held
    motion part (`export.calibration.baselines.cone_motion_stream`) the same way, for
    cone_motion_threshold; cone_cop_normal, with settings.reflex_cone_cop, the held centre of
    pressure (`export.calibration.baselines.cone_cop_stream`) the same way, for
    cone_cop_threshold. `figures` are the learned score's alone;
    `forcewatch evaluate` judges the deployed OR.
    """
    if events and not any(ep.events for ep in events):
        raise CalibrationError("the event episodes hold no abnormal events")
    chosen = choose_calibration(normal, rate_hz, settings)
    alpha, beta, k_max = gain_law_of(list(events) + list(normal))
    figures = evaluate(chosen, normal, events, settings.grace_s)
    reflex = None
    if settings.reflex:
        threshold = _rule_level(
            reflex_normal,
            chosen,
            settings.reflex_margin,
            "the reflex needs the normal episodes' force-rate statistic",
        )
        reflex = ReflexRule(threshold=threshold, feed_rate_hz=settings.feed_rate_hz)
        if settings.reflex_cone:
            margin = settings.reflex_cone_margin
            cone = _rule_level(
                cone_normal,
                chosen,
                margin,
                "the friction cone needs the normal episodes' force.x/y/z (a lateral-force "
                "ratio statistic)",
            )
            # Disarmed from a flag until the gains are back: RECOVERY's 1 / beta plus a margin.
            rearm = 1.0 / beta + CONE_REARM_MARGIN_S if beta > 0 else None
            reflex = replace(reflex, cone_threshold=cone, cone_rearm_s=rearm)
            if settings.reflex_cone_motion:
                motion = _rule_level(
                    cone_motion_normal,
                    chosen,
                    margin,
                    "the friction cone's motion part needs the normal episodes' force.x/y/z and "
                    "lin_vel.x/y",
                )
                reflex = replace(reflex, cone_motion_threshold=motion)
            if settings.reflex_cone_cop:
                cop = _rule_level(
                    cone_cop_normal,
                    chosen,
                    margin,
                    "the friction cone's centre-of-pressure part needs the normal episodes' "
                    "force.z and torque.x/y",
                )
                reflex = replace(reflex, cone_cop_threshold=cop)
        elif settings.reflex_cone_motion or settings.reflex_cone_cop:
            raise CalibrationError("the cone's motion and CoP parts are parts of the friction cone")
    elif settings.reflex_cone:
        raise CalibrationError("the friction cone is part of the reflex: settings.reflex is off")
    contact_loss = None
    extra: dict[str, Any] = {}
    if settings.contact_loss is not None:
        if not contact_normal:
            raise CalibrationError(
                "the contact-loss rule needs the normal episodes' unloaded-time statistic"
            )
        q, maxima = _maxima_quantile(contact_normal, chosen)
        contact_loss = settings.contact_loss.with_threshold(
            max(q * (1.0 + settings.contact_loss_margin), MIN_THRESHOLD_S)
        )
        extra["contact_loss_q"] = q
        extra["contact_loss_normal_max_s"] = [float(m) for m in maxima]
        if settings.contact_loss_drop:
            if not contact_drop_normal:
                raise CalibrationError(
                    "the contact-loss drop trigger needs the normal episodes' drop statistic"
                )
            q_drop, drops = _maxima_quantile(contact_drop_normal, chosen)
            contact_loss = contact_loss.with_threshold(
                contact_loss.threshold,
                max(q_drop * (1.0 + settings.contact_loss_drop_margin), MIN_DROP),
            )
            extra["contact_loss_drop_q"] = q_drop
            extra["contact_loss_normal_max_drop"] = [float(m) for m in drops]
        if settings.contact_loss_explained_drop:
            if not (contact_xdrop_normal and settings.contact_loss_drop and contact_loss.gate):
                raise CalibrationError(
                    "the contact-loss explained drop needs the drop trigger, a gate and the "
                    "normal episodes' explained-drop statistic"
                )
            q_x, xdrops = _maxima_quantile(contact_xdrop_normal, chosen)
            contact_loss = replace(
                contact_loss,
                explained_drop_threshold=max(
                    q_x * (1.0 + settings.contact_loss_drop_margin), MIN_EXPLAINED_DROP
                ),
            )
            extra["contact_loss_explained_drop_q"] = q_x
            extra["contact_loss_normal_max_explained_drop"] = [float(m) for m in xdrops]
    cal = Calibration(
        rule=chosen.rule,
        threshold=chosen.threshold,
        stale_periods=chosen.stale_periods,
        alpha=alpha,
        beta=beta,
        k_max=k_max,
        method={
            **chosen.method,
            "normal": [e.name for e in normal],
            "events": [e.name for e in events],
            **extra,
            **(provenance or {}),
        },
        figures=figures,
        reflex=reflex,
        contact_loss=contact_loss,
    )
    cal.save(bundle_dir / CALIBRATION_FILE)
    register_file(bundle_dir, CALIBRATION_FILE)
    # bundle.json was just rewritten; make calibration.json the newer file again so make's
    # file target (calibration.json after bundle.json) does not redo the calibration.
    os.utime(bundle_dir / CALIBRATION_FILE)
    load_bundle(bundle_dir)  # re-verify the whole bundle with the new file
    return cal
