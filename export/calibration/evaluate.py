"""Judge a calibrated bundle on held-out episodes beside baselines set on its calibration data.

`evaluate_bundle` feeds every episode sample by sample (at its recorded rate, as the controller
does) to the bundle's `DetectorRuntime` under the bundle's own calibration.json, and computes the
baselines of `export.calibration.baselines` on the same samples. Baseline thresholds are chosen on
the
bundle's calibration episodes (the normal files calibration.json records, or ones given) at the
bundle's per-episode false-alarm target. Nothing is written into the bundle. The `bundle` row
is the flag as deployed: the learned flag OR the force-rate reflex OR the contact-loss rule
(each when calibration.json has it, in batch form on the feed's samples, armed from the first
tick like the runtime); `bundle_learned_only` is the learned flag alone.

Judging rules (`detector_report`), per detector:
- An abnormal event is detected when the flag is on at some tick in [start, end + grace); its
  latency runs from the ground-truth start to the first such tick.
- A false alarm is a rising edge of the flag in an episode without abnormal events
  (`normal.false_alarms`); its rate per hour has a one-sided 95 % Poisson upper bound.
- `outside_event_alarms`: rising edges in event episodes outside every [start, stop + grace),
  where stop is the later of the event's end and its release (`released_ns`, when the
  disturbance physically ended: the tray taken away, the forearm withdrawn), as the closed
  loop's `outside_entries` count them; `outside_alarms` lists them ({episode, scenario, t_s})
  so that each can be looked at. A tray the arm stopped touching still sits in the workspace
  until its release, and the arm may touch it again below the contact onset that ends the
  event, so an alarm before the release is not an alarm away from the event. So that the
  difference stays visible, `alarms_before_release` counts the rising edges in
  [end + grace, release + grace), which the end-only rule counted as outside too.
- Which rule (the bundle's row only, `RULES`): every false alarm, outside alarm and detection
  lists the rules whose own flag is on at its first flagged sample (`rules`; several when they
  coincide), and `normal.by_rule` / `by_rule[kind]` count them. The one attribution a user
  needs to see which margin to move, instead of streaming the runtime by hand.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.calibration.baselines import (
    FORCE,
    LATERAL_VELOCITY,
    TORQUE_XY,
    IsolationForestBaseline,
    Stream,
    Threshold,
    calibrate_threshold,
    cone_cop_stream,
    cone_motion_stream,
    force_rate_stream,
    friction_cone_stream,
    or_stream,
    residual_stream,
    window_features,
)
from export.calibration.calibrate import ScoredEpisode, flags_of, rising_edges, score_episode
from export.errors import CalibrationError
from export.runtime.contact_loss import (
    COMMAND_Z,
    FORCE_Z,
    GATE_CHANNELS,
    ContactLossRule,
    contact_loss_stream,
    gate_floor_level,
    gate_offset,
    never_firing_statistics,
    unloaded_loaded,
)
from export.runtime.detector import DetectorRuntime
from export.runtime.reflex import ReflexRule
from export.runtime.threshold import Calibration
from pipeline.executor import Executor, LocalExecutor
from pipeline.ingest import episode_sha256
from pipeline.recipe import load_recipe

GRACE_S = 0.5
FAST_MS = 70.0
BUNDLE = "bundle"
BUNDLE_LEARNED = "bundle_learned_only"
BASELINES = ("force_rate", "residual", "residual_or_rate", "isolation_forest")
# The deployed bundle's parts, in the order `rules` lists them: the learned score, the
# force-rate reflex, the contact-loss rule, the friction cone's plain ratio, motion and CoP parts.
RULES = ("learned", "force_rate", "contact_loss", "cone", "cone_motion", "cone_cop")
FloatArray = NDArray[np.float64]
EventSpan = tuple[str, float, float]


def poisson_upper95(count: int, hours: float) -> float | None:
    """One-sided 95 % upper bound of a Poisson rate per hour after `count` events in `hours`."""
    if hours <= 0:
        return None
    from scipy.stats import chi2

    return float(chi2.ppf(0.95, 2 * (count + 1)) / 2.0) / hours


def match_events(
    tick_s: FloatArray,
    flag: NDArray[np.bool_],
    events: Sequence[EventSpan],
    grace_s: float,
    released_s: Sequence[float | None] = (),
) -> tuple[list[dict[str, Any]], int]:
    """(per-event {kind, start_s, end_s, detected, latency_ms}, rising edges outside events).

    tick_s (K,) [s] and flag (K,) are one detector's output on one episode; events hold
    (kind, start_s, end_s) of its abnormal events, released_s their release times [s] (see
    `event_mask`).
    """
    rows: list[dict[str, Any]] = []
    for kind, start, end in events:
        hit = first_hit(tick_s, flag, start, end + grace_s)
        latency = None if hit is None else 1000.0 * float(tick_s[hit] - start)
        rows.append(
            {
                "kind": kind,
                "start_s": float(start),
                "end_s": float(end),
                "detected": latency is not None,
                "latency_ms": latency,
            }
        )
    inside = event_mask(tick_s, events, grace_s, released_s)
    return rows, len(outside_alarm_times(tick_s, flag, inside))


def first_hit(tick_s: FloatArray, flag: NDArray[np.bool_], start: float, stop: float) -> int | None:
    """Index of the first tick in [start, stop) [s] where flag (K,) is on (None: none)."""
    hits = np.flatnonzero((tick_s >= start) & (tick_s < stop) & flag)
    return int(hits[0]) if hits.size else None


def outside_alarm_edges(flag: NDArray[np.bool_], inside: NDArray[np.bool_]) -> list[int]:
    """Indices of the rising edges of flag (K,) where inside (K,) is False: the alarms away
    from every event (see `event_mask`)."""
    return [int(i) for i in rising_edges(flag) if not inside[i]]


def outside_alarm_times(
    tick_s: FloatArray, flag: NDArray[np.bool_], inside: NDArray[np.bool_]
) -> list[float]:
    """Times [s] (ticks tick_s (K,)) of `outside_alarm_edges`."""
    return [float(tick_s[i]) for i in outside_alarm_edges(flag, inside)]


def event_mask(
    tick_s: FloatArray,
    events: Sequence[EventSpan],
    grace_s: float,
    released_s: Sequence[float | None] = (),
) -> NDArray[np.bool_]:
    """(K,) True at ticks inside some event's [start, stop + grace_s), stop the later of its
    end and its release released_s[i] [s] (None or absent: the end)."""
    inside = np.zeros(tick_s.shape[0], dtype=bool)
    for i, (_, start, end) in enumerate(events):
        release = released_s[i] if i < len(released_s) else None
        stop = end if release is None else max(end, release)
        inside |= (tick_s >= start) & (tick_s < stop + grace_s)
    return inside


@dataclass(frozen=True)
class FlaggedEpisode:
    """One detector's flag on one episode: tick_s (K,) [s from first sample], flag (K,) bool;
    released_s: per event, its release [s] (None: not known)."""

    name: str
    scenario: str
    duration_s: float
    events: list[EventSpan]
    tick_s: FloatArray
    flag: NDArray[np.bool_]
    released_s: list[float | None] = field(default_factory=list)
    # The deployed bundle's parts: rule name (RULES) -> its own flag (K,) on tick_s.
    parts: dict[str, NDArray[np.bool_]] = field(default_factory=dict)

    def rules_at(self, k: int) -> list[str]:
        """The rules whose flag is on at tick k (empty without parts)."""
        return [name for name, on in self.parts.items() if on[k]]


def _count(counts: dict[str, int], rules: Sequence[str]) -> None:
    for name in rules:
        counts[name] = counts.get(name, 0) + 1


def detector_report(episodes: Sequence[FlaggedEpisode], grace_s: float = GRACE_S) -> dict[str, Any]:
    """The REPORT of one detector over episodes (module docstring), with per-kind summaries."""
    events: list[dict[str, Any]] = []
    outside = before_release = 0
    normal_n, normal_alarms, normal_s = 0, 0, 0.0
    per_scenario: dict[str, dict[str, Any]] = {}
    outside_list: list[dict[str, Any]] = []
    attributed = any(ep.parts for ep in episodes)
    normal_rules: dict[str, int] = {}
    for ep in episodes:
        if ep.events:
            rows, _ = match_events(ep.tick_s, ep.flag, ep.events, grace_s)
            for (_, start, end), r in zip(ep.events, rows, strict=True):
                row = {"episode": ep.name, "scenario": ep.scenario, **r}
                if attributed:
                    hit = first_hit(ep.tick_s, ep.flag, start, end + grace_s)
                    row["rules"] = [] if hit is None else ep.rules_at(hit)
                events.append(row)
            inside = event_mask(ep.tick_s, ep.events, grace_s, ep.released_s)
            edges = outside_alarm_edges(ep.flag, inside)
            outside += len(edges)
            end_only = outside_alarm_edges(ep.flag, event_mask(ep.tick_s, ep.events, grace_s))
            before_release += len(end_only) - len(edges)
            for i in edges:
                alarm = {"episode": ep.name, "scenario": ep.scenario, "t_s": float(ep.tick_s[i])}
                if attributed:
                    alarm["rules"] = ep.rules_at(i)
                outside_list.append(alarm)
            continue
        edges_n = rising_edges(ep.flag)
        alarms = int(edges_n.size)
        for i in edges_n.tolist():
            _count(normal_rules, ep.rules_at(i))
        normal_n += 1
        normal_alarms += alarms
        normal_s += ep.duration_s
        row = per_scenario.setdefault(
            ep.scenario or "normal", {"episodes": 0, "minutes": 0.0, "false_alarms": 0}
        )
        row["episodes"] += 1
        row["minutes"] += ep.duration_s / 60.0
        row["false_alarms"] += alarms
    hours = normal_s / 3600.0
    per_kind: dict[str, dict[str, Any]] = {}
    for kind in sorted({e["kind"] for e in events}):
        per_kind[kind] = latency_summary([e for e in events if e["kind"] == kind])
    by_kind: dict[str, dict[str, int]] = {kind: {} for kind in per_kind}
    for e in events if attributed else []:
        _count(by_kind[e["kind"]], e["rules"])
    normal: dict[str, Any] = {
        "episodes": normal_n,
        "minutes": normal_s / 60.0,
        "false_alarms": normal_alarms,
        "per_hour": normal_alarms / hours if hours > 0 else None,
        "per_hour_upper95": poisson_upper95(normal_alarms, hours),
    }
    extra: dict[str, Any] = {}
    if attributed:
        normal["by_rule"] = normal_rules
        extra["by_rule"] = by_kind
    return {
        "events": events,
        "normal": normal,
        "outside_event_alarms": outside,
        "outside_alarms": outside_list,
        "alarms_before_release": before_release,
        "summary": latency_summary(events),
        "per_kind": per_kind,
        "per_scenario": per_scenario,
        **extra,
    }


def latency_summary(events: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """{n, detected, median_latency_ms, within_70ms} over event rows (within: of all events)."""
    lat = [float(e["latency_ms"]) for e in events if e["latency_ms"] is not None]
    return {
        "n": len(events),
        "detected": len(lat),
        "median_latency_ms": float(np.median(lat)) if lat else None,
        "within_70ms": sum(1 for x in lat if x <= FAST_MS),
    }


# --- scoring files (worker side) ------------------------------------------------------------


@dataclass(frozen=True)
class ContactTrace:
    """What the contact-loss rule reads of one episode: sample times tick_s (N,) [s from the
    first sample], force_z (N,) [N], command_z (N,) [N] (None: the bundle reads none) and
    the gate channels (export.runtime.contact_loss.GATE_CHANNELS) the episode has, (N,) each."""

    tick_s: FloatArray
    force_z: FloatArray
    command_z: FloatArray | None
    gates: dict[str, FloatArray] = field(default_factory=dict)

    def gate(self, rule: ContactLossRule, name: str) -> FloatArray | None:
        """The rule's gate channel (None: the rule has no gate); CalibrationError naming the
        episode when the rule has one the episode lacks."""
        if rule.gate is None:
            return None
        if rule.gate not in self.gates:
            raise CalibrationError(
                f"episode {name!r} has no channel {rule.gate!r}, which the contact-loss rule's "
                "gate needs (map it in the recipe's extras)"
            )
        return self.gates[rule.gate]


@dataclass
class EpisodeScores:
    """Everything evaluate needs of one file: the bundle's ticks and the baselines' streams."""

    path: str
    name: str
    sha256: str
    scenario: str
    duration_s: float
    events: list[EventSpan]
    bundle: ScoredEpisode
    released_s: list[float | None] = field(default_factory=list)
    streams: dict[str, Stream] = field(default_factory=dict)
    if_ticks: FloatArray = field(default_factory=lambda: np.zeros(0))
    if_features: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    contact: ContactTrace | None = None
    feed_rate_hz: float = 0.0  # the rate its samples were fed to the runtime at


_WORKER: dict[str, Any] = {}


def _init_worker(
    bundle_dir: str, recipe: str, rate_hz: float | None, cache_dir: str | None, baselines: bool
) -> None:
    if baselines:  # judging: the bundle as deployed, under its calibration
        cal = Calibration.load(Path(bundle_dir) / "calibration.json")
    else:  # calibrating: scores only
        from export.runtime.bundle import load_bundle

        cal = Calibration.uncalibrated(load_bundle(bundle_dir).rate_hz)
    _WORKER["runtime"] = DetectorRuntime(bundle_dir, calibration=cal)
    _WORKER["baselines"] = baselines
    # The force-rate statistic uses the reflex's lag and persistence (its defaults without one).
    _WORKER["reflex"] = cal.reflex or ReflexRule(math.inf)
    _WORKER["recipe"] = load_recipe(recipe)
    _WORKER["rate_hz"] = rate_hz
    _WORKER["cache_dir"] = None if cache_dir is None else Path(cache_dir)


def _score_path(path: str) -> EpisodeScores:
    from export.calibration.calibration_run import feed_rate_for, read_for_runtime

    runtime: DetectorRuntime = _WORKER["runtime"]
    p = Path(path)
    recipe = _WORKER["recipe"]
    digest = episode_sha256(p, recipe)  # with the episode's other files (channel `file`)
    rate = feed_rate_for(p, recipe, _WORKER["rate_hz"], runtime.bundle.rate_hz)
    log = read_for_runtime(p, recipe, rate, _WORKER["cache_dir"], sha256=digest)
    scored = score_episode(runtime, log, p.stem)
    base = EpisodeScores(
        path=path,
        name=p.stem,
        sha256=digest,
        scenario=str(log.metadata.get("scenario", "")),
        duration_s=scored.duration_s,
        events=list(scored.events),
        bundle=scored,
        released_s=list(scored.released_s),
        feed_rate_hz=float(log.metadata.get("rate_hz") or rate or recipe.rate_hz),
    )
    reflex: ReflexRule = _WORKER["reflex"]
    base.streams = {"force_rate": force_rate_stream(log, reflex.lag_s, reflex.persist_s)}
    if all(c in log.columns for c in FORCE):
        base.streams["friction_cone"] = friction_cone_stream(
            log, reflex.cone_persist_s, reflex.cone_min_force
        )
        if all(c in log.columns for c in LATERAL_VELOCITY):
            base.streams["cone_motion"] = cone_motion_stream(
                log, reflex.cone_persist_s, reflex.cone_min_force, reflex.cone_min_speed
            )
        if all(c in log.columns for c in TORQUE_XY):
            base.streams["cone_cop"] = cone_cop_stream(
                log, reflex.cone_persist_s, reflex.cone_min_force
            )
    if FORCE_Z in log.columns:
        command = COMMAND_Z in runtime.bundle.command_names and COMMAND_Z in log.columns
        base.contact = ContactTrace(
            base.streams["force_rate"].tick_s,
            np.asarray(log.columns[FORCE_Z], dtype=np.float64),
            np.asarray(log.columns[COMMAND_Z], dtype=np.float64) if command else None,
            {
                g: np.asarray(log.columns[g], dtype=np.float64)
                for g in GATE_CHANNELS
                if g in log.columns
            },
        )
    if _WORKER["baselines"]:
        res = residual_stream(log)
        if res is not None:
            base.streams["residual"] = res
        base.if_ticks, base.if_features = window_features(log, runtime.bundle.rate_hz, runtime.L)
    arm_streams(base)
    return base


def arm_streams(ep: EpisodeScores) -> None:
    """Zero the baselines' statistics before the bundle's first tick, in place.

    Every detector is judged from the same moment: the learned score exists only once L
    periods have filled its window, and the runtime arms its reflex then too, so the baselines
    are not charged with the approach and touch-down of the first L periods either.
    """
    first = float(ep.bundle.tick_s[0]) if ep.bundle.tick_s.size else np.inf
    for name, st in ep.streams.items():
        ep.streams[name] = Stream(st.tick_s, np.where(st.tick_s < first, 0.0, st.s))


def score_files(
    bundle_dir: Path,
    paths: Sequence[Path],
    recipe: Path,
    rate_hz: float | None,
    jobs: int = 1,
    on_done: Callable[[EpisodeScores, int, int], None] | None = None,
    cache_dir: Path | None = None,
    baselines: bool = True,
    executor: Executor | None = None,
) -> list[EpisodeScores]:
    """Score every file with the bundle (and the baselines), in `jobs` processes (or on
    `executor`: one task per file, each worker builds its runtime once); input order.

    baselines=False: scores only, with the bundle uncalibrated (what calibration needs).
    """
    cache = None if cache_dir is None else str(cache_dir)
    args = (str(bundle_dir), str(recipe), rate_hz, cache, baselines)
    names = [str(p) for p in paths]
    results: dict[int, EpisodeScores] = {}

    def done(index: int, res: EpisodeScores) -> None:
        results[index] = res
        if on_done is not None:
            on_done(res, len(results), len(names))

    runner = executor if executor is not None else LocalExecutor(jobs)
    runner.map_unordered(
        _score_path,
        names,
        done,
        setup=(_init_worker, args),
        label=lambda n: f"score {Path(n).name}",
    )
    return [results[i] for i in range(len(names))]


# --- putting it together --------------------------------------------------------------------


def _flagged(
    ep: EpisodeScores,
    tick_s: FloatArray,
    flag: NDArray[np.bool_],
    parts: dict[str, NDArray[np.bool_]] | None = None,
) -> FlaggedEpisode:
    return FlaggedEpisode(
        ep.name,
        ep.scenario,
        ep.duration_s,
        ep.events,
        tick_s,
        flag,
        list(ep.released_s),
        dict(parts or {}),
    )


def _contact_trace(ep: EpisodeScores) -> ContactTrace:
    if ep.contact is None:
        raise CalibrationError(f"episode {ep.name!r} has no channel {FORCE_Z!r} for contact_loss")
    return ep.contact


def episode_contact_statistics(
    ep: EpisodeScores, rule: ContactLossRule
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The never-firing contact-loss statistics on the feed's samples, (unloaded run [s] (N,),
    drop (N,), explained drop (N,)), 0 before the bundle's first tick (the runtime arms the
    rule then): what calibration takes maxima of."""
    tr = _contact_trace(ep)
    gate = tr.gate(rule, ep.name)
    run, drop, xdrop = never_firing_statistics(tr.force_z, tr.command_z, rule, gate)
    first = float(ep.bundle.tick_s[0]) if ep.bundle.tick_s.size else math.inf
    before = tr.tick_s < first
    return (
        np.where(before, 0.0, run),
        np.where(before, 0.0, drop),
        np.where(before, 0.0, xdrop),
    )


def _gate_samples(
    episodes: Sequence[EpisodeScores], rule: ContactLossRule
) -> tuple[list[FloatArray], list[NDArray[np.bool_]], list[NDArray[np.bool_]]]:
    """Per episode: (gate channel (N,), loaded (N,), from the bundle's first tick (N,))."""
    gates, loaded, counted = [], [], []
    for ep in episodes:
        tr = _contact_trace(ep)
        g = tr.gate(rule, ep.name)
        assert g is not None  # the rule has a gate
        first = float(ep.bundle.tick_s[0]) if ep.bundle.tick_s.size else math.inf
        _, mask = unloaded_loaded(tr.force_z, tr.command_z, rule)
        gates.append(g)
        loaded.append(mask)
        counted.append(tr.tick_s >= first)
    return gates, loaded, counted


def episode_gate_levels(
    episodes: Sequence[EpisodeScores], rule: ContactLossRule
) -> tuple[float, float | None]:
    """The rule's (gate_offset, gate_floor) on normal episodes, from their loaded samples from
    each bundle's first tick (`export.runtime.contact_loss.gate_offset`, `gate_floor_level`);
    gate_floor None when the rule has no floor."""
    gates, loaded, counted = _gate_samples(episodes, rule)
    offset = gate_offset(gates, [m & c for m, c in zip(loaded, counted, strict=True)])
    if rule.floor_window is None:
        return offset, None
    return offset, gate_floor_level(gates, loaded, counted, rule)


def contact_loss_flag(ep: EpisodeScores, rule: ContactLossRule) -> NDArray[np.bool_]:
    """The contact-loss flag (N,) on the feed's samples as the runtime raises it: the rule
    runs from the first sample, its flag counts from the bundle's first tick."""
    tr = _contact_trace(ep)
    _, flag = contact_loss_stream(tr.force_z, tr.command_z, rule, tr.gate(rule, ep.name))
    first = float(ep.bundle.tick_s[0]) if ep.bundle.tick_s.size else math.inf
    return flag & (tr.tick_s >= first)


def deployed_parts(
    ep: EpisodeScores,
    learned: NDArray[np.bool_],
    reflex: ReflexRule | None,
    contact_loss: ContactLossRule | None = None,
) -> tuple[FloatArray, NDArray[np.bool_], dict[str, NDArray[np.bool_]]]:
    """(times (K,) [s], flag (K,), parts) of the bundle as the runtime raises it.

    learned (T,): the learned flag at the model ticks ep.bundle.tick_s. Without a reflex or a
    contact-loss rule that is the answer; with one, on the feed's sample times, the learned
    flag (held from each tick to the next) OR the force-rate reflex OR the contact-loss rule OR
    the friction cone's parts (armed as `with_cone`). parts: each rule's own flag (K,) by its
    `RULES` name, for attributing an alarm; a cone part counts only where the cone is armed.
    """
    if reflex is None and contact_loss is None:
        return ep.bundle.tick_s, learned, {"learned": learned}
    fr = ep.streams["force_rate"]
    idx = np.searchsorted(ep.bundle.tick_s, fr.tick_s + 1e-9, side="right") - 1
    held = np.zeros(fr.tick_s.shape, dtype=bool)
    on = idx >= 0
    held[on] = learned[idx[on]]
    parts = {"learned": held}
    if reflex is not None:
        parts["force_rate"] = fr.s >= reflex.threshold
    if contact_loss is not None:
        parts["contact_loss"] = contact_loss_flag(ep, contact_loss)
    flag = np.logical_or.reduce(list(parts.values()))
    if reflex is not None and reflex.cone_threshold is not None:
        cone_parts = {"cone": ep.streams["friction_cone"].s >= reflex.cone_threshold}
        if reflex.cone_motion_threshold is not None:
            cone_parts["cone_motion"] = ep.streams["cone_motion"].s >= reflex.cone_motion_threshold
        if reflex.cone_cop_threshold is not None:
            cone_parts["cone_cop"] = ep.streams["cone_cop"].s >= reflex.cone_cop_threshold
        cone = np.logical_or.reduce(list(cone_parts.values()))
        spells = cone_spells(fr.tick_s, flag, cone, reflex.cone_rearm_s)
        for name, part in cone_parts.items():
            parts[name] = part & spells
        flag = flag | spells
    return fr.tick_s, flag, parts


def with_cone(
    t_s: FloatArray, flag: NDArray[np.bool_], cone: NDArray[np.bool_], rearm_s: float | None
) -> NDArray[np.bool_]:
    """flag OR the friction cone's flag (K,) at times t_s (K,) [s], as the runtime raises it: a
    cone spell may begin only rearm_s after the last sample the result flags (None: always
    armed) and goes on while the cone stays on."""
    return flag | cone_spells(t_s, flag, cone, rearm_s)


def cone_spells(
    t_s: FloatArray, flag: NDArray[np.bool_], cone: NDArray[np.bool_], rearm_s: float | None
) -> NDArray[np.bool_]:
    """(K,) the samples where the cone's flag counts (`with_cone`): on and in an armed spell."""
    if rearm_s is None:
        return cone.copy()
    spells = np.zeros(cone.shape, dtype=bool)
    last, prev, spell = -math.inf, -2, False
    for k in np.flatnonzero(flag | cone).tolist():  # only these samples can be flagged
        t = float(t_s[k])
        spell = bool(cone[k]) and ((spell and prev == k - 1) or t - last > rearm_s)
        spells[k] = spell
        if spell or flag[k]:
            last = t
        prev = k
    return spells


def judge(
    calibration: Calibration,
    evaluated: Sequence[EpisodeScores],
    calibration_normal: Sequence[EpisodeScores],
    *,
    grace_s: float = GRACE_S,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """(reports by detector name, baseline thresholds by name) for the evaluated episodes.

    Baseline thresholds use the calibration's per-episode alpha on the normal calibration
    episodes' statistics, with the smallest of the bundle's margins (learned, reflex, contact
    loss), so no baseline is held to a looser margin than a part of the bundle; a baseline the
    episodes cannot feed is left out.
    """
    method = calibration.method
    alpha = float(method.get("alpha_episode_target", 0.01))
    keys = (
        "margin",
        "reflex_margin",
        "reflex_cone_margin",
        "contact_loss_margin",
        "contact_loss_drop_margin",
    )
    margins = [method.get(k) for k in keys]
    margin = min([float(m) for m in margins if m is not None] or [0.25])
    reports: dict[str, dict[str, Any]] = {}
    flagged, learned = [], []
    for ep in evaluated:
        _, flag = flags_of(ep.bundle, calibration.rule, calibration.threshold)
        learned.append(_flagged(ep, ep.bundle.tick_s, flag))
        deployed = deployed_parts(ep, flag, calibration.reflex, calibration.contact_loss)
        flagged.append(_flagged(ep, *deployed))
    reports[BUNDLE] = detector_report(flagged, grace_s)
    if calibration.reflex is not None or calibration.contact_loss is not None:
        reports[BUNDLE_LEARNED] = detector_report(learned, grace_s)
    thresholds: dict[str, Threshold] = {}
    streams: dict[str, list[Stream]] = {}
    for name in ("force_rate", "residual"):
        if all(name in ep.streams for ep in [*evaluated, *calibration_normal]):
            thresholds[name] = calibrate_threshold(
                [ep.streams[name].s for ep in calibration_normal], alpha, margin
            )
            streams[name] = [ep.streams[name] for ep in evaluated]
    if "force_rate" in thresholds and "residual" in thresholds:
        parts = ("residual", "force_rate")
        cuts = [thresholds[p].value for p in parts]
        cal_or = [or_stream([ep.streams[p] for p in parts], cuts) for ep in calibration_normal]
        thresholds["residual_or_rate"] = calibrate_threshold([s.s for s in cal_or], alpha, margin)
        streams["residual_or_rate"] = [
            or_stream([ep.streams[p] for p in parts], cuts) for ep in evaluated
        ]
    if IsolationForestBaseline.available():
        forest = IsolationForestBaseline()
        forest.fit([ep.if_features for ep in calibration_normal])
        cal_if = [forest.stream(ep.if_ticks, ep.if_features) for ep in calibration_normal]
        thresholds["isolation_forest"] = calibrate_threshold([s.s for s in cal_if], alpha, margin)
        streams["isolation_forest"] = [
            forest.stream(ep.if_ticks, ep.if_features) for ep in evaluated
        ]
    for name in BASELINES:
        if name not in streams:
            continue
        cut = thresholds[name].value
        reports[name] = detector_report(
            [
                _flagged(ep, st.tick_s, st.s >= cut)
                for ep, st in zip(evaluated, streams[name], strict=True)
            ],
            grace_s,
        )
    out = {k: v.to_json() for k, v in thresholds.items()}
    if calibration.contact_loss is not None:  # the bundle's own, from calibration.json
        out["contact_loss"] = calibration.contact_loss.to_json()
    return reports, out


def calibration_files(calibration: Calibration, bundle_dir: Path) -> list[Path]:
    """The normal calibration files calibration.json records; CalibrationError when none."""
    files = calibration.method.get("normal_files")
    if not files:
        raise CalibrationError(
            f"{bundle_dir / 'calibration.json'}: records no calibration episode files "
            "(recalibrate with this version, or pass --calibration-episodes)"
        )
    return [Path(f) for f in files]


def load_calibration(bundle_dir: Path) -> Calibration:
    """The bundle's calibration (verifying the bundle); CalibrationError when uncalibrated."""
    from export.runtime.bundle import load_bundle

    info = load_bundle(bundle_dir)
    if not info.is_calibrated:
        raise CalibrationError(
            f"{bundle_dir}: bundle is not calibrated (run `forcewatch calibrate`)"
        )
    return Calibration.load(info.calibration_path)


def evaluate_bundle(
    bundle_dir: Path,
    paths: Sequence[Path],
    *,
    recipe: Path,
    calibration_paths: Sequence[Path] | None = None,
    rate_hz: float | None = None,
    jobs: int = 1,
    grace_s: float = GRACE_S,
    on_done: Callable[[EpisodeScores, int, int], None] | None = None,
    cache_dir: Path | None = None,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """The evaluate JSON: {bundle, detectors: {NAME: REPORT}, thresholds, episodes, ...}.

    Episodes are scored in `jobs` local processes, or on `executor` when given.
    """
    calibration = load_calibration(bundle_dir)
    cal_paths = list(calibration_paths or calibration_files(calibration, bundle_dir))
    missing = [p for p in cal_paths if not p.is_file()]
    if missing:
        raise CalibrationError(
            f"{missing[0]}: calibration episode not found ({len(missing)} of {len(cal_paths)} "
            "missing; pass --calibration-episodes)"
        )
    everything = list(dict.fromkeys([*paths, *cal_paths]))
    scores = score_files(
        bundle_dir, everything, recipe, rate_hz, jobs, on_done, cache_dir, executor=executor
    )
    by_path = {Path(s.path): s for s in scores}
    evaluated = [by_path[p] for p in paths]
    cal_normal = [by_path[p] for p in cal_paths if not by_path[p].events]
    if not cal_normal:
        raise CalibrationError("none of the calibration episodes is free of abnormal events")
    cal_hashes = {by_path[p].sha256 for p in cal_paths}
    overlap = [s.path for s in evaluated if s.sha256 in cal_hashes]
    reports, thresholds = judge(calibration, evaluated, cal_normal, grace_s=grace_s)
    return {
        "bundle": str(bundle_dir),
        "detectors": reports,
        "thresholds": thresholds,
        "calibration": {
            "threshold": calibration.threshold,
            "score_reference": calibration.rule.score_reference,
            "normal_episodes": len(cal_normal),
            "alpha_episode_target": calibration.method.get("alpha_episode_target"),
        },
        "episodes": [
            {"path": s.path, "scenario": s.scenario, "events": len(s.events)} for s in evaluated
        ],
        "overlap_with_calibration": overlap,
        "grace_s": grace_s,
    }


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def format_tables(result: dict[str, Any]) -> list[str]:
    """Plain-text tables: summary per detector, events per kind, false alarms per scenario."""
    dets: dict[str, dict[str, Any]] = result["detectors"]
    w = max(len(n) for n in dets) + 2
    lines = [
        f"{'detector':<{w}}detected  median ms  <=70 ms   false alarms (normal)"
        "       per h (95% up)  outside events (+ before release)"
    ]
    for name, rep in dets.items():
        s, n = rep["summary"], rep["normal"]
        per_h = "-" if n["per_hour"] is None else f"{n['per_hour']:.1f}"
        up = "-" if n["per_hour_upper95"] is None else f"{n['per_hour_upper95']:.1f}"
        lines.append(
            f"{name:<{w}}{s['detected']:>3}/{s['n']:<5}{_ms(s['median_latency_ms']):>9}  "
            f"{s['within_70ms']:>3}/{s['n']:<5} {n['false_alarms']:>4} in {n['minutes']:5.1f} min"
            f" ({n['episodes']} ep.)   {per_h:>5} ({up:>4})  {rep['outside_event_alarms']:>5}"
            f" (+{rep.get('alarms_before_release', 0)})"
        )
    kinds = sorted({k for rep in dets.values() for k in rep["per_kind"]})
    if kinds:
        lines += ["", "per event kind: detected/n, median latency [ms], within 70 ms"]
        lines.append(f"{'detector':<{w}}" + "".join(f"{k:>22}" for k in kinds))
        for name, rep in dets.items():
            cells = []
            for kind in kinds:
                k = rep["per_kind"].get(kind)
                text = "-"
                if k is not None:
                    med = _ms(k["median_latency_ms"])
                    text = f"{k['detected']}/{k['n']} {med:>5} {k['within_70ms']:>3}"
                cells.append(f"{text:>22}")
            lines.append(f"{name:<{w}}" + "".join(cells))
    scen = sorted({s for rep in dets.values() for s in rep["per_scenario"]})
    if scen:
        lines += ["", "false alarms per normal scenario"]
        lines.append(f"{'detector':<{w}}" + "".join(f"{sc:>16}" for sc in scen))
        first = next(iter(dets.values()))["per_scenario"]
        lines.append(
            f"{'(minutes)':<{w}}"
            + "".join(f"{first.get(sc, {}).get('minutes', 0.0):>16.1f}" for sc in scen)
        )
        for name, rep in dets.items():
            cells = [
                f"{rep['per_scenario'].get(sc, {}).get('false_alarms', '-'):>16}" for sc in scen
            ]
            lines.append(f"{name:<{w}}" + "".join(cells))
    for name, rep in dets.items():
        if "by_rule" in rep:
            lines += ["", f"which rule, {name} (the rules on at each alarm's first sample)"]
            lines.append(f"  false alarms (normal): {_rule_counts(rep['normal']['by_rule'])}")
            outside: dict[str, int] = {}
            for alarm in rep["outside_alarms"]:
                _count(outside, alarm.get("rules", []))
            lines.append(f"  outside events: {_rule_counts(outside)}")
            for kind, counts in rep["by_rule"].items():
                lines.append(f"  detections, {kind}: {_rule_counts(counts)}")
    return lines


def _rule_counts(counts: dict[str, int]) -> str:
    """'force_rate 3, cone 1' in RULES order ('-' when empty)."""
    items = [f"{r} {counts[r]}" for r in RULES if counts.get(r)]
    return ", ".join(items) if items else "-"


__all__ = [
    "FlaggedEpisode",
    "detector_report",
    "evaluate_bundle",
    "format_tables",
    "judge",
    "match_events",
    "poisson_upper95",
]
