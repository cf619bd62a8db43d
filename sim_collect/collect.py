"""Collect episodes in parallel processes into a folder of MCAP files with a manifest.

Each episode is simulated and written by a worker (a local process or a Ray task) to
`<name>.mcap` (the MCAP writer writes a temporary file and renames it). `manifest.json` lists
every file with its scenario, seed, surface, events and sha256. The whole folder is built beside
the target and renamed into place, so a folder with a manifest is complete. Episode names are
`<scenario>_s<seed>`. Ctrl-C keeps the episodes finished so far in `<name>.interrupted`, whose
manifest says `"interrupted": true`.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import forcewatch
from export.runtime.detection import Detector
from forcewatch.base.files import atomic_write_json, replace_dir, sha256_file, staging_dir
from pipeline.executor import Executor, LocalExecutor
from sim_collect.errors import SimError

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = 1
DETECTORS: tuple[str, ...] = ("none", "limit")
WORKER_PRELOAD = ("sim_collect.runner", "sim_collect.mcap_writer")
"""Modules the local forkserver imports once, so each worker starts with MuJoCo loaded."""


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to collect: scenario, seed, duration [s] and detector (DETECTORS)."""

    scenario: str
    seed: int
    duration_s: float
    detector: str = "none"

    @property
    def name(self) -> str:
        """File stem of the episode."""
        return f"{self.scenario}_s{self.seed}"


def make_detector(name: str) -> Detector | None:
    """The detector an episode runs with: "none" (stiff, for training data) or "limit"."""
    if name == "none":
        return None
    if name == "limit":
        from sim_collect.limit_detector import ForceLimitDetector

        return ForceLimitDetector()
    raise SimError(f"detector {name!r} is unknown (have: {', '.join(DETECTORS)})")


def collect_one(job: EpisodeJob, out_dir: str) -> dict[str, Any]:
    """Simulate `job`, write its MCAP into out_dir; return its manifest entry (worker side)."""
    # Imported here: workers import mujoco, the parent need not before it forks them.
    from sim_collect.mcap_writer import write_episode_mcap
    from sim_collect.runner import run_episode

    t0 = time.perf_counter()
    episode = run_episode(
        job.scenario, job.seed, job.duration_s, detector=make_detector(job.detector)
    )
    sim_s = time.perf_counter() - t0
    path = Path(out_dir) / f"{job.name}.mcap"
    write_episode_mcap(path, episode)
    meta = episode.metadata
    return {
        "file": path.name,
        "scenario": job.scenario,
        "seed": job.seed,
        "surface": meta["surface"],
        "duration_s": job.duration_s,
        "samples": len(episode),
        "rate_hz": meta["rate_hz"],
        "events": [e.to_json() for e in episode.events],
        "friction": meta["spec"]["surface"]["friction"],
        "detector": job.detector,
        "sha256": sha256_file(path),
        "bytes": path.stat().st_size,
        "real_time_factor": job.duration_s / sim_s if sim_s > 0 else None,
    }


def write_manifest(out_dir: Path, entries: list[dict[str, Any]], info: dict[str, Any]) -> Path:
    """Write manifest.json atomically (temporary name, then rename)."""
    manifest = {
        "format_version": MANIFEST_FORMAT,
        "generator": f"forcewatch {forcewatch.__version__} sim_collect",
        **info,
        "episodes": sorted(entries, key=lambda e: str(e["file"])),
    }
    final = out_dir / MANIFEST_NAME
    atomic_write_json(final, manifest)
    return final


class CollectInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a collection; the finished episodes were kept in `folder`."""

    def __init__(self, kept: int, requested: int, folder: Path) -> None:
        super().__init__(f"kept {kept} of {requested} episodes in {folder}")
        self.kept, self.requested, self.folder = kept, requested, folder


def interrupted_dir(out_dir: Path) -> Path:
    """Where an interrupted collection into out_dir keeps its finished episodes."""
    return out_dir.with_name(f"{out_dir.name}.interrupted")


def collect(
    jobs: Sequence[EpisodeJob],
    out_dir: Path,
    *,
    workers: int = 1,
    info: dict[str, Any] | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    executor: Executor | None = None,
) -> Path:
    """Collect `jobs` into out_dir with `workers` processes (or `executor`, e.g. a
    RayExecutor, which must see out_dir's parent); return the manifest's path.

    Episodes go to a staging folder (`forcewatch.base.files.staging_dir`) that replaces out_dir
    only when every
    episode and the manifest are written, so out_dir never mixes old and new episodes and a killed
    run leaves the previous collection intact. A non-empty out_dir without a manifest is not
    replaced (SimError). A failed episode aborts the collection with a SimError naming it.
    Ctrl-C stops the workers (local processes or Ray tasks) at once; the finished episodes and
    a manifest listing them (`"interrupted": true`) go to `<name>.interrupted` and
    CollectInterrupted says how many.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not (out_dir / MANIFEST_NAME).is_file():
        raise SimError(
            f"{out_dir}: exists, is not empty and has no {MANIFEST_NAME}; refusing to replace it"
        )
    partial = staging_dir(out_dir)
    entries: list[dict[str, Any]] = []

    def finished(entry: dict[str, Any]) -> None:
        entries.append(entry)
        if on_done is not None:
            on_done(entry)

    def done(_: int, tagged: tuple[str, dict[str, Any] | None, str | None]) -> None:
        name, entry, error = tagged
        if error is not None:
            raise SimError(f"episode {name}: {error}")
        assert entry is not None
        finished(entry)

    runner = executor if executor is not None else LocalExecutor(workers)
    try:
        runner.map_unordered(
            _collect_tagged,
            [(job, str(partial)) for job in jobs],
            done,
            label=lambda args: f"collect {args[0].name}",
            preload=WORKER_PRELOAD,
        )
        write_manifest(partial, entries, info or {})
    except KeyboardInterrupt:
        kept = _keep_finished(
            partial, interrupted_dir(out_dir), entries, {**(info or {}), "requested": len(jobs)}
        )
        raise CollectInterrupted(len(entries), len(jobs), kept) from None
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    replace_dir(partial, out_dir)
    return out_dir / MANIFEST_NAME


def _collect_tagged(
    args: tuple[EpisodeJob, str],
) -> tuple[str, dict[str, Any] | None, str | None]:
    """collect_one in a worker: (name, entry, None), or (name, None, message) on a SimError."""
    job, out_dir = args
    try:
        return job.name, collect_one(job, out_dir), None
    except SimError as exc:
        return job.name, None, str(exc)


def _keep_finished(
    partial: Path, kept: Path, entries: list[dict[str, Any]], info: dict[str, Any]
) -> Path:
    """Move the finished episodes of an interrupted run, with their manifest, beside out_dir."""
    names = {str(e["file"]) for e in entries}
    for path in partial.iterdir():
        if path.name not in names:  # half-written episodes of stopped workers
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
    write_manifest(partial, entries, {**info, "interrupted": True})
    replace_dir(partial, kept)
    return kept
