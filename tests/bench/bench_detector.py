"""Benchmark of the detector: call latency against PyTorch eager, and detection on simulated events.

1. Latency (one thread): for 1- and 2-member mixtures of the default architecture
   (training.config.ModelConfig: Bi-GRU 48, 4 components), the median and p99 of one ONNX
   Runtime call on a (1, L, 6) window (the runtime's score graph and the full graph), of
   `DetectorRuntime.update` per 1 kHz sample, and of PyTorch eager on the same inputs, measured
   side by side in this run. Target: p99 <= 150 us for 2 members.
2. Detection (when build/bundles/sim/calibration.json exists, i.e. after `make all`): fresh
   simulated episodes with seeds not used by `make collect` are scored by the calibrated
   runtime; prints detection latency per event (median, max), misses, and false alarms over
   the normal episodes, next to the figures `calibrate` measured on build/episodes/eval.

Run: .venv/bin/python tests/bench/bench_detector.py [--calls N] [--episodes N] [--no-sim]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

BUNDLE = REPO / "build" / "bundles" / "sim"
FRESH_SEED = 5_000_000


def _stats(samples_ns: list[int]) -> tuple[float, float]:
    us = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return float(np.median(us)), float(np.percentile(us, 99))


def _time(fn: Any, calls: int) -> tuple[float, float]:
    for _ in range(50):
        fn()
    out = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        fn()
        out.append(time.perf_counter_ns() - t0)
    return _stats(out)


def latency(members: int, calls: int, root: Path) -> dict[str, tuple[float, float]]:
    """(median, p99) in us of ORT (score graph, full graph), runtime.update and PyTorch eager."""
    import torch

    from export.build import export_bundle
    from export.runtime import DetectorRuntime, open_session
    from export.scorer import ScoreOnly, load_scorer
    from tests.bundle_factory import make_mixture

    torch.set_num_threads(1)
    mixture = make_mixture(root / f"m{members}", members=members, hidden=48, components=4)
    bundle = root / f"b{members}"
    export_bundle(mixture, bundle)
    rt = DetectorRuntime(bundle, require_calibration=False)
    full = open_session(bundle / "detector.onnx")
    rng = np.random.default_rng(0)
    v = (0.05 * rng.standard_normal((1, rt.L, 6))).astype(np.float32)
    f = (np.array([0.0, 0.0, 10.0]) + rng.standard_normal((1, rt.L, 3))).astype(np.float32)
    feed = {"velocity": v, "force": f}
    scorer, _, _ = load_scorer(mixture)
    score_only = ScoreOnly(scorer).eval()
    tv, tf = torch.from_numpy(v), torch.from_numpy(f)
    res: dict[str, tuple[float, float]] = {}
    res["ort score graph"] = _time(lambda: rt.session.run(["score"], feed), calls)
    res["ort full graph"] = _time(lambda: full.run(None, feed), calls)
    with torch.no_grad():
        res["torch eager score"] = _time(lambda: score_only(tv, tf), calls)
        res["torch eager full"] = _time(lambda: scorer(tv, tf), calls)
    # The runtime per 1 kHz sample: 9 of 10 calls only accumulate, 1 in 10 scores a window.
    rt.reset()
    vel = 0.05 * rng.standard_normal((calls * 10, 6))
    frc = np.array([0.0, 0.0, 10.0]) + rng.standard_normal((calls * 10, 3))
    tick: list[int] = []
    acc: list[int] = []
    for i in range(calls * 10):
        before = rt.ticks
        t0 = time.perf_counter_ns()
        rt.update(i * 1_000_000, vel[i], frc[i])
        dt = time.perf_counter_ns() - t0
        (tick if rt.ticks != before else acc).append(dt)
    res["runtime.update, scoring tick"] = _stats(tick)
    res["runtime.update, accumulate"] = _stats(acc)
    return res


def detection(bundle: Path, episodes: int) -> None:
    """Score fresh simulated episodes with the calibrated bundle (open loop, stiff controller)."""
    from export.calibrate import ScoredEpisode, evaluate, score_episode
    from export.runtime import DetectorRuntime
    from sim_collect.errors import SimulationError
    from sim_collect.runner import run_episode
    from sim_collect.scenarios import EVENT_SCENARIOS, NORMAL_SCENARIOS

    rt = DetectorRuntime(bundle)
    cal = rt.calibration
    duration = float(cal.method.get("mean_episode_s", 12.0))
    normal: list[ScoredEpisode] = []
    events: list[ScoredEpisode] = []
    t0 = time.perf_counter()
    for i in range(episodes):
        for names, bucket in ((NORMAL_SCENARIOS, normal), (EVENT_SCENARIOS, events)):
            name = names[i % len(names)]
            seed = FRESH_SEED + i
            try:
                ep = run_episode(name, seed, duration)
            except SimulationError as exc:
                print(f"  skipped {name} seed {seed}: {exc}")
                continue
            scored = score_episode(rt, ep, f"{name}_s{seed}")
            if bucket is events and not scored.events:
                continue
            bucket.append(scored)
    fig = evaluate(cal, normal, events, 0.5)
    ins = cal.figures
    print(
        f"detection on fresh simulated episodes ({time.perf_counter() - t0:.0f} s to simulate "
        f"and score {len(normal)} normal + {len(events)} event episodes of {duration:g} s):"
    )
    for ev in fig["events"]:
        got = "missed" if ev["latency_ms"] is None else f"{ev['latency_ms']:.0f} ms"
        print(f"  {ev['episode']}: {ev['kind']} -> {got}")

    def line(tag: str, f: dict[str, Any], note: str) -> str:
        lat_ = f["detection_latency_ms"]
        far = f["false_alarms_per_hour_normal"]
        return (
            f"  {tag:10s} events {f['n_events']}, misses {f['misses']}, latency median "
            f"{_ms(lat_['median'])}, max {_ms(lat_['max'])}; false alarms "
            f"{f['false_alarms_normal']} in {f['normal_hours'] * 3600:.0f} s of normal "
            f"episodes ({'n/a' if far is None else f'{far:.0f}'}/h){note}"
        )

    print(line("fresh:", fig, ""))
    print(line("calibrate:", ins, " (build/episodes/eval, the threshold's own data)"))


def _ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.0f} ms"


def print_latency(calls: int) -> None:
    """Measure and print part 1 for 1 and 2 members."""
    import os

    print(
        f"detector call latency, one thread, batch 1, window (1, 20, 6)/(1, 20, 3); "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores:"
    )
    with tempfile.TemporaryDirectory() as tmp:
        results = {m: latency(m, calls, Path(tmp)) for m in (1, 2)}
    for m, res in results.items():
        for name, (med, p99) in res.items():
            print(f"  {m} member(s)  {name:30s} median {med:8.1f} us  p99 {p99:8.1f} us")
        ort_p99 = res["ort score graph"][1]
        torch_p99 = res["torch eager score"][1]
        print(
            f"  {m} member(s)  ORT/torch-eager p99 ratio {ort_p99 / torch_p99:.2f}, median ratio "
            f"{res['ort score graph'][0] / res['torch eager score'][0]:.2f}"
        )
    p99_2 = results[2]["ort score graph"][1]
    print(
        f"target p99 <= 150 us for 2 members: {'met' if p99_2 <= 150 else 'NOT met'} "
        f"({p99_2:.0f} us)"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--no-sim", action="store_true", help="skip the detection part")
    parser.add_argument("--no-latency", action="store_true", help="skip the latency part")
    parser.add_argument(
        "--bundle", type=Path, default=BUNDLE, help="calibrated bundle for the detection part"
    )
    args = parser.parse_args()
    if not args.no_latency:
        print_latency(args.calls)
    if args.no_sim:
        return 0
    if (args.bundle / "calibration.json").is_file():
        detection(args.bundle, args.episodes)
    else:
        print(
            f"detection: {args.bundle}/calibration.json not found (run `make all` first); skipped"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
