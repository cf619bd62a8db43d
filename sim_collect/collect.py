"""Collect episodes in parallel processes into a folder of MCAP files with a manifest.

Each episode is simulated and written by a worker process to `<name>.mcap` (the MCAP writer
writes a temporary file and renames it). `manifest.json` lists every file with its scenario, seed,
surface, events and sha256. The whole folder is built beside the target and renamed into place,
so a folder with a manifest is complete. Episode names are `<scenario>_s<seed>`.
"""

from __future__ import annotations

import multiprocessing
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import forcewatch
from forcewatch.files import atomic_write_json, replace_dir, sha256_file
from sim_collect.detection import Detector
from sim_collect.errors import SimError

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = 1
DETECTORS: tuple[str, ...] = ("none", "limit")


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


def collect(
    jobs: Sequence[EpisodeJob],
    out_dir: Path,
    *,
    workers: int = 1,
    info: dict[str, Any] | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> Path:
    """Collect `jobs` into out_dir with `workers` processes; return the manifest's path.

    Episodes go to a sibling folder `.<name>.partial` that replaces out_dir only when every
    episode and the manifest are written, so out_dir never mixes old and new episodes and a killed
    run leaves the previous collection intact. A non-empty out_dir without a manifest is not
    replaced (SimError). A failed episode aborts the collection with a SimError naming it.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not (out_dir / MANIFEST_NAME).is_file():
        raise SimError(
            f"{out_dir}: exists, is not empty and has no {MANIFEST_NAME}; refusing to replace it"
        )
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    partial = out_dir.parent / f".{out_dir.name}.partial"
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir()
    entries: list[dict[str, Any]] = []
    try:
        if workers <= 1:
            for job in jobs:
                entry = _run_job(job, partial)
                entries.append(entry)
                if on_done is not None:
                    on_done(entry)
        else:
            # forkserver: workers fork from a clean server process, never from a parent that may
            # hold threads (torch, BLAS) whose locks a plain fork would copy.
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(["sim_collect.runner", "sim_collect.mcap_writer"])
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                pending: dict[Future[dict[str, Any]], EpisodeJob] = {
                    pool.submit(collect_one, job, str(partial)): job for job in jobs
                }
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        job = pending.pop(fut)
                        try:
                            entry = fut.result()
                        except SimError as exc:
                            for other in pending:
                                other.cancel()
                            raise SimError(f"episode {job.name}: {exc}") from exc
                        entries.append(entry)
                        if on_done is not None:
                            on_done(entry)
        write_manifest(partial, entries, info or {})
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    replace_dir(partial, out_dir)
    return out_dir / MANIFEST_NAME


def _run_job(job: EpisodeJob, out_dir: Path) -> dict[str, Any]:
    try:
        return collect_one(job, str(out_dir))
    except SimError as exc:
        raise SimError(f"episode {job.name}: {exc}") from exc
