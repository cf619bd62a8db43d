"""Closed-loop demo: the reference controller with the bundle's DetectorRuntime, with events.

Each episode runs `sim_collect.runner.run_episode(..., detector=...)`: the runtime scores at the
dataset rate inside the 1 kHz loop and its flag switches NORMAL/ADAPTIVE/RECOVERY. Per episode
the demo writes a plot (force, score, A, mode, stiffness) and a summary entry: when the
controller first went ADAPTIVE relative to the event's onset, whether it was back in NORMAL at
the end, the least stiffness, and ADAPTIVE entries before any event (false alarms).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.bundle import atomic_write_json
from export.runtime import DetectorRuntime
from pipeline.episode import EpisodeLog
from pipeline.schema import FORCE_NAMES, Mode, is_abnormal_event
from sim_collect.detection import Detection

DEMO_SCENARIOS = ("collision", "dragging", "contact_loss", "flat")


class RecordingDetector:
    """A Detector that delegates to a runtime and records each model tick's score."""

    def __init__(self, runtime: DetectorRuntime) -> None:
        self.runtime = runtime
        self.tick_ns: list[int] = []
        self.scores: list[float] = []

    def reset(self) -> None:
        """Reset the runtime and the record."""
        self.runtime.reset()
        self.tick_ns.clear()
        self.scores.clear()

    def update(
        self, t_ns: int, velocity_tool: NDArray[np.float64], force_tool: NDArray[np.float64]
    ) -> Detection:
        """Delegate one sample; record the score when a window was scored."""
        before = self.runtime.ticks
        det = self.runtime.update(t_ns, velocity_tool, force_tool)
        if self.runtime.ticks != before:
            self.tick_ns.append(int(self.runtime.last_tick_ns or t_ns))
            self.scores.append(det.score)
        return det


def summarize(episode: EpisodeLog, name: str) -> dict[str, Any]:
    """Mode transitions of a closed-loop episode against its ground-truth events."""
    t_s = (episode.t_ns - episode.t_ns[0]) / 1e9
    mode = episode.columns["mode"].astype(np.int64)
    entries = np.flatnonzero(np.diff(np.concatenate([[Mode.NORMAL], mode])) != 0)
    adaptive_at = [float(t_s[i]) for i in entries if mode[i] == Mode.ADAPTIVE]
    events = [e for e in episode.events if is_abnormal_event(e.kind)]
    onset = (events[0].start_ns - int(episode.t_ns[0])) / 1e9 if events else None
    before = [t for t in adaptive_at if onset is None or t < onset]
    after = [t for t in adaptive_at if onset is not None and t >= onset]
    return {
        "episode": name,
        "scenario": episode.metadata.get("scenario"),
        "events": [e.to_json() for e in events],
        "onset_s": onset,
        "adaptive_entries": len(adaptive_at),
        "false_alarms": len(before),
        "detected": bool(after),
        "latency_ms": 1000.0 * (after[0] - onset) if after and onset is not None else None,
        "final_mode": Mode(int(mode[-1])).name,
        "back_to_normal": bool(mode[-1] == Mode.NORMAL),
        "min_stiffness_scale": float(np.min(episode.columns["stiffness_scale"])),
        "duration_s": float(t_s[-1]),
    }


def run_demo(
    bundle_dir: Path | str,
    out_dir: Path | str,
    *,
    scenarios: Sequence[str] = DEMO_SCENARIOS,
    duration_s: float = 10.0,
    seed: int = 7,
) -> dict[str, Any]:
    """Run closed-loop episodes, write plots and summary.json into out_dir; return the summary."""
    from export.plots import plot_closed_loop
    from sim_collect.errors import SimulationError
    from sim_collect.runner import run_episode

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runtime = DetectorRuntime(bundle_dir)
    recorder = RecordingDetector(runtime)
    results: list[dict[str, Any]] = []
    for i, scenario in enumerate(scenarios):
        name = f"demo_{scenario}_{seed + i}"
        try:
            episode = run_episode(scenario, seed + i, duration_s, detector=recorder)
        except SimulationError as exc:
            results.append({"episode": name, "scenario": scenario, "error": str(exc)})
            continue
        entry = summarize(episode, name)
        t0 = int(episode.t_ns[0])
        spans = [
            (e["kind"], (e["start_ns"] - t0) / 1e9, (e["end_ns"] - t0) / 1e9)
            for e in entry["events"]
        ]
        plot = plot_closed_loop(
            out / f"{name}.png",
            (episode.t_ns - t0) / 1e9,
            episode.stack(list(FORCE_NAMES)),
            episode.columns["target_force.z"],
            (np.asarray(recorder.tick_ns) - t0) / 1e9,
            np.asarray(recorder.scores),
            episode.columns["abnormal_score"],
            runtime.calibration.threshold,
            episode.columns["mode"],
            episode.columns["stiffness_scale"],
            spans,
            f"{name}: closed loop",
        )
        entry["plot"] = str(plot)
        entry["detector_faults"] = runtime.faults
        results.append(entry)
    summary = {"bundle": str(bundle_dir), "duration_s": duration_s, "episodes": results}
    atomic_write_json(out / "summary.json", summary)
    return summary
