"""Throughput of collect and dataset on the local process pool and on a local Ray instance.

Both executors get the same CPU count (`--cpus`, default: this machine's cores). For each one:
a warm-up collect of one 1 s episode per CPU (workers start and import MuJoCo and the pipeline),
then `--repeats` timed runs of `collect` (`--episodes` flat episodes of `--duration` s, seeds
from 9 100 000) and of `dataset` (datasets/sim.yaml on those episodes, a fresh cache every run,
so every source is ingested). Ray's fixed start-up (ray.init, then its warm-up) is printed on
its own line; the table compares the best timed run of each, past start-up. Target: Ray at
most 15 % slower than the local pool (ray/local <= 1.15).

Run: `.venv/bin/python tests/bench/bench_executor.py [--cpus N] [--episodes N] [--duration S]
[--repeats N]` (or `forcewatch bench executor`; needs the ray extra: pip install '.[ray]').
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

if TYPE_CHECKING:
    from pipeline.executor import Executor

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
# Ray's workers import this checkout too (they inherit the environment of the instance).
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
)

FRESH_SEED = 9_100_000


def timed_collect(
    executor: Executor, out: Path, episodes: int, duration: float, seed: int
) -> float:
    """Seconds to collect `episodes` flat episodes of `duration` s into out with `executor`."""
    from sim_collect.collect import EpisodeJob, collect

    jobs = [EpisodeJob("flat", seed + i, duration) for i in range(episodes)]
    t0 = time.perf_counter()
    collect(jobs, out, executor=executor)
    return time.perf_counter() - t0


def timed_dataset(executor: Executor, episodes: Path, work: Path) -> float:
    """Seconds to build datasets/sim.yaml on `episodes` with `executor`, from an empty cache."""
    from pipeline.build import build_dataset

    data = yaml.safe_load((ROOT / "datasets" / "sim.yaml").read_text())
    data["sources"] = [str(episodes / "*.mcap")]
    recipe = work / "sim.yaml"
    recipe.write_text(yaml.safe_dump(data))
    shutil.rmtree(work / "cache", ignore_errors=True)
    t0 = time.perf_counter()
    build_dataset(recipe, work / "ds", cache_dir=work / "cache", executor=executor)
    return time.perf_counter() - t0


def measure(
    name: str, cpus: int, args: argparse.Namespace, work: Path
) -> tuple[dict[str, float], dict[str, float]]:
    """(start-up figures, best timed seconds per stage) of one executor."""
    from pipeline.executor import make_executor

    t0 = time.perf_counter()
    executor = make_executor(name, cpus)
    startup = {"init_s": time.perf_counter() - t0}
    try:
        startup["warm_s"] = timed_collect(executor, work / "warm", cpus, 1.0, FRESH_SEED - cpus)
        best = {"collect": float("inf"), "dataset": float("inf")}
        for r in range(args.repeats):
            episodes = work / f"episodes{r}"
            seconds = timed_collect(executor, episodes, args.episodes, args.duration, FRESH_SEED)
            ingest = timed_dataset(executor, episodes, work)
            best["collect"] = min(best["collect"], seconds)
            best["dataset"] = min(best["dataset"], ingest)
            print(f"  {name} run {r + 1}: collect {seconds:6.2f} s, dataset {ingest:6.2f} s")
    finally:
        executor.close()
    return startup, best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpus", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--episodes", type=int, default=0, help="default: 4 per CPU")
    parser.add_argument("--duration", type=float, default=4.0, help="episode length [s]")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    args.episodes = args.episodes or 4 * args.cpus
    if os.environ.get("RAY_ADDRESS"):
        sys.exit("bench_executor: unset RAY_ADDRESS; it compares a local Ray instance")
    results = {}
    with tempfile.TemporaryDirectory(prefix="fw-bench-executor-", dir="/tmp") as tmp:
        for name in ("local", "ray"):
            work = Path(tmp) / name
            work.mkdir()
            results[name] = measure(name, args.cpus, args, work)
    (_, local), (ray_start, ray) = results["local"], results["ray"]
    local_start = results["local"][0]
    print(
        f"executor bench: {args.cpus} CPUs each; collect {args.episodes} flat episodes of "
        f"{args.duration:g} s, dataset (sim.yaml) on them; best of {args.repeats} runs"
    )
    print(
        f"fixed start-up: ray {ray_start['init_s']:.2f} s ray.init + {ray_start['warm_s']:.2f} s "
        f"first tasks ({args.cpus} x 1 s episodes) = "
        f"{ray_start['init_s'] + ray_start['warm_s']:.2f} s; local pool "
        f"{local_start['warm_s']:.2f} s for the same first tasks"
    )
    print(f"{'stage':<8} {'local [s]':>10} {'ray [s]':>9} {'local /s':>9} {'ray /s':>8}  ray/local")
    for stage, unit in (("collect", "episodes"), ("dataset", "sources")):
        n = args.episodes
        ratio = ray[stage] / local[stage]
        verdict = "ok" if ratio <= 1.15 else "over the 1.15 target"
        print(
            f"{stage:<8} {local[stage]:>10.2f} {ray[stage]:>9.2f} {n / local[stage]:>9.2f} "
            f"{n / ray[stage]:>8.2f}  {ratio:.3f} ({unit}/s; {verdict})"
        )


if __name__ == "__main__":
    main()
