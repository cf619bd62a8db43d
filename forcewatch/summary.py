"""The short summary `make all` ends with: calibration figures, demo outcomes, plot paths.

`forcewatch report BUNDLE DEMO_DIR` reads only calibration.json, bundle.json, the demo's
summary.json and the reports named in `SummaryInputs` (evaluate, adapt comparison and member
shares, `sequence` demos): no torch, no simulation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any


def _fmt(value: Any, spec: str = ".0f", unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


@dataclass(frozen=True)
class SummaryInputs:
    """The reports a summary adds, each only when its file exists.

    evaluate: `forcewatch evaluate --json` files; adapt / share: `forcewatch adapt compare` and
    `adapt share` JSON; sequence: demo summary.json files of `sequence` runs; calibration_plots:
    the folder `calibrate --reports` drew into.
    """

    evaluate: tuple[Path, ...] = ()
    adapt: Path | None = None
    share: Path | None = None
    sequence: tuple[Path, ...] = ()
    calibration_plots: Path | None = None


def summary_lines(
    bundle: Path, demo_dir: Path, inputs: SummaryInputs = SummaryInputs()
) -> list[str]:
    """Lines of the end-of-pipeline summary, with the reports of `inputs` that exist."""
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
    cal_plots = inputs.calibration_plots
    plots = sorted(cal_plots.glob("*.png")) if cal_plots is not None and cal_plots.is_dir() else []
    plots += sorted(demo_dir.glob("*.png"))
    lines += [f"plot {p}" for p in plots]
    for evaluated in (p for p in inputs.evaluate if p.is_file()):
        from export.calibration.evaluate import format_tables

        result = json.loads(evaluated.read_text())
        lines.append(f"evaluate {result['bundle']} on unseen episodes ({evaluated}):")
        lines += format_tables(result)
    if inputs.adapt is not None and inputs.adapt.is_file():
        from forcewatch.incremental import report_lines, share_lines

        lines += report_lines(json.loads(inputs.adapt.read_text()))
        lines.append(f"adapt comparison {inputs.adapt}")
        if inputs.share is not None and inputs.share.is_file():
            lines += share_lines(json.loads(inputs.share.read_text())["shares"])
    for summary_file in (p for p in inputs.sequence if p.is_file()):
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
