"""The incremental-mixture loop's checks and reports (`forcewatch adapt`, `make adapt`).

- `check_members_unchanged`: every member of the old mixture is in the new one with
  byte-identical files (sha256 of model.safetensors and model.json on disk in both folders and
  as listed in both mixture.json files).
- `compare`: bundles run on the same closed-loop episodes (demo summary.json of
  `forcewatch demo`): episodes back to NORMAL, stuck, detection latency and false alarms in
  closed loop, and each bundle's calibration figures; `report_lines` prints it side by side.
- `member_share`: each member's likelihood share on dataset windows (the added member must
  carry real share on the windows it was trained for; ONNX Runtime, no torch).
The rest reads only JSON.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from export.errors import ExportError
from export.runtime.bundle import read_json, sha256_file
from sim_collect.closed_loop.summaries import AdaptComparison, BundleColumn, BundleFigures

MEMBER_FILES = ("model.safetensors", "model.json")


def check_members_unchanged(old_mixture: Path, new_mixture: Path) -> list[dict[str, str]]:
    """Each old member's files and listed hashes, equal in the new mixture; ExportError if not."""
    old = read_json(old_mixture, "mixture")
    new = read_json(new_mixture, "mixture")
    by_path = {str(m["path"]): m for m in new.get("members", [])}
    checked: list[dict[str, str]] = []
    for member in old.get("members", []):
        path = str(member["path"])
        if path not in by_path:
            raise ExportError(f"{new_mixture}: member {path} of {old_mixture} is missing")
        for key in ("weights_sha256", "card_sha256"):
            if by_path[path].get(key) != member.get(key):
                raise ExportError(f"{new_mixture}: member {path} lists another {key} than before")
        for name in MEMBER_FILES:
            a, b = old_mixture.parent / path / name, new_mixture.parent / path / name
            ha, hb = sha256_file(a), sha256_file(b)
            if ha != hb:
                raise ExportError(f"{b}: sha256 {hb[:12]} differs from {a} ({ha[:12]})")
            checked.append({"member": path, "file": name, "sha256": ha})
    if len(new.get("members", [])) <= len(old.get("members", [])):
        raise ExportError(f"{new_mixture}: no member was added to the {len(by_path)} of before")
    return checked


def _median(values: Sequence[float]) -> float | None:
    return statistics.median(values) if values else None


def closed_loop_figures(demo: dict[str, Any]) -> dict[str, Any]:
    """Figures of one demo summary: counts, final modes, latency, settle times per scenario."""
    ok = [e for e in demo["episodes"] if "error" not in e]
    events = [e for e in ok if e["events"]]
    lat = [float(e["latency_ms"]) for e in events if e["latency_ms"] is not None]
    judged = [e for e in ok if e.get("judgeable")]
    per_scenario: dict[str, dict[str, int]] = {}
    for e in ok:
        row = per_scenario.setdefault(
            str(e["scenario"]),
            {
                "episodes": 0,
                "back_to_normal": 0,
                "stuck": 0,
                "judgeable": 0,
                "events": 0,
                "events_detected": 0,
                "events_judgeable": 0,
                "events_back_to_normal": 0,
                "adaptive_entries": 0,
                "false_alarms": 0,
            },
        )
        verdicts = e.get("event_results", [])
        row["episodes"] += 1
        row["back_to_normal"] += int(bool(e["back_to_normal"]))
        row["stuck"] += int(bool(e.get("stuck")))
        row["judgeable"] += int(bool(e.get("judgeable")))
        row["events"] += len(verdicts)
        row["events_detected"] += sum(1 for v in verdicts if v["detected"])
        row["events_judgeable"] += sum(1 for v in verdicts if v["judgeable"])
        row["events_back_to_normal"] += sum(1 for v in verdicts if v["back_to_normal"])
        row["adaptive_entries"] += int(e["adaptive_entries"])
        row["false_alarms"] += int(e["false_alarms"])
    modes: dict[str, int] = {}
    for e in events:
        modes[e["final_mode"]] = modes.get(e["final_mode"], 0) + 1
    settle = [
        float(e["stuck_check"]["settle_s"])
        for e in judged
        if e["stuck_check"].get("settle_s") is not None and not e.get("stuck")
    ]
    return {
        "episodes": len(demo["episodes"]),
        "failed": len(demo["episodes"]) - len(ok),
        "with_events": len(events),
        "detected": sum(1 for e in events if e["detected"]),
        "back_to_normal": sum(1 for e in events if e["back_to_normal"]),
        "judgeable": len(judged),
        "stuck": sum(1 for e in judged if e.get("stuck")),
        "final_modes": modes,
        "latency_ms": {"median": _median(lat), "max": max(lat) if lat else None},
        "false_alarms": sum(int(e["false_alarms"]) for e in ok),
        "settle_s_median_unstuck": _median(settle),
        **{
            k: demo.get("counts", {}).get(k)
            for k in (
                "events",
                "events_detected",
                "events_judgeable",
                "events_back_to_normal",
                "adaptive_entries_per_event",
                "chatter",
                "outside_entries",
            )
        },
        "per_scenario": per_scenario,
    }


def bundle_figures(bundle: Path) -> BundleFigures:
    """Members and calibration figures of a calibrated bundle."""
    manifest = read_json(bundle / "bundle.json", "bundle manifest")
    cal = read_json(bundle / "calibration.json", "calibration")
    fig = cal.get("figures") or {}
    return {
        "bundle": str(bundle),
        "members": len(manifest["members"]),
        "member_weights": [float(m["weight"]) for m in manifest["members"]],
        "score_reference": cal.get("score_reference"),
        "threshold": cal.get("threshold"),
        "events": fig.get("n_events"),
        "misses": fig.get("misses"),
        "latency_ms": fig.get("detection_latency_ms"),
        "false_alarms_normal": fig.get("false_alarms_normal"),
        "false_alarms_per_hour_normal": fig.get("false_alarms_per_hour_normal"),
        "false_alarms_outside_events": fig.get("false_alarms_outside_events"),
        "normal_minutes": (fig["normal_hours"] * 60.0) if "normal_hours" in fig else None,
    }


def compare(recording: Path, runs: Sequence[tuple[Path, Path]]) -> AdaptComparison:
    """The comparison object: the training recording's counts and one column per bundle."""
    rec = read_json(recording, "recording manifest")
    columns: list[BundleColumn] = []
    for bundle, demo_dir in runs:
        demo = read_json(demo_dir / "summary.json", "demo summary")
        columns.append(
            BundleColumn(
                **bundle_figures(bundle),
                demo=str(demo_dir),
                seed=demo.get("seed"),
                simulator_sha256=demo.get("simulator_sha256"),
                closed_loop=closed_loop_figures(demo),
            )
        )
    seeds = {c["seed"] for c in columns}
    sims = {c["simulator_sha256"] for c in columns}
    return {
        "recording": {
            "manifest": str(recording),
            "seed": rec.get("seed"),
            "simulator_sha256": rec.get("simulator_sha256"),
            **rec["counts"],
        },
        "same_episodes": len(seeds) == 1,
        "same_simulator": len(sims) == 1 and rec.get("simulator_sha256") in sims,
        "bundles": columns,
    }


def _f(value: Any, spec: str = ".0f", unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


def report_lines(comparison: dict[str, Any]) -> list[str]:
    """Side-by-side text table of a comparison."""
    rec = comparison["recording"]
    cols = comparison["bundles"]
    lines = [
        f"adapt: member 2 trained on {rec['stuck']} stuck of {rec['episodes']} closed-loop "
        f"episodes with bundle 1 ({rec['judgeable']} judgeable; {rec['manifest']})",
    ]
    if not comparison["same_episodes"]:
        lines.append("warning: the bundles' demos ran on different seeds")
    if not comparison.get("same_simulator", True):
        lines.append(
            "warning: sim_collect changed between the recording and the demos "
            "(simulator_sha256 differs); rerun `make adapt` for a like-for-like comparison"
        )
    width = 24

    def row(label: str, cells: Sequence[str]) -> str:
        return f"  {label:<{width}}" + "".join(f"{c:>22}" for c in cells)

    lines.append(row("", [f"{c['members']} member(s)" for c in cols]))
    cl = [c["closed_loop"] for c in cols]
    lines += [
        row("bundle", [Path(c["bundle"]).name for c in cols]),
        row("episodes (failed)", [f"{x['episodes']} ({x['failed']})" for x in cl]),
        row("back to NORMAL at end", [f"{x['back_to_normal']} / {x['with_events']}" for x in cl]),
        row("stuck / judgeable", [f"{x['stuck']} / {x['judgeable']}" for x in cl]),
        row(
            "final modes",
            [
                " ".join(f"{k[0]}{v}" for k, v in sorted(x["final_modes"].items())) or "-"
                for x in cl
            ],
        ),
        row("detected", [f"{x['detected']} / {x['with_events']}" for x in cl]),
        row(
            "latency median/max",
            [f"{_f(x['latency_ms']['median'])}/{_f(x['latency_ms']['max'])} ms" for x in cl],
        ),
        row("false alarms (demo)", [str(x["false_alarms"]) for x in cl]),
        row("settle after event", [_f(x["settle_s_median_unstuck"], ".2f", " s") for x in cl]),
        row("events detected", [f"{x['events_detected']} / {x['events']}" for x in cl]),
        row(
            "events back in time",
            [f"{x['events_back_to_normal']} / {x['events_judgeable']}" for x in cl],
        ),
        row("ADAPTIVE entries/event", [_f(x["adaptive_entries_per_event"], ".2f") for x in cl]),
        row("chatter / outside", [f"{x['chatter']} / {x['outside_entries']}" for x in cl]),
        "  per scenario: events detected, back in time / judgeable, stuck / judgeable episodes, "
        "false alarms",
    ]
    scenarios = sorted({s for x in cl for s in x["per_scenario"]})
    for s in scenarios:
        cells = []
        for x in cl:
            r = x["per_scenario"].get(s)
            cells.append(
                "-"
                if r is None
                else f"D{r['events_detected']}/{r['events']} N{r['events_back_to_normal']}/"
                f"{r['events_judgeable']} S{r['stuck']}/{r['judgeable']} F{r['false_alarms']}"
            )
        lines.append(row(f"  {s}", cells))
    lines += [
        row("calib. reference", [_f(c["score_reference"], ".1f", " nat") for c in cols]),
        row("calib. threshold", [_f(c["threshold"], ".2f", " nat*s") for c in cols]),
        row("calib. misses", [f"{c['misses']} / {c['events']}" for c in cols]),
        row(
            "calib. latency med/max",
            [
                f"{_f((c['latency_ms'] or {}).get('median'))}/"
                f"{_f((c['latency_ms'] or {}).get('max'))} ms"
                for c in cols
            ],
        ),
        row(
            "calib. false alarms",
            [f"{c['false_alarms_normal']} in {_f(c['normal_minutes'], '.1f')} min" for c in cols],
        ),
        row("  outside events", [str(c["false_alarms_outside_events"]) for c in cols]),
    ]
    lines.append(
        "  (back in time: NORMAL from 1/beta + 1 s after the disturbance's physical end until "
        "the next event; stuck: out of NORMAL after that, or compliant without any event)"
    )
    return lines


def member_share(bundle: Path, dataset: Path, split: str) -> dict[str, Any]:
    """Likelihood share of each member on a dataset split's windows.

    share_m(window) = w_m p_m / sum_k w_k p_k, from the bundle's `member_scores` (log p_m per
    window) and the manifest's weights: how much of the mixture's likelihood each member
    carries. Returns {"bundle", "dataset", "split", "windows", "mean_share": [M],
    "dominant_fraction": [M] (fraction of windows where member m has the largest share)}.
    """
    import numpy as np

    from export.runtime.detector import DetectorRuntime
    from pipeline.window_dataset import WindowDataset

    runtime = DetectorRuntime(bundle)
    data = WindowDataset.open(dataset).split(split)
    velocity, force = data.windows()
    out = runtime.score_windows(velocity, force, data.command_windows())
    weights = np.array([float(m["weight"]) for m in runtime.bundle.members])
    logp = out["member_scores"].astype(np.float64) + np.log(weights)[None, :]
    logp -= logp.max(axis=1, keepdims=True)
    share = np.exp(logp)
    share /= share.sum(axis=1, keepdims=True)
    dominant = np.bincount(np.argmax(share, axis=1), minlength=share.shape[1]) / len(share)
    return {
        "bundle": str(bundle),
        "dataset": str(dataset),
        "split": split,
        "windows": int(share.shape[0]),
        "mean_share": [float(x) for x in share.mean(axis=0)],
        "dominant_fraction": [float(x) for x in dominant],
    }


def share_lines(shares: Sequence[dict[str, Any]]) -> list[str]:
    """Text table of `member_share` results, one row per dataset split."""
    lines = ["likelihood share per member (mean over windows; dominant: share of windows led)"]
    for r in shares:
        mean = " ".join(f"{x:.3f}" for x in r["mean_share"])
        dom = " ".join(f"{x:.3f}" for x in r["dominant_fraction"])
        lines.append(
            f"  {Path(r['dataset']).name}/{r['split']:<6} {r['windows']:>7} windows  "
            f"mean [{mean}]  dominant [{dom}]"
        )
    return lines
