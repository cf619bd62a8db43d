"""Benchmark of the detector: score-graph latency per call, and detection on simulated events.

1. Latency (one thread, intra-op 1, no spinning: export.runtime.detector.open_session), batch 1,
window
   (1, 20, 6)/(1, 20, 3), all measured side by side in one run, interleaved in rounds so that a
   busy machine slows every graph alike:
   - bare: one Bi-GRU H48 + a linear head of the same size (4 components, 28 outputs), velocity
     in, head out, exported with torch.onnx (dynamo) like the bundles;
   - the bundle's score graph (detector_score.onnx) of mixtures of 1, 2 and 4 members of the
     default architecture (Bi-GRU 48, 4 components), for the score over all L steps and over
     the newest step (`--score-steps 1`, what `make all` exports), with one GRU per member
     ("per_member", head and density still fused: the export default, faster by this
     benchmark) and the members' GRUs shared ("shared", one block-diagonal GRU per layer);
   - with --pre-fusion, the graph in its layout before the fusion (each member's own subgraph,
     exported today, so with the graph clean-ups of export.builder.graph_passes);
   - `DetectorRuntime.update` per 1 kHz sample for a 2-member bundle (shared), newest step.
   p50 and p99 of the wall time, the ratios to bare, and the CPU time of the calling thread
   (what a busy machine does not inflate). Targets: 2 members p50 <= 1.5 x bare and p99 <= 150
   us, 4 members p50 <= 2.5 x bare.
2. Detection (when build/bundles/sim/calibration.json exists, i.e. after `make all`): fresh
   simulated episodes with seeds not used by `make collect` are scored by the calibrated
   runtime; prints detection latency per event (median, max), misses, and false alarms over
   the normal episodes, next to the figures `calibrate` measured on build/episodes/eval.

Run: .venv/bin/python tests/bench/bench_detector.py [--calls N] [--graphs DIR] [--pre-fusion]
     [--episodes N] [--no-sim]   (--graphs keeps the exported graphs for a second run)
"""

from __future__ import annotations

import argparse
import os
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
L, HIDDEN, COMPONENTS = 20, 48, 4
MEMBERS = (1, 2, 4)
ROUNDS = 20


def _stats(samples_ns: list[int]) -> tuple[float, float]:
    us = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return float(np.median(us)), float(np.percentile(us, 99))


def export_bare(path: Path) -> Path:
    """The bare Bi-GRU H48 + linear head (velocity (B, L, 6) -> head (B, L, 28)) as ONNX."""
    import torch

    from export.builder.onnx_export import _quiet

    class Bare(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.gru = torch.nn.GRU(6, HIDDEN, batch_first=True, bidirectional=True)
            self.head = torch.nn.Linear(2 * HIDDEN, COMPONENTS * (1 + 2 * 3))

        def forward(self, velocity: torch.Tensor) -> torch.Tensor:
            out: torch.Tensor = self.head(self.gru(velocity)[0])
            return out

    if not path.is_file():
        torch.manual_seed(0)
        batch = torch.export.Dim("batch", min=1, max=65536)
        with _quiet():
            torch.onnx.export(
                Bare().eval(),
                (torch.randn(2, L, 6),),
                str(path),
                dynamo=True,
                input_names=["velocity"],
                output_names=["head"],
                dynamic_shapes=({0: batch},),
                external_data=False,
            )
    return path


def export_graphs(root: Path, pre_fusion: bool) -> dict[str, Path]:
    """label -> ONNX file: bare, then the score graphs (exported once; reused when present)."""
    from export.builder.build import export_bundle
    from export.builder.onnx_export import export_onnx, extract_score_graph
    from export.builder.scorer import load_scorer
    from tests.bundle_factory import make_mixture

    root.mkdir(parents=True, exist_ok=True)
    graphs = {"bare Bi-GRU H48 + head": export_bare(root / "bare.onnx")}
    for steps in (None, 1):
        tag = "all L" if steps is None else f"newest {steps}"
        for layout in ("shared", "per_member"):
            for m in MEMBERS:
                if m == 1 and layout == "per_member":
                    continue
                mixture = root / f"m{m}" / "mixture.json"
                if not mixture.is_file():
                    make_mixture(mixture.parent, members=m, hidden=HIDDEN, components=COMPONENTS)
                bundle = root / f"b{m}_{layout}_{steps}"
                if not (bundle / "bundle.json").is_file():
                    export_bundle(mixture, bundle, score_steps=steps, gru=layout)
                graphs[f"{m} member(s), {tag}, {layout}"] = bundle / "detector_score.onnx"
        if pre_fusion:
            for m in MEMBERS:
                path = root / f"pre_{m}_{steps}.onnx"
                if not path.is_file():
                    scorer, _, _ = load_scorer(root / f"m{m}" / "mixture.json", steps)
                    full = root / f"pre_{m}_{steps}_full.onnx"
                    export_onnx(scorer, full, L=L, n_inputs=6, n_targets=3, metadata={})
                    extract_score_graph(full, path, ("score", "member_scores"))
                graphs[f"{m} member(s), {tag}, pre-fusion"] = path
    return graphs


def time_graphs(graphs: dict[str, Path], calls: int) -> dict[str, dict[str, float]]:
    """p50/p99 wall and p50 thread-CPU time [us] of one call per graph, in interleaved rounds."""
    from export.runtime.detector import open_session

    rng = np.random.default_rng(0)
    v = (0.05 * rng.standard_normal((1, L, 6))).astype(np.float32)
    f = (np.array([0.0, 0.0, 10.0]) + rng.standard_normal((1, L, 3))).astype(np.float32)
    runs = []
    for path in graphs.values():
        session = open_session(path)
        names = [i.name for i in session.get_inputs()]
        feed = {"velocity": v, "force": f} if "force" in names else {"velocity": v}
        runs.append((session, [session.get_outputs()[0].name], feed))
    wall: list[list[int]] = [[] for _ in runs]
    cpu: list[list[int]] = [[] for _ in runs]
    per_round = max(1, calls // ROUNDS)
    for _ in range(ROUNDS):
        for i, (session, out, feed) in enumerate(runs):
            for _ in range(20):
                session.run(out, feed)
            for _ in range(per_round):
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                session.run(out, feed)
                c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
                wall[i].append(t1 - t0)
                cpu[i].append(c1 - c0)
    res = {}
    for label, w, c in zip(graphs, wall, cpu, strict=True):
        p50, p99 = _stats(w)
        res[label] = {"p50": p50, "p99": p99, "cpu_p50": _stats(c)[0]}
    return res


def runtime_update(bundle: Path, calls: int) -> dict[str, tuple[float, float]]:
    """(median, p99) [us] of DetectorRuntime.update per 1 kHz sample: scoring ticks (1 in 10)
    and the ones that only accumulate."""
    from export.runtime.detector import DetectorRuntime

    rt = DetectorRuntime(bundle, require_calibration=False)
    rng = np.random.default_rng(1)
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
    return {"scoring tick": _stats(tick), "accumulate": _stats(acc)}


def print_latency(calls: int, graphs_dir: Path | None, pre_fusion: bool) -> None:
    """Measure and print part 1."""
    with tempfile.TemporaryDirectory() as tmp:
        root = graphs_dir or Path(tmp)
        t0 = time.perf_counter()
        graphs = export_graphs(root, pre_fusion)
        built = time.perf_counter() - t0
        print(
            f"detector score-graph latency, batch 1, window (1, {L}, 6)/(1, {L}, 3), "
            f"{calls} calls each in {ROUNDS} interleaved rounds; load average "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (graphs ready in {built:.0f} s):"
        )
        res = time_graphs(graphs, calls)
        update = runtime_update(root / "b2_shared_1", max(calls // 4, 100))
    bare = res["bare Bi-GRU H48 + head"]
    print(
        f"  {'graph':40s} {'p50 us':>8s} {'p99 us':>8s} {'p50/bare':>9s} {'p99/bare':>9s} "
        f"{'cpu p50':>8s} {'cpu/bare':>9s}"
    )
    for label, r in res.items():
        print(
            f"  {label:40s} {r['p50']:8.1f} {r['p99']:8.1f} {r['p50'] / bare['p50']:9.2f} "
            f"{r['p99'] / bare['p99']:9.2f} {r['cpu_p50']:8.1f} "
            f"{r['cpu_p50'] / bare['cpu_p50']:9.2f}"
        )
    for name, (med, p99) in update.items():
        print(
            f"  runtime.update, 2 members, newest 1, {name:13s} median {med:6.1f} us p99 {p99:6.1f}"
        )
    for tag, layout in (
        (tag, layout) for tag in ("all L", "newest 1") for layout in ("per_member", "shared")
    ):
        two, four = res[f"2 member(s), {tag}, {layout}"], res[f"4 member(s), {tag}, {layout}"]
        print(
            f"  targets ({tag}, {layout}): 2 members p50 {two['p50'] / bare['p50']:.2f} x bare "
            f"(<= 1.5: {'met' if two['p50'] <= 1.5 * bare['p50'] else 'NOT met'}), p99 "
            f"{two['p99']:.0f} us (<= 150: {'met' if two['p99'] <= 150 else 'NOT met'}); "
            f"4 members p50 {four['p50'] / bare['p50']:.2f} x bare (<= 2.5: "
            f"{'met' if four['p50'] <= 2.5 * bare['p50'] else 'NOT met'})"
        )


def detection(bundle: Path, episodes: int) -> None:
    """Score fresh simulated episodes with the calibrated bundle (open loop, stiff controller)."""
    from export.calibration.calibrate import ScoredEpisode, evaluate, score_episode
    from export.runtime.detector import DetectorRuntime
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--graphs", type=Path, default=None, help="keep/reuse exported graphs here")
    parser.add_argument("--pre-fusion", action="store_true", help="also time the pre-fusion graph")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--no-sim", action="store_true", help="skip the detection part")
    parser.add_argument("--no-latency", action="store_true", help="skip the latency part")
    parser.add_argument(
        "--bundle", type=Path, default=BUNDLE, help="calibrated bundle for the detection part"
    )
    args = parser.parse_args()
    if not args.no_latency:
        print_latency(args.calls, args.graphs, args.pre_fusion)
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
