"""Calibration from files: episodes in, calibration.json (in the bundle) and plots out.

`calibrate_bundle` reads held-out episodes (MCAP through a dataset recipe at their recorded rate,
or canonical Parquet), scores them with the bundle's runtime, chooses and evaluates the
calibration with `export.calibrate`, writes it into the bundle and draws Fig. 6/7-style plots.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from export.bundle import load_bundle
from export.calibrate import (
    CalibrationSettings,
    ScoredEpisode,
    calibrate_scored,
    command_samples,
    flags_of,
)
from export.errors import CalibrationError
from export.runtime import DetectorRuntime
from export.threshold import Calibration
from pipeline.episode import EpisodeLog
from pipeline.recipe import Recipe

if TYPE_CHECKING:
    from export.evaluate import EpisodeScores

EPISODE_SUFFIXES = (".mcap", ".parquet", ".bag", ".db3", ".csv")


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
    """An episode at the rate the runtime is fed (its recorded 1 kHz by default).

    With cache_dir, the ingested episode is kept there as canonical Parquet named by the
    dataset cache's key (`pipeline.build.cache_key`) and the rate, so calibrating and
    evaluating several bundles on the same files decodes each file once (MCAP decoding at
    1 kHz costs about 1 s per 12 s episode). sha256: the source's, when the caller has it.
    """
    from pipeline.build import cache_key
    from pipeline.ingest import read_episode, source_sha256, write_canonical
    from pipeline.recipe import load_recipe

    if path.suffix == ".parquet":
        return read_episode(path, recipe, rate_hz=None)
    if cache_dir is None:
        return read_episode(path, recipe, rate_hz=rate_hz)
    rec = recipe if isinstance(recipe, Recipe) else load_recipe(recipe)
    key = cache_key(rec, sha256 or source_sha256(path))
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

    from export.runtime import decimate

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
    from export.plots import plot_force_band, plot_scores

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


def calibrate_bundle(
    bundle_dir: Path | str,
    normal: str | Path,
    events: str | Path,
    *,
    recipe: str | Path,
    settings: CalibrationSettings | None = None,
    reports_dir: Path | None = None,
    rate_hz: float | None = 1000.0,
    max_plots: int = 5,
    cache_dir: Path | None = None,
    jobs: int = 1,
    on_done: Callable[[EpisodeScores, int, int], None] | None = None,
) -> tuple[Calibration, list[Path]]:
    """Calibrate a bundle on episode files; return the calibration and the plots written.

    Episodes of `normal` without abnormal events are the normal set; episodes of `events` with
    at least one abnormal event are the event set (the two may name the same folder).
    """
    root = Path(bundle_dir)
    settings = settings or CalibrationSettings()
    info = load_bundle(root)
    runtime = DetectorRuntime(
        root, calibration=Calibration.uncalibrated(info.rate_hz, settings.stale_periods)
    )
    normal_paths, event_paths = resolve_episodes(normal), resolve_episodes(events)
    from export.evaluate import score_files

    unique = list(dict.fromkeys([*normal_paths, *event_paths]))
    results = {
        Path(r.path): r
        for r in score_files(
            root, unique, Path(recipe), rate_hz, jobs, on_done, cache_dir, baselines=False
        )
    }
    scored: dict[Path, ScoredEpisode] = {p: r.bundle for p, r in results.items()}
    normal_set = [scored[p] for p in normal_paths if not scored[p].events]
    event_set = [scored[p] for p in event_paths if scored[p].events]
    if not normal_set:
        raise CalibrationError(
            f"{normal}: none of the {len(normal_paths)} episodes is free of abnormal events"
        )
    provenance = {
        "normal_files": [str(p) for p in normal_paths if not scored[p].events],
        "event_files": [str(p) for p in event_paths if scored[p].events],
        "recipe": str(recipe),
    }
    reflex_normal = [
        results[p].streams["force_rate"].s for p in normal_paths if not scored[p].events
    ]
    contact_normal = contact_drop_normal = None
    if settings.contact_loss is not None:
        from export.contact_loss import COMMAND_Z
        from export.evaluate import episode_contact_statistics

        # The rule reads the commanded force exactly when the runtime is fed it.
        command = COMMAND_Z if COMMAND_Z in info.command_names else None
        template = replace(
            settings.contact_loss, command=command, feed_rate_hz=settings.feed_rate_hz
        )
        settings = replace(settings, contact_loss=template)
        statistics = [
            episode_contact_statistics(results[p], template)
            for p in normal_paths
            if not scored[p].events
        ]
        contact_normal = [run for run, _ in statistics]
        contact_drop_normal = [drop for _, drop in statistics]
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
    )
    plots: list[Path] = []
    if reports_dir is not None:
        # One normal episode, then one episode per event kind, then more events.
        chosen = [p for p in normal_paths if not scored[p].events][:1]
        with_events = [p for p in event_paths if scored[p].events]
        kinds: dict[str, Path] = {}
        for p in with_events:
            kinds.setdefault(scored[p].events[0][0], p)
        rest = [p for p in with_events if p not in kinds.values()]
        chosen += [*kinds.values(), *rest][: max(max_plots - 1, 0)]
        logs = [read_for_runtime(p, recipe, rate_hz, cache_dir) for p in chosen]
        plots = write_plots(
            runtime,
            cal,
            [(log, scored[p]) for log, p in zip(logs, chosen, strict=True)],
            reports_dir,
        )
    return cal, plots
