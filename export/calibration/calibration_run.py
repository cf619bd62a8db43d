"""Calibration from files: episodes in, calibration.json (in the bundle) and plots out.

`calibrate_bundle` reads held-out episodes (any format a dataset recipe reads, or canonical
Parquet) at the rate `feed_rate_for` gives, scores them with the bundle's runtime, chooses and
evaluates the calibration with `export.calibration.calibrate`, writes it into the bundle and draws
Fig. 6/7-style plots.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from export.calibration.calibrate import (
    CalibrationSettings,
    ScoredEpisode,
    calibrate_scored,
    command_samples,
    flags_of,
)
from export.errors import CalibrationError
from export.runtime.bundle import load_bundle
from export.runtime.detector import DetectorRuntime
from export.runtime.threshold import Calibration
from pipeline.episode import EpisodeLog
from pipeline.recipe import Recipe

if TYPE_CHECKING:
    from export.calibration.evaluate import EpisodeScores
    from pipeline.executor import Executor

EPISODE_SUFFIXES = (".mcap", ".parquet", ".bag", ".db3", ".csv")
TABLE_SUFFIXES = (".csv", ".parquet")
MESSAGE_FEED_HZ = 1000.0  # the controller rate a message log (MCAP, bag) is fed at by default


def feed_rate_for(
    path: Path, recipe: Recipe, asked_hz: float | None, bundle_rate_hz: float
) -> float | None:
    """Rate [Hz] an episode file is fed to the runtime at (None: a canonical episode's own).

    asked_hz when given. Otherwise a message log with a measured twist is fed at the
    controller's 1 kHz, as recorded; a table (CSV, Parquet) or a pose-derived velocity at the
    bundle's dataset rate: one sample per period, so the runtime's windows are exactly the
    dataset's (its anti-alias filter, resampling and Savitzky-Golay derivative); a canonical
    Parquet episode at its stored rate.
    """
    from pipeline.ingest import is_canonical

    if asked_hz is not None:
        return asked_hz
    if path.suffix == ".parquet" and is_canonical(path):
        return None
    if path.suffix.lower() in TABLE_SUFFIXES or recipe.velocity_source() == "pose":
        return bundle_rate_hz
    return MESSAGE_FEED_HZ


def resolve_episodes(spec: str | Path) -> list[Path]:
    """Episode files of a folder (its episode files), a glob (absolute or relative), or a file."""
    import glob

    path = Path(spec)
    if path.is_dir():
        found = sorted(p for p in path.iterdir() if p.suffix in EPISODE_SUFFIXES)
    elif path.is_file():
        found = [path]
    else:
        found = sorted(
            Path(p)
            # glob.glob, not Path().glob: Path.glob refuses absolute patterns.
            for p in glob.glob(str(spec), recursive=True)  # noqa: PTH207
            if Path(p).suffix in EPISODE_SUFFIXES
        )
    if not found:
        kinds = ", ".join(f"*{s}" for s in EPISODE_SUFFIXES)
        raise CalibrationError(f"{spec}: no episode files ({kinds}) found")
    return found


def read_for_runtime(
    path: Path,
    recipe: Recipe | str | Path,
    rate_hz: float | None,
    cache_dir: Path | None = None,
    sha256: str | None = None,
) -> EpisodeLog:
    """An episode at the rate the runtime is fed (`feed_rate_for`; None: the recipe's rate, or a
    canonical episode's own, which must equal rate_hz when that is given).

    With cache_dir, the ingested episode is kept there as canonical Parquet named by the
    dataset cache's key (`pipeline.build.cache_key`) and the rate, so calibrating and
    evaluating several bundles on the same files decodes each file once (MCAP decoding at
    1 kHz costs about 1 s per 12 s episode). The key covers the episode's other files (channel
    `file`), so a changed partner file is decoded again. sha256: `pipeline.ingest.episode_sha256`
    of the episode, when the caller has it.
    """
    from pipeline.build import cache_key
    from pipeline.ingest import episode_sha256, is_canonical, read_episode, write_canonical
    from pipeline.recipe import load_recipe

    if path.suffix == ".parquet" and is_canonical(path):
        return read_episode(path, recipe, rate_hz=rate_hz)
    if cache_dir is None:
        return read_episode(path, recipe, rate_hz=rate_hz)
    rec = recipe if isinstance(recipe, Recipe) else load_recipe(recipe)
    key = cache_key(rec, sha256 or episode_sha256(path, rec))
    entry = Path(cache_dir) / f"{key}-{rate_hz or 'recipe'}hz.parquet"
    if entry.is_file():
        return read_episode(entry, rec, rate_hz=None)
    episode = read_episode(path, rec, rate_hz=rate_hz)
    entry.parent.mkdir(parents=True, exist_ok=True)
    write_canonical(entry, episode)
    return episode


def episode_windows(
    runtime: DetectorRuntime, episode: EpisodeLog, name: str = "episode"
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(tick times [s] (K,), period-averaged force (K, D), predicted mean and std of the newest
    step (K, 2, D)) for plots (`episode_outputs`)."""
    t_s, f, out = episode_outputs(runtime, episode, name)
    if t_s.size == 0:
        return t_s, f, np.zeros((0, 2, f.shape[1]))
    pred = np.stack([out["mean"][:, -1, :], out["std"][:, -1, :]], axis=1).astype(np.float64)
    return t_s, f, pred


def episode_outputs(
    runtime: DetectorRuntime, episode: EpisodeLog, name: str = "episode"
) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, NDArray[np.float32]]]:
    """(tick times [s] (K,), period-averaged force (K, D), every graph output per window:
    score (K,), member_scores (K, M), mean and std (K, L, D)).

    Windows are those the runtime scores: the last L period averages at every tick (of the
    command channels too, for a bundle with a command input; CalibrationError if missing).
    """
    from numpy.lib.stride_tricks import sliding_window_view

    from export.runtime.detector import decimate

    t0 = int(episode.t_ns[0])
    stamps, v = decimate(
        episode.t_ns, episode.stack(list(runtime.bundle.input_names)), runtime.period_ns
    )
    _, f = decimate(
        episode.t_ns, episode.stack(list(runtime.bundle.target_names)), runtime.period_ns
    )
    command = command_samples(runtime, episode, name)
    c = None if command is None else decimate(episode.t_ns, command, runtime.period_ns)[1]
    L = runtime.L
    if stamps.shape[0] < L:
        return np.zeros(0), np.zeros((0, f.shape[1])), {}
    vw = np.moveaxis(sliding_window_view(v, L, axis=0), -1, 1)
    fw = np.moveaxis(sliding_window_view(f, L, axis=0), -1, 1)
    cw = None if c is None else np.moveaxis(sliding_window_view(c, L, axis=0), -1, 1)
    out = runtime.score_windows(vw, fw, cw)
    return (stamps[L - 1 :] - t0) / 1e9, f[L - 1 :], out


def write_plots(
    runtime: DetectorRuntime,
    calibration: Calibration,
    episodes: Sequence[tuple[EpisodeLog, ScoredEpisode]],
    reports_dir: Path,
) -> list[Path]:
    """Fig. 6 (force band) and Fig. 7 (score, A, threshold) for each episode given."""
    from export.calibration.plots import plot_force_band, plot_scores

    paths: list[Path] = []
    for log, scored in episodes:
        t_s, force, pred = episode_windows(runtime, log, scored.name)
        if t_s.size == 0:
            continue
        paths.append(
            plot_force_band(
                reports_dir / f"{scored.name}_force.png",
                t_s,
                force,
                pred[:, 0],
                pred[:, 1],
                runtime.bundle.target_names,
                scored.events,
                f"{scored.name}: force with predicted mean ± 3σ",
            )
        )
        a, _ = flags_of(scored, calibration.rule, calibration.threshold)
        paths.append(
            plot_scores(
                reports_dir / f"{scored.name}_score.png",
                scored.tick_s,
                scored.score,
                a,
                calibration.rule.score_reference,
                calibration.threshold,
                scored.events,
                f"{scored.name}: score and abnormal score",
            )
        )
    return paths


def plot_episode_file(
    bundle_dir: Path,
    path: Path,
    recipe: Recipe,
    rate_hz: float | None,
    out: Path,
) -> Path:
    """PNG of one episode file through the bundle (`export.calibration.plots.plot_detection`): force
    with
    the predicted band, the score and, for a calibrated bundle, A with the threshold."""
    from export.calibration.plots import plot_detection
    from export.runtime.threshold import integrate
    from pipeline.schema import is_abnormal_event

    info = load_bundle(bundle_dir)
    cal = Calibration.load(info.calibration_path) if info.is_calibrated else None
    runtime = DetectorRuntime(bundle_dir, calibration=cal or Calibration.uncalibrated(info.rate_hz))
    log = read_for_runtime(path, recipe, feed_rate_for(path, recipe, rate_hz, info.rate_hz))
    t_s, force, pred = episode_windows(runtime, log, path.stem)
    if t_s.size == 0:
        raise CalibrationError(
            f"{path}: shorter than one window ({runtime.L} periods at {info.rate_hz:g} Hz)"
        )
    _, _, outputs = episode_outputs(runtime, log, path.stem)
    score = outputs["score"].astype(np.float64)
    t0 = int(log.t_ns[0])
    events = [
        (e.kind, (e.start_ns - t0) / 1e9, (e.end_ns - t0) / 1e9)
        for e in log.events
        if is_abnormal_event(e.kind)
    ]
    a = None if cal is None else integrate(score, cal.rule)
    state = "" if cal is not None else " (uncalibrated: no threshold)"
    return plot_detection(
        out,
        t_s,
        force,
        pred,
        runtime.bundle.target_names,
        score,
        a,
        None if cal is None else cal.rule.score_reference,
        None if cal is None else cal.threshold,
        events,
        f"{path.name} through {Path(bundle_dir).name}{state}",
    )


def _resolve_all(specs: str | Path | Sequence[str | Path]) -> list[Path]:
    """Episode files of one spec or several (`resolve_episodes`), in order, without repeats."""
    items = [specs] if isinstance(specs, (str, Path)) else list(specs)
    return list(dict.fromkeys(p for spec in items for p in resolve_episodes(spec)))


def _common_feed_rate(results: Sequence[EpisodeScores], settings: CalibrationSettings) -> float:
    """The one rate the normal episodes were fed at, which the reflex and the contact-loss rule
    count their samples in; CalibrationError naming the rates when they need one and differ."""
    rates = sorted({r.feed_rate_hz for r in results})
    if len(rates) > 1 and (settings.reflex or settings.contact_loss is not None):
        listed = ", ".join(f"{r:g}" for r in rates)
        raise CalibrationError(
            f"the normal episodes are fed at different rates ({listed} Hz); the reflex and "
            "the contact-loss rule count samples at one: pass --rate-hz"
        )
    return rates[0] if rates else settings.feed_rate_hz


def calibrate_bundle(
    bundle_dir: Path | str,
    normal: str | Path | Sequence[str | Path],
    events: str | Path | Sequence[str | Path] | None = None,
    *,
    recipe: str | Path,
    settings: CalibrationSettings | None = None,
    reports_dir: Path | None = None,
    rate_hz: float | None = None,
    max_plots: int = 5,
    cache_dir: Path | None = None,
    jobs: int = 1,
    on_done: Callable[[EpisodeScores, int, int], None] | None = None,
    allow_few_normal: bool = False,
    executor: Executor | None = None,
) -> tuple[Calibration, list[Path], list[str]]:
    """Calibrate a bundle on episode files; return the calibration, the plots and warnings.

    Episodes of `normal` without abnormal events are the normal set; episodes of `events` with
    at least one abnormal event are the event set (the two may name the same folder; without
    events only false alarms are measured). Each file is fed at `feed_rate_for`'s rate (rate_hz
    when given). Fewer than MIN_NORMAL_EPISODES normal episodes is an error unless
    allow_few_normal; a false-alarm bound short of the target, and calibration files that were
    training sources (`export.runtime.provenance`), are warnings. Files are scored in `jobs` local
    processes, or on `executor` when given.
    """
    from export.calibration.calibrate import (
        MIN_NORMAL_EPISODES,
        choose_calibration,
        normal_shortfall,
    )
    from export.calibration.evaluate import score_files
    from export.runtime.provenance import training_overlap
    from pipeline.recipe import load_recipe

    root = Path(bundle_dir)
    settings = settings or CalibrationSettings()
    info = load_bundle(root)
    rec = load_recipe(recipe)
    runtime = DetectorRuntime(
        root, calibration=Calibration.uncalibrated(info.rate_hz, settings.stale_periods)
    )
    normal_paths = _resolve_all(normal)
    event_paths = [] if events is None else _resolve_all(events)
    unique = list(dict.fromkeys([*normal_paths, *event_paths]))
    results = {
        Path(r.path): r
        for r in score_files(
            root,
            unique,
            Path(recipe),
            rate_hz,
            jobs,
            on_done,
            cache_dir,
            baselines=False,
            executor=executor,
        )
    }
    scored: dict[Path, ScoredEpisode] = {p: r.bundle for p, r in results.items()}
    normal_free = [p for p in normal_paths if not scored[p].events]
    normal_set = [scored[p] for p in normal_free]
    event_set = [scored[p] for p in event_paths if scored[p].events]
    if not normal_set:
        raise CalibrationError(
            f"{normal}: none of the {len(normal_paths)} episodes is free of abnormal events"
        )
    if event_paths and not event_set:
        raise CalibrationError(
            f"{events}: none of the {len(event_paths)} episodes holds an abnormal event "
            "(leave --events out to calibrate on normal episodes only)"
        )
    settings = replace(
        settings, feed_rate_hz=_common_feed_rate([results[p] for p in normal_free], settings)
    )
    warnings: list[str] = []
    shortfall = normal_shortfall(choose_calibration(normal_set, info.rate_hz, settings).method)
    if shortfall is not None:
        if len(normal_set) < MIN_NORMAL_EPISODES and not allow_few_normal:
            raise CalibrationError(
                f"{shortfall}; fewer than {MIN_NORMAL_EPISODES} normal episodes give no "
                "usable guarantee (--allow-few-normal calibrates on them anyway)"
            )
        warnings.append(shortfall)
    overlap = training_overlap(info, [(str(p), results[p].sha256) for p in unique])
    for o in overlap:
        warnings.append(
            f"{o.path} is a source of {o.member}'s dataset {o.dataset} "
            f"({', '.join(o.splits)}): calibrate on recordings the model never saw"
        )
    provenance: dict[str, Any] = {
        "normal_files": [str(p) for p in normal_free],
        "event_files": [str(p) for p in event_paths if scored[p].events],
        "recipe": str(recipe),
    }
    if overlap:
        provenance["training_overlap"] = sorted({o.path for o in overlap})
    reflex_normal = [results[p].streams["force_rate"].s for p in normal_free]

    def normal_stream(key: str, needs: str) -> list[NDArray[np.float64]]:
        """Every normal episode's `key` stream; CalibrationError naming the first one without."""
        lacking = [p for p in normal_free if key not in results[p].streams]
        if lacking:
            raise CalibrationError(f"{lacking[0]}: {needs}")
        return [results[p].streams[key].s for p in normal_free]

    cone_normal = cone_motion_normal = cone_cop_normal = None
    if settings.reflex_cone:
        cone_normal = normal_stream(
            "friction_cone", "the friction cone needs force.x, force.y and force.z (--reflex-cone)"
        )
    if settings.reflex_cone_motion:
        cone_motion_normal = normal_stream(
            "cone_motion",
            "the friction cone's motion part needs force.x/y/z and lin_vel.x/y "
            "(--reflex-cone-motion)",
        )
    if settings.reflex_cone_cop:
        cone_cop_normal = normal_stream(
            "cone_cop",
            "the friction cone's centre-of-pressure part needs force.z and torque.x/y "
            "(--reflex-cone-cop)",
        )
    contact_normal = contact_drop_normal = contact_xdrop_normal = None
    if settings.contact_loss is not None:
        from export.calibration.evaluate import episode_contact_statistics, episode_gate_levels
        from export.runtime.contact_loss import COMMAND_Z

        # The rule reads the commanded force exactly when the runtime is fed it.
        command = COMMAND_Z if COMMAND_Z in info.command_names else None
        template = replace(
            settings.contact_loss, command=command, feed_rate_hz=settings.feed_rate_hz
        )
        if template.gate is not None:
            offset, floor = episode_gate_levels([results[p] for p in normal_free], template)
            template = replace(template, gate_offset=offset)
            if floor is not None:
                template = replace(template, gate_floor=floor)
        settings = replace(settings, contact_loss=template)
        statistics = [episode_contact_statistics(results[p], template) for p in normal_free]
        contact_normal = [run for run, _, _ in statistics]
        contact_drop_normal = [drop for _, drop, _ in statistics]
        contact_xdrop_normal = [xdrop for _, _, xdrop in statistics]
    cal = calibrate_scored(
        root,
        info.rate_hz,
        normal_set,
        event_set,
        settings,
        provenance,
        reflex_normal,
        contact_normal,
        contact_drop_normal,
        contact_xdrop_normal,
        cone_normal,
        cone_motion_normal,
        cone_cop_normal,
    )
    plots: list[Path] = []
    if reports_dir is not None:
        # One normal episode, then one episode per event kind, then more events.
        chosen = normal_free[:1]
        with_events = [p for p in event_paths if scored[p].events]
        kinds: dict[str, Path] = {}
        for p in with_events:
            kinds.setdefault(scored[p].events[0][0], p)
        rest = [p for p in with_events if p not in kinds.values()]
        chosen += [*kinds.values(), *rest][: max(max_plots - 1, 0)]
        logs = [
            read_for_runtime(p, rec, feed_rate_for(p, rec, rate_hz, info.rate_hz), cache_dir)
            for p in chosen
        ]
        plots = write_plots(
            runtime,
            cal,
            [(log, scored[p]) for log, p in zip(logs, chosen, strict=True)],
            reports_dir,
        )
    return cal, plots, warnings
