"""Benchmark of the dataset stage: peak RSS of streaming ingest at two file sizes, windows/s.

1. Peak RSS while ingesting synthetic MCAPs of two sizes (default 0.25 and 1 GB, 1 kHz wrench,
   twist and pose, written into a temporary folder under /tmp and deleted afterwards) with
   datasets/sim.yaml (without its controller-state extras) the way `forcewatch dataset` does:
   `ingest_to_canonical` (spilled 100 Hz streams, canonical Parquet written in blocks). With
   `--in-memory` each size is also ingested by `ingest_file` (segments held in memory), side by
   side. Each ingest runs in its own subprocess, beside a baseline subprocess that imports the
   same modules and ingests a 2 MB file. Target: <= 300 MB and no growth with size.
2. Windows/s of the dataset reader: mini-batches of 256 random windows (`WindowSplit.batch`,
   what a trainer does) and whole-split strided views (`windows()`), from one dataset.

Run: `.venv/bin/python tests/bench/bench_dataset.py [--sizes-gb 0.25,1.0] [--in-memory]`
(or `make bench`).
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


def ingest_child(path: str, how: str) -> None:
    """Subprocess body: ingest one MCAP with datasets/sim.yaml, print JSON figures.

    how: "streamed" (`ingest_to_canonical` into a temporary folder) or "in-memory"
    (`ingest_file`).
    """
    from pipeline.ingest import ingest_file, ingest_to_canonical
    from pipeline.recipe import load_recipe

    # wrench, twist and pose at 1 kHz (the controller-state extras would only add messages)
    recipe = dataclasses.replace(load_recipe(ROOT / "datasets" / "sim.yaml"), extras={})
    with tempfile.TemporaryDirectory(prefix="fw-bench-canonical-", dir="/tmp") as out:
        t0 = time.perf_counter()
        if how == "streamed":
            result = ingest_to_canonical(path, recipe, out)
        else:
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
                "grid_samples": result.quality["grid_samples"],
            }
        )
    )


def run_child(path: Path, how: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--ingest", str(path), "--how", how],
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def bench_rss(sizes_gb: list[float], in_memory: bool) -> None:
    from tests.synthetic.writers import write_large_mcap

    hows = ["streamed", "in-memory"] if in_memory else ["streamed"]
    with tempfile.TemporaryDirectory(prefix="fw-bench-dataset-", dir="/tmp") as tmp:
        rows: dict[str, list[tuple[float, int, dict[str, float]]]] = {h: [] for h in hows}
        for gb in [0.002, *sizes_gb]:
            path = Path(tmp) / f"large-{gb:g}GB.mcap"
            t0 = time.perf_counter()
            write_large_mcap(path, int(gb * 1e9))
            size = path.stat().st_size
            wrote = time.perf_counter() - t0
            for how in hows:
                fig = run_child(path, how)
                rows[how].append((gb, size, fig))
                print(
                    f"ingest {how:9s} {size / 1e9:6.3f} GB ({fig['messages']:.0f} messages, "
                    f"written in {wrote:.0f} s): peak RSS {fig['peak_rss_mb']:6.1f} MB, "
                    f"{fig['seconds']:6.1f} s, {fig['messages'] / fig['seconds']:,.0f} "
                    f"messages/s, {fig['grid_samples']:.0f} samples at 100 Hz",
                    flush=True,
                )
            path.unlink()
        for how in hows:
            base = rows[how][0][2]["peak_rss_mb"]
            small, large = rows[how][1], rows[how][-1]
            slope = (large[2]["peak_rss_mb"] - small[2]["peak_rss_mb"]) / max(
                (large[1] - small[1]) / 1e9, 1e-9
            )
            print(
                f"peak RSS {how}: baseline (2 MB file) {base:.1f} MB; "
                f"{small[1] / 1e9:.2f} GB -> {small[2]['peak_rss_mb']:.1f} MB; "
                f"{large[1] / 1e9:.2f} GB -> {large[2]['peak_rss_mb']:.1f} MB; "
                f"ratio large/small {large[2]['peak_rss_mb'] / small[2]['peak_rss_mb']:.2f} "
                f"for {large[1] / small[1]:.1f}x the bytes, {slope:+.1f} MB per GB "
                "(target <= 300 MB, ratio ~1)"
            )
        if in_memory:
            s, m = rows["streamed"][-1][2], rows["in-memory"][-1][2]
            print(
                f"largest file: streamed/in-memory peak RSS "
                f"{s['peak_rss_mb'] / m['peak_rss_mb']:.2f}, time {s['seconds'] / m['seconds']:.2f}"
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
    parser.add_argument("--how", default="streamed", help=argparse.SUPPRESS)
    parser.add_argument(
        "--in-memory",
        action="store_true",
        help="also measure ingest_file (segments in memory) at every size, side by side",
    )
    parser.add_argument(
        "--sizes-gb",
        default="0.25,1.0",
        help="comma-separated MCAP sizes in GB for the RSS measurement",
    )
    parser.add_argument("--skip-rss", action="store_true", help="only measure windows/s")
    args = parser.parse_args()
    if args.ingest:
        ingest_child(args.ingest, args.how)
        return
    if not args.skip_rss:
        bench_rss([float(s) for s in args.sizes_gb.split(",")], args.in_memory)
    bench_windows()


if __name__ == "__main__":
    main()
