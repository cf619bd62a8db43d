"""Open-loop stability sweep: every event scenario on many random seeds, the controller stiff.

Runs `sim_collect.runner.run_episode` without a detector (NORMAL throughout, as `forcewatch
collect` does for training data) on `--seeds` seeds of every event scenario (collision,
blocking, dragging, contact_loss, table_edge), each event starting at `--event-start` so that
it ends inside the `--duration` episode, and prints per scenario: failed (unstable) episodes
and why, episodes without their event, the largest |force| and tool speed, the least
joint-limit margin, the episodes where the joint-limit guard or the speed brake acted, and the
contact-loss durations (end - start) of the contact-loss kinds. Seeds start at 9 500 000 (no
suite and no `make` target uses them). `--out FILE` writes every episode's figures as JSON.

Default: 200 seeds per scenario of 8 s (1000 episodes). Measure first with `--seeds 2`.

Run: .venv/bin/python tests/bench/bench_stability.py [--seeds N] [--jobs J] [--scenarios a,b]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

FRESH_SEED = 9_500_000


def run_one(job: tuple[str, int, float, float]) -> dict[str, Any]:
    """One open-loop episode's stability figures (worker side); `error` when it went unstable."""
    from sim_collect.errors import SimulationError
    from sim_collect.runner import run_episode

    name, seed, duration, start = job
    row: dict[str, Any] = {"scenario": name, "seed": seed}
    t0 = time.perf_counter()
    try:
        ep = run_episode(name, seed, duration, event_start_s=start)
    except SimulationError as exc:
        row["error"] = str(exc)
        return row
    row["wall_s"] = time.perf_counter() - t0
    row["stability"] = ep.metadata["stability"]
    row["events"] = [e.to_json() for e in ep.events]
    return row


def _line(name: str, rows: list[dict[str, Any]]) -> str:
    ok = [r for r in rows if "error" not in r]
    stab = [r["stability"] for r in ok]
    no_event = sum(1 for r in ok if not r["events"])
    loss = [
        (e["end_ns"] - e["start_ns"]) / 1e9
        for r in ok
        for e in r["events"]
        if e["kind"] == "contact_loss"
    ]
    loss_txt = f"  loss {min(loss):.2f}-{max(loss):.2f} s" if loss else ""
    nan = float("nan")
    force = max((s["max_abs_force_n"] for s in stab), default=nan)
    speed = max((s["max_tool_speed_mps"] for s in stab), default=nan)
    margin = min((s["min_joint_limit_margin_rad"] for s in stab), default=nan)
    return (
        f"{name:<13} {len(rows):>4} ep  failed {len(rows) - len(ok):>3}  no event {no_event:>3}  "
        f"max |F| {force:6.1f} N  max speed {speed:.2f} m/s  min margin {margin:.3f} rad  "
        f"guard in {sum(1 for s in stab if s['limit_guard_steps'] > 0)} ep  "
        f"brake in {sum(1 for s in stab if s['braked_steps'] > 0)} ep{loss_txt}"
    )


def main() -> int:
    from sim_collect.scenarios import EVENT_SCENARIOS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=200, help="seeds per scenario")
    parser.add_argument("--seed", type=int, default=FRESH_SEED, help="first seed")
    parser.add_argument("--duration", type=float, default=8.0, help="episode length [s]")
    parser.add_argument("--event-start", type=float, default=2.5, help="event start [s]")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--scenarios", default=",".join(EVENT_SCENARIOS))
    parser.add_argument("--out", type=Path, default=None, help="JSON file of every episode")
    args = parser.parse_args()
    names = [s for s in args.scenarios.split(",") if s]
    jobs = [
        (name, args.seed + i, args.duration, args.event_start)
        for name in names
        for i in range(args.seeds)
    ]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            rows = pool.map(run_one, jobs, chunksize=4)
    else:
        rows = [run_one(j) for j in jobs]
    wall = time.perf_counter() - t0
    print(
        f"open loop: {len(rows)} episodes of {args.duration:g} s, event at {args.event_start:g} s, "
        f"seeds {args.seed}-{args.seed + args.seeds - 1} per scenario, {wall:.0f} s wall on "
        f"{args.jobs} process(es)"
    )
    for name in names:
        print(_line(name, [r for r in rows if r["scenario"] == name]))
    for r in rows:
        if "error" in r:
            print(f"  failed {r['scenario']} seed {r['seed']}: {r['error']}")
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
