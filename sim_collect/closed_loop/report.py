"""The short summary `make all` ends with: calibration figures, demo outcomes, plot paths.

Run as `python -m sim_collect.closed_loop.report BUNDLE DEMO_DIR`; reads only calibration.json,
bundle.json,
the demo's summary.json and, when present, `make evaluate`'s build/reports/evaluate/*.json and
`make adapt`'s build/reports/adapt/comparison.json and share.json, and the `sequence` demos
under build/reports/sequence (no torch, no simulation).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def _fmt(value: Any, spec: str = ".0f", unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


ADAPT_COMPARISON = Path("build/reports/adapt/comparison.json")
EVALUATE_DIR = Path("build/reports/evaluate")
SEQUENCE_DIR = Path("build/reports/sequence")


def summary_lines(bundle: Path, demo_dir: Path, adapt_file: Path = ADAPT_COMPARISON) -> list[str]:
    """Lines of the end-of-pipeline summary (with `make adapt`'s comparison when it exists)."""
    manifest = json.loads((bundle / "bundle.json").read_text())
    cal = json.loads((bundle / "calibration.json").read_text())
    fig, meth = cal.get("figures") or {}, cal.get("method") or {}
    if "n_events" not in fig or "n_normal_episodes" not in meth:
        return [
            f"bundle {bundle}: calibration.json holds no calibration figures "
            "(not written by `forcewatch calibrate`)"
        ]
    lat = fig["detection_latency_ms"]
    lines = [
        f"bundle {bundle}: {len(manifest['members'])} member(s), L={manifest['L']}, "
        f"{manifest['rate_hz']:g} Hz, exporter {manifest['export']['exporter']} "
        f"(opset {manifest['export']['opset']})",
        f"calibration: reference {cal['score_reference']:.2f} nat, threshold "
        f"{cal['threshold']:.3f} nat*s from {meth['n_normal_episodes']} normal episodes "
        f"(alpha per episode guaranteed {meth['alpha_guaranteed']:.3f})",
        f"held-out: {fig['n_events']} events, {fig['misses']} missed, detection latency "
        f"median {_fmt(lat['median'], unit=' ms')}, max {_fmt(lat['max'], unit=' ms')}; "
        f"false alarms {fig['false_alarms_normal']} in {fig['normal_hours'] * 60:.1f} min "
        f"of normal episodes ({_fmt(fig['false_alarms_per_hour_normal'], '.1f')}/h)",
    ]
    demo_file = demo_dir / "summary.json"
    if demo_file.is_file():
        demo = json.loads(demo_file.read_text())
        for ep in demo["episodes"]:
            if "error" in ep:
                lines.append(f"demo {ep['episode']}: simulation failed ({ep['error']})")
                continue
            lines.append(
                f"demo {ep['episode']}: detected {'yes' if ep['detected'] else 'no'}"
                f" (latency {_fmt(ep['latency_ms'], unit=' ms')}), back to NORMAL "
                f"{'yes' if ep['back_to_normal'] else 'no'}, ADAPTIVE entries "
                f"{ep['adaptive_entries']}, false alarms {ep['false_alarms']}, min stiffness "
                f"{ep['min_stiffness_scale']:.2f}, final mode {ep['final_mode']}"
            )
    plots = (
        sorted(Path("build/reports/calibration").glob("*.png"))
        if Path("build/reports/calibration").is_dir()
        else []
    )
    plots += sorted(demo_dir.glob("*.png"))
    lines += [f"plot {p}" for p in plots]
    for name in ("sim", "sim2"):
        evaluated = EVALUATE_DIR / f"{name}.json"
        if evaluated.is_file():
            from export.calibration.evaluate import format_tables

            lines.append(f"evaluate build/bundles/{name} on unseen episodes ({evaluated}):")
            lines += format_tables(json.loads(evaluated.read_text()))
    if adapt_file.is_file():
        from sim_collect.closed_loop.adapt import report_lines, share_lines

        lines += report_lines(json.loads(adapt_file.read_text()))
        lines.append(f"adapt comparison {adapt_file}")
        share_file = adapt_file.parent / "share.json"
        if share_file.is_file():
            lines += share_lines(json.loads(share_file.read_text())["shares"])
    for summary_file in sorted(SEQUENCE_DIR.glob("*/summary.json")):
        lines += sequence_lines(json.loads(summary_file.read_text()), summary_file)
    return lines


def sequence_lines(summary: dict[str, Any], path: Path) -> list[str]:
    """One line per `sequence` episode of a demo summary: events detected and back in NORMAL,
    ADAPTIVE entries, final mode and the Fig. 7 plot."""
    lines = []
    for ep in summary["episodes"]:
        if "error" in ep:
            lines.append(f"sequence {ep['episode']} ({path}): simulation failed ({ep['error']})")
            continue
        res = ep["event_results"]
        judged = [v for v in res if v["judgeable"]]
        lines.append(
            f"sequence {ep['episode']} with {Path(summary['bundle']).name}: "
            f"{ep['duration_s']:.0f} s, {sum(v['detected'] for v in res)}/{len(res)} events "
            f"detected, {sum(bool(v['back_to_normal']) for v in judged)}/{len(judged)} back in "
            f"NORMAL in time, {ep['adaptive_entries']} ADAPTIVE entries, final mode "
            f"{ep['final_mode']}; Fig. 7 {ep.get('fig7', 'not drawn')}"
        )
    return lines


def main(argv: list[str]) -> int:
    """Print the summary of bundle argv[0] and demo folder argv[1]."""
    if len(argv) != 2:
        print("usage: python -m sim_collect.closed_loop.report BUNDLE DEMO_DIR", file=sys.stderr)
        return 2
    for line in summary_lines(Path(argv[0]), Path(argv[1])):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
