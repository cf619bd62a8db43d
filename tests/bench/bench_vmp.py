"""Benchmark of the VMP and the wiping pattern: cost per call [us] and fit accuracy [mm].

Run: .venv/bin/python tests/bench/bench_vmp.py (or `make bench`). Prints, side by side in one
run, the per-call cost of the controller's hot path (WipingPattern.evaluate, 1 kHz) against
evaluating the VMP directly, so the ratio is measured on the same machine and load.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from sim_collect.vmp import VMP
from sim_collect.wiping_pattern import WipingConfig, WipingPattern

N_CALLS = 20000
CONTROL_DT = 1e-3  # s


def _per_call_us(fn: Callable[[float], object], n: int = N_CALLS) -> float:
    """Best of 3 runs of n calls at advancing 1 ms times, in microseconds per call."""
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        t = 0.123
        for _ in range(n):
            fn(t)
            t += CONTROL_DT
        best = min(best, (time.perf_counter() - start) / n * 1e6)
    return best


def main() -> None:
    print(f"{'case':44s} {'us/call':>9s}")
    for shape in ("circles", "zigzag"):
        cfg = WipingConfig(shape=shape)
        start = time.perf_counter()
        pattern = WipingPattern(cfg)
        build_ms = (time.perf_counter() - start) * 1e3
        t, y = pattern.demonstration()
        pos, _ = pattern.vmp.evaluate(t)
        rmse_mm = float(np.sqrt(np.mean(np.sum((pos - y) ** 2, axis=1)))) * 1e3
        vmp = pattern.vmp
        loop = pattern.period

        def direct(ti: float, vmp: VMP = vmp, loop: float = loop) -> object:
            return vmp.evaluate(ti % loop)

        us_vmp = _per_call_us(direct)
        us_pattern = _per_call_us(pattern.evaluate)
        us_acc = _per_call_us(pattern.acceleration)
        pattern.move_anchor([0.1, 0.05], t_now=0.0, duration=1e6)  # always mid-move
        us_moving = _per_call_us(pattern.evaluate)
        print(
            f"{shape + ': VMP.evaluate (scalar, K=' + str(vmp.n_kernels) + ')':44s} {us_vmp:9.2f}"
        )
        print(f"{shape + ': WipingPattern.evaluate':44s} {us_pattern:9.2f}")
        print(f"{shape + ': WipingPattern.evaluate, anchor moving':44s} {us_moving:9.2f}")
        print(f"{shape + ': WipingPattern.acceleration':44s} {us_acc:9.2f}")
        print(
            f"  {shape}: pattern/VMP cost ratio {us_pattern / us_vmp:.2f}, "
            f"share of a 1 ms tick {us_pattern / 10:.2f} %, share of a 50 us step (20x real "
            f"time) {us_pattern / 50 * 100:.1f} %"
        )
        print(
            f"  {shape}: build (fit + table) {build_ms:.1f} ms, demo RMSE {rmse_mm:.3f} mm, "
            f"K={vmp.n_kernels}"
        )
    t_vec = np.linspace(0.0, 10.0, 10000)
    start = time.perf_counter()
    vmp.evaluate(t_vec)
    vec_us = (time.perf_counter() - start) / t_vec.size * 1e6
    print(f"{'VMP.evaluate vectorised, per sample (M=10000)':44s} {vec_us:9.2f}")


if __name__ == "__main__":
    main()
