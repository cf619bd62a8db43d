"""Benchmark of detection quality on fresh seeds: the calibrated bundle(s) beside every baseline.

Collects the `test` suite (every event kind and every normal scenario, 12 s episodes) with seeds
that `make collect` never uses, then runs `export.calibration.evaluate.evaluate_bundle` exactly as
`forcewatch evaluate` does: the deployed runtime fed at 1 kHz under the bundle's calibration,
and the baselines with thresholds set on the bundle's own calibration episodes. Prints the
summary table (detected, median latency, within 70 ms, false alarms per hour with the 95 %
upper bound, alarms outside events), events per kind and false alarms per normal scenario.

Needs `make calibrate` (build/bundles/sim/calibration.json); `make all` also gives sim2.
Default: 165 episodes = 15 per scenario, 105 normal episodes = 21 min of normal wiping.

Run: .venv/bin/python tests/bench/bench_detection.py [--episodes N] [--seed S] [--jobs J]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

FRESH_SEED = 7_000_000  # + the test suite's offset; `make collect` uses seed 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=165)
    parser.add_argument("--seed", type=int, default=FRESH_SEED)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--duration", type=float, default=12.0)
    args = parser.parse_args()

    from export.calibration.evaluate import evaluate_bundle, format_tables
    from sim_collect.collect import EpisodeJob, collect
    from sim_collect.scenarios import suite_episodes

    bundles = [
        REPO / "build" / "bundles" / name
        for name in ("sim", "sim2")
        if (REPO / "build" / "bundles" / name / "calibration.json").is_file()
    ]
    if not bundles:
        print("skipped: no calibrated bundle (run `make calibrate` or `make all` first)")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "episodes"
        jobs = [
            EpisodeJob(name, seed, args.duration)
            for name, seed in suite_episodes("test", args.episodes, args.seed)
        ]
        t0 = time.perf_counter()
        collect(jobs, out, workers=min(args.jobs, len(jobs)))
        print(
            f"collected {len(jobs)} fresh episodes (test suite, seed {args.seed}) in "
            f"{time.perf_counter() - t0:.0f} s"
        )
        files = sorted(out.glob("*.mcap"))
        for bundle in bundles:
            t0 = time.perf_counter()
            result = evaluate_bundle(
                bundle,
                files,
                recipe=REPO / "datasets" / "sim.yaml",
                jobs=args.jobs,
                cache_dir=REPO / "build" / ".cache" / "feed",  # calibration files: decoded once
            )
            print(f"\n== {bundle.relative_to(REPO)} ({time.perf_counter() - t0:.0f} s)")
            for line in format_tables(result):
                print(line)
            if result["overlap_with_calibration"]:
                print(f"warning: {len(result['overlap_with_calibration'])} overlap calibration")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
