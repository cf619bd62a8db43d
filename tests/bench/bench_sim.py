"""Benchmark of the simulator and reference controller (one core); prints figures and ratios.

1. Real-time factor of the controlled 1 kHz simulation vs raw mj_step on the same cell and vs
   the physics of the same episode alone, the ratios, and where a controlled step's time goes.
2. Normal-force RMSE in steady wiping with the sine target on flat, 15-degree slope, concave and
   convex surfaces (target <= 0.5 N; the paper's real robot: 1.047 N).
3. Time from ADAPTIVE entry to 2 % stiffness, closed loop with the limit detector (dragging).
4. Closed loop with the limit detector: peak normal force in RECOVERY and after each dragging,
   collision and blocking event (obstacle taken away after 2 s), against target + 10 N.
5. Random (scenario, seed) episodes: instabilities (NaN, joint-limit hits, contact explosions).

Run: .venv/bin/python tests/bench/bench_sim.py [--seeds 100] [--episode-s 3.0] [--rtf-only]
(`--rtf-only`: part 1 alone, in a few seconds; `--rtf-repeats` sets its repeats.)
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy loads (later it has no effect): the figures are for one core,
# and on a busy machine OpenBLAS threads make the episode set-up (VMP fit, tables) 2-4x slower.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import math
import struct
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from pipeline.schema import Mode
from sim_collect.errors import SimulationError
from sim_collect.limit_detector import ForceLimitDetector
from sim_collect.runner import EpisodeSim, run_episode
from sim_collect.scenarios import SINGLE_SCENARIOS, ScenarioSpec, make_scenario
from sim_collect.scene import N_JOINTS

_PACK_ARM = struct.Struct(f"{N_JOINTS}d").pack_into


def _recorded_torques(spec: ScenarioSpec) -> tuple[list[tuple[float, ...]], np.ndarray]:
    """The arm torques (N_JOINTS,) of every step of `spec`'s controlled episode, and its final
    qpos (the replays check they retrace it)."""
    sim = EpisodeSim(spec)
    ctl, arm = sim.controller, sim.data.ctrl[:N_JOINTS]
    step = ctl.step
    torques: list[tuple[float, ...]] = []

    def recording(*args: Any) -> None:
        step(*args)
        torques.append(tuple(arm.tolist()))

    ctl.step = recording  # type: ignore[method-assign, assignment]
    sim.run()
    return torques, sim.data.qpos.copy()


def real_time_factor(duration_s: float = 6.0, repeats: int = 3) -> None:
    """Controlled episode loop vs physics alone on the same cell, and the parts of a step.

    Runs, interleaved `repeats` times, best of each (other processes on a shared machine only
    ever make a run slower), by wall clock and by this process's CPU time (what one dedicated
    core would give), all on the flat cell with the sine target and circles:
    - controlled: `EpisodeSim.run`, the 1 kHz loop (controller, physics, log);
    - whole: `run_episode`, also the scene build, IK, references and the log's assembly;
    - setup: `EpisodeSim(spec)` alone (scene build, IK, references, controller);
    - raw: mj_step from the same start with the torques holding gravity and no controller (the
      tool hangs 8 mm above the surface: free space, no contact);
    - replay: mj_step fed the controlled episode's own torques, the same trajectory bit for bit,
      in contact: the physics the controlled loop cannot avoid;
    - stub: the runner's loop with that replay in place of the controller.
    Parts of a controlled step: physics = replay, runner loop (references, log, checks) =
    stub - replay, controller = controlled - stub.
    """
    n = round(duration_s * 1000)
    spec = make_scenario("flat", 1, duration_s, target="sine", shape="circles")
    torques, q_end = _recorded_torques(spec)
    runs: dict[str, list[tuple[float, float]]] = {
        k: [] for k in ("controlled", "whole", "setup", "raw", "replay", "stub")
    }
    retraced = True

    def timed(key: str, fn: Callable[[], object]) -> None:
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        runs[key].append((time.perf_counter() - w0, time.process_time() - c0))

    for _ in range(repeats):
        sim = EpisodeSim(spec)
        m, d = sim.model, sim.data
        d2 = mujoco.MjData(m)
        d2.qpos[:] = d.qpos
        d2.qvel[:] = d.qvel
        mujoco.mj_forward(m, d2)
        d2.ctrl[:7] = d2.qfrc_bias[:7]  # hold gravity roughly; no controller in the loop

        def raw_steps(m: Any = m, d2: Any = d2) -> None:
            for _ in range(n):
                mujoco.mj_step(m, d2)

        timed("controlled", sim.run)
        timed("raw", raw_steps)
        timed("whole", lambda: run_episode("flat", 1, duration_s, target="sine", shape="circles"))
        timed("setup", lambda: EpisodeSim(spec))
        replay = EpisodeSim(spec)  # the same deterministic start state as the controlled run
        m, d = replay.model, replay.data
        arm = d.ctrl[:N_JOINTS].data

        def replay_steps(m: Any = m, d: Any = d, arm: memoryview = arm) -> None:
            for u in torques:
                _PACK_ARM(arm, 0, *u)
                mujoco.mj_step(m, d)

        timed("replay", replay_steps)
        retraced &= bool(np.array_equal(d.qpos, q_end))
        stub = EpisodeSim(spec)
        arm = stub.data.ctrl[:N_JOINTS].data
        feed = iter(torques)

        def replayed(*_args: Any, arm: memoryview = arm, feed: Any = feed) -> None:
            _PACK_ARM(arm, 0, *next(feed))

        stub.controller.step = replayed  # type: ignore[method-assign, assignment]
        timed("stub", stub.run)
        retraced &= bool(np.array_equal(stub.data.qpos, q_end))
    best = {k: (min(w for w, _ in v), min(c for _, c in v)) for k, v in runs.items()}
    labels = {
        "controlled": "controlled 1 kHz loop",
        "whole": "whole run_episode (scene build, IK, references, log)",
        "raw": "raw mj_step, same cell (free space)",
        "replay": "physics alone: mj_step replaying the controlled episode (in contact)",
    }
    for key, label in labels.items():
        wall, cpu = best[key]
        print(
            f"[rtf] {label}: {1e6 * wall / n:.1f} us/step wall, real-time factor "
            f"{duration_s / wall:.1f}x wall, {duration_s / cpu:.1f}x per CPU-second"
        )
    for key, label in (("raw", "raw mj_step"), ("replay", "physics alone")):
        print(
            f"[rtf] ratio controlled / {label}: {best['controlled'][0] / best[key][0]:.2f} wall, "
            f"{best['controlled'][1] / best[key][1]:.2f} CPU"
        )
    us = {k: 1e6 * cpu / n for k, (_, cpu) in best.items()}
    print(
        f"[rtf] controlled step, CPU us (best of {repeats}): physics {us['replay']:.1f}, "
        f"runner loop {us['stub'] - us['replay']:.1f}, controller "
        f"{us['controlled'] - us['stub']:.1f}, total {us['controlled']:.1f}; set-up "
        f"{1e3 * best['setup'][1]:.0f} ms per episode (replays retrace the episode: "
        f"{'yes' if retraced else 'NO'})"
    )


def force_rmse(seeds: int = 3, duration_s: float = 10.0, steady_s: float = 3.0) -> None:
    """RMSE of force.z - target in steady wiping (t >= steady_s) with the sine target."""
    cases: list[tuple[str, dict[str, Any]]] = [
        ("flat", {}),
        ("slope", {"angle_deg": 15.0}),
        ("concave", {}),
        ("convex", {}),
    ]
    for kind, extra in cases:
        values = []
        for seed in range(seeds):
            ep = run_episode(
                kind, 100 + seed, duration_s, target="sine", shape="circles", period_s=6.0, **extra
            )
            steady = ep.t_ns >= steady_s * 1e9
            err = ep.columns["force.z"][steady] - ep.columns["target_force.z"][steady]
            values.append(float(np.sqrt(np.mean(err**2))))
        print(
            f"[rmse] {kind:8s} {extra or ''}: mean {np.mean(values):.3f} N, "
            f"max {np.max(values):.3f} N over {seeds} seeds (circles, T = 6 s, t >= "
            f"{steady_s:.0f} s)"
        )
    values = []
    for seed in range(seeds):
        ep = run_episode(
            "flat", 200 + seed, duration_s, target="sine", shape="zigzag", period_s=6.0
        )
        steady = ep.t_ns >= steady_s * 1e9
        err = ep.columns["force.z"][steady] - ep.columns["target_force.z"][steady]
        values.append(float(np.sqrt(np.mean(err**2))))
    print(f"[rmse] flat zigzag: mean {np.mean(values):.3f} N, max {np.max(values):.3f} N")


def adaptive_time(seeds: int = 3) -> None:
    """Closed loop: first ADAPTIVE sample to stiffness_scale <= 0.02, and detection latency."""
    to_soft, latency = [], []
    for seed in range(seeds):
        ep = run_episode(
            "dragging", 300 + seed, 6.0, detector=ForceLimitDetector(), event_start_s=2.0
        )
        mode, k = ep.columns["mode"], ep.columns["stiffness_scale"]
        adaptive = np.flatnonzero(mode == Mode.ADAPTIVE)
        if not adaptive.size:
            print(f"[adaptive] seed {300 + seed}: never entered ADAPTIVE")
            continue
        soft = np.flatnonzero(k[adaptive[0] :] <= 0.02)
        to_soft.append(float(soft[0]) if soft.size else math.inf)
        latency.append((ep.t_ns[adaptive[0]] - ep.events[0].start_ns) / 1e6)
    print(
        f"[adaptive] ADAPTIVE entry -> 2 % stiffness: {np.mean(to_soft):.0f} ms "
        f"(max {np.max(to_soft):.0f} ms, requirement <= 300 ms)"
    )
    print(f"[adaptive] limit-detector latency from drag onset: mean {np.mean(latency):.0f} ms")


SETTLE_S = 0.05  # s after the event's last contact: the filtered F/T still shows the hit


def recovery_peaks(seeds: int = 5, duration_s: float = 10.0) -> None:
    """Closed loop (limit detector): peak force.z - target from SETTLE_S after the event's end,
    and peak force.z in RECOVERY, per event kind; requirement < 10 N (gentle re-contact), and
    the mode ends NORMAL."""
    for kind in ("dragging", "collision", "blocking"):
        excess, peak_rec, back = [], [], 0
        for seed in range(1, seeds + 1):
            extra: dict[str, Any] = {} if kind == "dragging" else {"event_stay_s": 2.0}
            ep = run_episode(
                kind, seed, duration_s, detector=ForceLimitDetector(), event_start_s=2.0, **extra
            )
            t = ep.t_ns / 1e9
            f, target, mode = (ep.columns[c] for c in ("force.z", "target_force.z", "mode"))
            end = ep.events[0].end_ns / 1e9 if ep.events else math.inf
            rec = mode == Mode.RECOVERY
            sel = t >= end + SETTLE_S
            excess.append(float((f - target)[sel].max()) if sel.any() else -math.inf)
            peak_rec.append(float(f[rec].max()) if rec.any() else 0.0)
            back += int(mode[-1] == Mode.NORMAL)
        print(
            f"[recovery] {kind:9s}: peak force.z - target after the event max {max(excess):.1f} N"
            f" (mean {np.mean(excess):.1f} N, requirement < 10 N); peak force.z in RECOVERY "
            f"{max(peak_rec):.1f} N; back to NORMAL {back}/{seeds} ({duration_s:.0f} s episodes)"
        )


def stability(seeds: int = 100, duration_s: float = 3.0) -> None:
    """Random (scenario, seed) pairs; count SimulationErrors and report the worst figures."""
    rng = np.random.default_rng(2026)
    failures, max_force, min_margin = [], 0.0, math.inf
    t0 = time.perf_counter()
    for _ in range(seeds):
        name = str(rng.choice(SINGLE_SCENARIOS))
        seed = int(rng.integers(0, 1_000_000))
        try:
            ep = run_episode(name, seed, duration_s, event_start_s=1.7)
        except SimulationError as exc:
            failures.append(f"{name}/{seed}: {exc}")
            continue
        stab = ep.metadata["stability"]
        max_force = max(max_force, stab["max_abs_force_n"])
        min_margin = min(min_margin, stab["min_joint_limit_margin_rad"])
        if not all(np.all(np.isfinite(v)) for k, v in ep.columns.items() if k != "abnormal_score"):
            failures.append(f"{name}/{seed}: non-finite samples")
    wall = time.perf_counter() - t0
    print(
        f"[stability] {seeds} random episodes x {duration_s:.1f} s: {len(failures)} unstable; "
        f"max |force| {max_force:.1f} N, min joint-limit margin {min_margin:.3f} rad "
        f"({wall:.0f} s wall)"
    )
    for f in failures:
        print(f"[stability]   {f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=100, help="random episodes for stability")
    parser.add_argument("--episode-s", type=float, default=3.0, help="their duration [s]")
    parser.add_argument(
        "--rtf-only", action="store_true", help="only the real-time factor and step parts (1.)"
    )
    parser.add_argument(
        "--rtf-repeats", type=int, default=3, help="interleaved repeats of 1. (best is printed)"
    )
    args = parser.parse_args()
    print(
        f"[load] load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
        "(timings are for one core and shrink under load)"
    )
    real_time_factor(repeats=args.rtf_repeats)
    if args.rtf_only:
        return
    force_rmse()
    adaptive_time()
    recovery_peaks()
    stability(args.seeds, args.episode_s)


if __name__ == "__main__":
    main()
