"""Build a window dataset from a recipe: ingest files in parallel, reuse the cache, split, write.

Each source file is ingested (one task of a pipeline.executor: a local worker process when jobs > 1,
or a Ray task) into canonical episode Parquet files under the cache folder, keyed by sha256(ingest
version, recipe.ingest_hash, source sha256): a re-run with unchanged inputs only re-hashes the
sources. Ingest streams (`ingest_to_canonical`: spilled 100 Hz streams, segments written in blocks),
so its memory is flat in the file's size. A cache entry is written into a temporary folder and
renamed, and the dataset itself is written by `write_window_dataset` (temporary folder + rename), so
a killed run leaves neither a complete-looking cache entry nor a complete-looking dataset.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import math
import os
import platform
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical import read_canonical
from pipeline.episode import EpisodeLog
from pipeline.executor import Executor, LocalExecutor
from pipeline.ingest import (
    INGEST_VERSION,
    episode_sha256,
    ingest_to_canonical,
    min_segment_samples,
)
from pipeline.recipe import Recipe, find_repo_root, load_recipe
from pipeline.window_dataset import write_window_dataset

RESULT_FILE = "result.json"
SPLITS = ("train", "val", "test")
LIBRARIES = (
    "numpy",
    "pandas",
    "pyarrow",
    "mcap",
    "mcap-ros1-support",
    "mcap-ros2-support",
    "rosbags",
    "PyYAML",
    "forcewatch",
)

Progress = Callable[[int, int, str, bool], None]
"""progress(done, total, source name, reused from cache)."""


@dataclass(frozen=True)
class SourceResult:
    """One ingested source: its cache entry and what the manifest records about it."""

    path: str
    sha256: str
    key: str
    cached: bool
    segment_files: tuple[str, ...]
    quality: dict[str, Any]


@dataclass(frozen=True)
class BuildSummary:
    """What `build_dataset` did: the dataset folder and the figures the CLI prints."""

    out: Path
    sources: int
    reused: int
    episodes: dict[str, int]
    windows: dict[str, int]
    quality: dict[str, Any]


def cache_key(recipe: Recipe, sha256: str) -> str:
    """Cache entry name of one source under one recipe."""
    text = f"{INGEST_VERSION}:{recipe.ingest_hash}:{sha256}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def ingest_cached(source: str, recipe: Recipe, cache_dir: str) -> SourceResult:
    """Ingest one source into `cache_dir/<key>/` unless a complete entry is already there."""
    src = Path(source)
    digest = episode_sha256(src, recipe)  # with the episode's other files, if any
    key = cache_key(recipe, digest)
    entry = Path(cache_dir) / key
    result_path = entry / RESULT_FILE
    if result_path.is_file():
        data = json.loads(result_path.read_text())
        return SourceResult(
            source, digest, key, True, tuple(data["segment_files"]), data["quality"]
        )
    entry.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}.tmp-{os.getpid()}-", dir=entry.parent))
    try:
        tmp.chmod(0o755)  # mkdtemp makes 0700; a shared cache is for all to read
        # streamed: spilled 100 Hz streams, segments written in blocks (memory flat in size)
        result = ingest_to_canonical(src, recipe, tmp, sha256=digest)
        files = [f.name for f in result.files]
        data = {
            "source": source,
            "sha256": digest,
            "ingest_version": INGEST_VERSION,
            "ingest_hash": recipe.ingest_hash,
            "segment_files": files,
            "quality": result.quality,
        }
        (tmp / RESULT_FILE).write_text(json.dumps(data, indent=1, sort_keys=True))
        try:
            tmp.rename(entry)
        except OSError:  # another run wrote the same entry meanwhile: same inputs, same result
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return SourceResult(source, digest, key, False, tuple(files), result.quality)


def remove_stale_temps(cache_dir: Path) -> int:
    """Delete temporary cache entries left by killed runs (their process is gone); count them."""
    removed = 0
    for tmp in cache_dir.glob(".*.tmp-*-*"):
        try:
            pid = int(tmp.name.rsplit(".tmp-", 1)[1].split("-", 1)[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
            removed += 1
        except (ValueError, IndexError, PermissionError):
            continue
    return removed


def _ingest_task(args: tuple[str, Recipe, str]) -> SourceResult:
    """ingest_cached of one (source, recipe, cache folder): the body of a worker's task."""
    return ingest_cached(*args)


def _ingest_all(
    sources: Sequence[Path],
    recipe: Recipe,
    cache_dir: Path,
    executor: Executor,
    progress: Progress | None,
) -> list[SourceResult]:
    if cache_dir.is_dir():
        remove_stale_temps(cache_dir)
    results: dict[str, SourceResult] = {}
    total = len(sources)

    def done(_: int, r: SourceResult) -> None:
        results[r.path] = r
        if progress is not None:
            progress(len(results), total, Path(r.path).name, r.cached)

    executor.map_unordered(
        _ingest_task,
        [(str(s), recipe, str(cache_dir)) for s in sources],
        done,
        label=lambda args: f"ingest {Path(args[0]).name}",
    )
    return [results[str(s)] for s in sources]


def _chunk(episode: EpisodeLog, n_per: int, min_len: int) -> list[EpisodeLog]:
    """Cut an episode into pieces of about n_per samples (none shorter than min_len)."""
    n = len(episode)
    pieces = max(1, n // max(n_per, min_len))
    if pieces == 1:
        return [episode]
    out = []
    for j, idx in enumerate(np.array_split(np.arange(n), pieces)):
        a, b = int(idx[0]), int(idx[-1]) + 1
        t = episode.t_ns[a:b]
        end = int(t[-1]) + 1
        out.append(
            EpisodeLog(
                t_ns=t,
                columns={k: v[a:b] for k, v in episode.columns.items()},
                events=[e for e in episode.events if e.end_ns > int(t[0]) and e.start_ns < end],
                metadata={
                    **episode.metadata,
                    "name": f"{episode.metadata['name']}@{j}",
                    "chunk": j,
                },
            )
        )
    return out


def split_counts(n: int, fractions: dict[str, float]) -> dict[str, int]:
    """Episodes per split for n episodes: largest remainder, every asked-for split non-empty
    when there are enough episodes, train first."""
    raw = {k: f * n for k, f in fractions.items()}
    counts = {k: math.floor(v) for k, v in raw.items()}
    left = n - sum(counts.values())
    for k in sorted(raw, key=lambda k: raw[k] - counts[k], reverse=True)[:left]:
        counts[k] += 1
    for k, f in fractions.items():
        if f > 0 and counts[k] == 0:
            donor = max(counts, key=lambda d: counts[d])
            if counts[donor] > 1:
                counts[donor] -= 1
                counts[k] += 1
    return counts


def assign_splits(
    units: list[list[EpisodeLog]], names: list[str], recipe: Recipe
) -> dict[str, list[EpisodeLog]]:
    """Shuffle the split units (a source file, or a chunk) with the recipe's seed and deal them
    out to train/val/test by the recipe's fractions."""
    fractions = {k: v for k, v in recipe.split.fractions().items() if v > 0}
    order = np.argsort(names, kind="stable")
    perm = order[np.random.default_rng(recipe.split.seed).permutation(len(units))]
    counts = split_counts(len(units), fractions)
    out: dict[str, list[EpisodeLog]] = {k: [] for k in fractions}
    i = 0
    for split, c in counts.items():
        for j in perm[i : i + c]:
            out[split].extend(units[int(j)])
        i += c
    return out


def library_versions() -> dict[str, str]:
    """Versions of Python and the libraries that decide the dataset's content."""
    out = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def _sum_quality(results: list[SourceResult]) -> dict[str, Any]:
    keys = ("samples_read", "samples_kept", "duplicates_dropped", "reordered", "gaps_split")
    totals: dict[str, Any] = {k: sum(r.quality["totals"][k] for r in results) for k in keys}
    totals["longest_gap_s"] = max(
        (r.quality["totals"]["longest_gap_s"] for r in results), default=0.0
    )
    counted = (
        "segments",
        "short_segments_dropped",
        "short_segment_samples_dropped",
        "events",
        "events_outside_segments",
        "low_variance_fields",
    )
    for k in counted:
        totals[k] = sum(int(r.quality[k]) for r in results)
    totals["warnings"] = [w for r in results for w in r.quality["warnings"]]
    totals["events_topic_absent"] = sum(bool(r.quality["events_topic_absent"]) for r in results)
    return totals


def _display_path(path: Path, root: Path | None) -> str:
    if root is not None and path.is_relative_to(root):
        return str(path.relative_to(root))
    return str(path)


def build_dataset(
    recipe: Recipe | str | Path,
    out_dir: str | Path,
    *,
    jobs: int = 1,
    cache_dir: str | Path | None = None,
    progress: Progress | None = None,
    repo_root: Path | None = None,
    executor: Executor | None = None,
) -> BuildSummary:
    """Build the window dataset of `recipe` at `out_dir` (replaced atomically).

    Sources are ingested by `executor` (default: a local pool of `jobs` processes), one task
    per file; the tasks write cache entries and return their small SourceResult, and this
    process alone reads the cache and writes the dataset.

    cache_dir defaults to `<out_dir's parent>/.cache/canonical`, outside the dataset folder
    so that replacing the dataset keeps it.
    """
    rec = recipe if isinstance(recipe, Recipe) else load_recipe(recipe)
    out = Path(out_dir)
    root = repo_root if repo_root is not None else find_repo_root(rec.path)
    sources = rec.resolve_sources(root)
    cache = Path(cache_dir) if cache_dir is not None else out.parent / ".cache" / "canonical"
    runner = executor if executor is not None else LocalExecutor(jobs)
    results = _ingest_all(sources, rec, cache, runner, progress)

    min_len = min_segment_samples(rec)
    units: list[list[EpisodeLog]] = []
    names: list[str] = []
    for r in results:
        segments = [read_canonical(cache / r.key / f) for f in r.segment_files]
        if rec.split.chunk_s is None:
            units.append(segments)
            names.append(Path(r.path).name)
            continue
        n_per = round(rec.split.chunk_s * rec.rate_hz)
        for seg in segments:
            for piece in _chunk(seg, n_per, min_len):
                units.append([piece])
                names.append(str(piece.metadata["name"]))
    splits = assign_splits(units, names, rec)
    quality = _sum_quality(results)
    provenance = {
        "tool": "forcewatch dataset",
        "recipe": _display_path(rec.path, root),
        "recipe_name": rec.name,
        "recipe_hash": rec.hash,
        "ingest_hash": rec.ingest_hash,
        "ingest_version": INGEST_VERSION,
        "settings": rec.to_json(),
        "sources": [
            {
                "path": _display_path(Path(r.path), root),
                "sha256": r.sha256,
                "cache_key": r.key,
                "reused": r.cached,
                "segments": len(r.segment_files),
                "quality": r.quality,
            }
            for r in results
        ],
        "quality": quality,
        "split": {
            "seed": rec.split.seed,
            "unit": "file" if rec.split.chunk_s is None else f"chunk of {rec.split.chunk_s:g} s",
            "assignment": {s: [str(e.metadata["name"]) for e in eps] for s, eps in splits.items()},
        },
        "versions": library_versions(),
    }
    write_window_dataset(
        out,
        splits,
        L=rec.window.L,
        stride=rec.window.stride,
        rate_hz=rec.rate_hz,
        provenance=provenance,
        command_names=rec.command,
        warnings=quality["warnings"],
    )
    info = json.loads((out / "info.json").read_text())
    return BuildSummary(
        out=out,
        sources=len(results),
        reused=sum(r.cached for r in results),
        episodes={s: len(v["episodes"]) for s, v in info["splits"].items()},
        windows={s: int(v["windows"]) for s, v in info["splits"].items()},
        quality=quality,
    )


def default_jobs() -> int:
    """Worker processes by default: the machine's cores."""
    return max(1, os.cpu_count() or 1)


__all__ = [
    "BuildSummary",
    "SourceResult",
    "assign_splits",
    "build_dataset",
    "cache_key",
    "default_jobs",
    "ingest_cached",
    "library_versions",
    "remove_stale_temps",
    "split_counts",
]
