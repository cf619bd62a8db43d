"""Closed-loop stability and recovery on many random seeds: the bundle drives the controller.

Runs `sim_collect.closed_loop.demo.run_demo` (the runtime inside the 1 kHz loop, as `forcewatch
demo` does) on
`--seeds` seeds of every event scenario (collision, blocking, dragging, contact_loss,
table_edge; each disturbance ends: the tray is taken away, the forearm withdrawn, the pull
released, contact found again on the dropped table or back over the table's edge), and
prints: failed (unstable) episodes, the least joint-limit margin, the largest tool speed, how
often the ADAPTIVE speed brake acted, detected events, events back in NORMAL within 1/beta + 1 s
of the disturbance's physical end, ADAPTIVE entries per event and chatter, per scenario. Seeds
start at 9 000 000 (`make` never uses them).

Needs a calibrated bundle (default build/bundles/sim; `make calibrate`). Default: 200 seeds per
scenario of 10 s, about 25 min on 2 cores.

Run: .venv/bin/python tests/bench/bench_closed_loop.py [--seeds N] [--bundle B] [--jobs J]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

FRESH_SEED = 9_000_000
# Every event scenario (collision, blocking, dragging, contact_loss, table_edge).
SCENARIOS = ("collision", "blocking", "dragging", "contact_loss", "table_edge")


def _line(label: str, rows: list[dict[str, Any]]) -> str:
    ok = [r for r in rows if "error" not in r]
    verdicts = [v for r in ok for v in r["event_results"]]
    judged = [v for v in verdicts if v["judgeable"]]
    stab = [r["stability"] for r in ok]
    entries = sum(int(r["adaptive_entries"]) for r in ok)
    margin = min((s["min_joint_limit_margin_rad"] for s in stab), default=float("nan"))
    speed = max((s.get("max_tool_speed_mps", 0.0) for s in stab), default=float("nan"))
    braked = sum(1 for s in stab if s.get("braked_steps", 0) > 0)
    return (
        f"{label:<13} {len(rows):>4} ep  failed {len(rows) - len(ok):>3}  "
        f"detected {sum(v['detected'] for v in verdicts):>4}/{len(verdicts):<4} "
        f"back {sum(bool(v['back_to_normal']) for v in judged):>4}/{len(judged):<4} "
        f"entries/event {entries / max(len(verdicts), 1):4.2f}  "
        f"chatter {sum(int(r['chatter']) for r in ok):>3} "
        f"(after release {sum(int(r['chatter_after_release']) for r in ok):>3})  "
        f"min margin {margin:.3f} rad  max speed {speed:.2f} m/s  braked in {braked} ep"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=200, help="seeds per scenario")
    parser.add_argument("--seed", type=int, default=FRESH_SEED)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--bundle", type=Path, default=REPO / "build" / "bundles" / "sim")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    args = parser.parse_args()

    from sim_collect.closed_loop.demo import run_demo

    if not (args.bundle / "calibration.json").is_file():
        print(f"skipped: no calibrated bundle at {args.bundle} (run `make calibrate`)")
        return 0
    names = [s for s in args.scenarios.split(",") if s]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = run_demo(
            args.bundle,
            Path(tmp),
            scenarios=names,
            duration_s=args.duration,
            seed=args.seed,
            episodes=args.seeds * len(names),
            plots=False,
            jobs=args.jobs,
        )
        wall = time.perf_counter() - t0
    rows = summary["episodes"]
    print(
        f"closed loop with {args.bundle}: {len(rows)} episodes of {args.duration:g} s, seeds "
        f"{args.seed}-{args.seed + len(rows) - 1}, {wall:.0f} s wall on {args.jobs} processes"
    )
    for name in names:
        print(_line(name, [r for r in rows if r["scenario"] == name]))
    print(_line("all", rows))
    for r in rows:
        if "error" in r:
            print(f"  failed {r['episode']}: {r['error']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
