"""Benchmark of the dataset stage: peak RSS of streaming ingest at two file sizes, windows/s.

1. Peak RSS while ingesting synthetic MCAPs of two sizes (default 0.25 and 1 GB, 1 kHz wrench,
   twist and pose, written into a temporary folder under /tmp and deleted afterwards) with
   datasets/sim.yaml (without its controller-state extras). Each
   ingest runs in its own subprocess, beside a baseline subprocess that imports the same modules
   and ingests a 2 MB file, so the figures compare side by side. Target: <= 300 MB and no growth
   with size.
2. Windows/s of the dataset reader: mini-batches of 256 random windows (`WindowSplit.batch`,
   what a trainer does) and whole-split strided views (`windows()`), from one dataset.

Run: `.venv/bin/python tests/bench/bench_dataset.py [--sizes-gb 0.25,1.0]` (or `make bench`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def peak_rss_mb() -> float:
    """This process's peak resident memory in MB.

    VmHWM of /proc/self/status, which exec resets; ru_maxrss keeps the forking parent's peak
    on Linux, so a child of a big parent would report the parent's figure.
    """
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def ingest_child(path: str) -> None:
    """Subprocess body: ingest one MCAP with datasets/sim.yaml, print JSON figures."""
    from pipeline.ingest import ingest_file
    from pipeline.recipe import load_recipe

    # wrench, twist and pose at 1 kHz (the controller-state extras would only add messages)
    recipe = dataclasses.replace(load_recipe(ROOT / "datasets" / "sim.yaml"), extras={})
    t0 = time.perf_counter()
    result = ingest_file(path, recipe)
    seconds = time.perf_counter() - t0
    peak_mb = peak_rss_mb()
    samples = result.quality["totals"]["samples_read"]
    print(
        json.dumps(
            {
                "peak_rss_mb": peak_mb,
                "seconds": seconds,
                "messages": samples,
                "grid_samples": sum(len(s) for s in result.segments),
            }
        )
    )


def run_child(path: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--ingest", str(path)],
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def bench_rss(sizes_gb: list[float]) -> None:
    from tests.synthetic.writers import write_large_mcap

    with tempfile.TemporaryDirectory(prefix="fw-bench-dataset-", dir="/tmp") as tmp:
        rows = []
        for gb in [0.002, *sizes_gb]:
            path = Path(tmp) / f"large-{gb:g}GB.mcap"
            t0 = time.perf_counter()
            write_large_mcap(path, int(gb * 1e9))
            size = path.stat().st_size
            wrote = time.perf_counter() - t0
            fig = run_child(path)
            path.unlink()
            rows.append((gb, size, wrote, fig))
            print(
                f"ingest {size / 1e9:6.3f} GB ({fig['messages']:.0f} messages, written in "
                f"{wrote:.0f} s): peak RSS {fig['peak_rss_mb']:6.1f} MB, "
                f"{fig['seconds']:6.1f} s, {fig['messages'] / fig['seconds']:,.0f} messages/s, "
                f"{fig['grid_samples']:.0f} samples at 100 Hz",
                flush=True,
            )
        base = rows[0][3]["peak_rss_mb"]
        small, large = rows[1], rows[-1]
        print(
            f"peak RSS: baseline (2 MB file) {base:.1f} MB; "
            f"{small[1] / 1e9:.2f} GB -> {small[3]['peak_rss_mb']:.1f} MB; "
            f"{large[1] / 1e9:.2f} GB -> {large[3]['peak_rss_mb']:.1f} MB; "
            f"ratio large/small {large[3]['peak_rss_mb'] / small[3]['peak_rss_mb']:.2f} "
            f"for {large[1] / small[1]:.1f}x the bytes (target <= 300 MB, ratio ~1)"
        )


def bench_windows() -> None:
    import numpy as np

    from pipeline.window_dataset import WindowDataset, write_window_dataset
    from tests.synthetic.generator import make_episode

    with tempfile.TemporaryDirectory(prefix="fw-bench-windows-", dir="/tmp") as tmp:
        episodes = [make_episode(seed, 120.0, rate_hz=100.0) for seed in range(10)]
        for i, ep in enumerate(episodes):
            ep.metadata["name"] = f"ep{i}"
        write_window_dataset(Path(tmp) / "ds", {"train": episodes}, provenance={})
        split = WindowDataset.open(Path(tmp) / "ds").split("train")
        n = len(split)
        rng = np.random.default_rng(0)
        batch, total = 256, 0
        t0 = time.perf_counter()
        while total < 200_000:
            v, f = split.batch(rng.integers(0, n, batch))
            total += v.shape[0]
        random_ws = total / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        reps, checksum = 0, 0.0
        while time.perf_counter() - t0 < 1.0:
            v, f = split.windows()
            for s in range(0, n, batch):  # touch every window of the view
                checksum += float(v[s : s + batch, -1, 0].sum() + f[s : s + batch, -1, 2].sum())
            reps += 1
        view_ws = reps * n / (time.perf_counter() - t0)
        print(
            f"dataset reader: {n} windows (L=20, 6 -> 3 channels); random batches of {batch}: "
            f"{random_ws:,.0f} windows/s; sequential strided view: {view_ws:,.0f} windows/s "
            f"(ratio view/random {view_ws / random_ws:.1f})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ingest", help=argparse.SUPPRESS)
    parser.add_argument(
        "--sizes-gb",
        default="0.25,1.0",
        help="comma-separated MCAP sizes in GB for the RSS measurement",
    )
    parser.add_argument("--skip-rss", action="store_true", help="only measure windows/s")
    args = parser.parse_args()
    if args.ingest:
        ingest_child(args.ingest)
        return
    if not args.skip_rss:
        bench_rss([float(s) for s in args.sizes_gb.split(",")])
    bench_windows()


if __name__ == "__main__":
    main()
