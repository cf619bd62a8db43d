"""Closed-loop demo: the reference controller with the bundle's DetectorRuntime, with events.

Each episode runs `sim_collect.runner.run_episode(..., detector=...)`: the runtime scores at the
dataset rate inside the 1 kHz loop and its flag switches NORMAL/ADAPTIVE/RECOVERY. Per episode
the demo writes a plot (force, score, A, mode, stiffness) and a summary entry: when the
controller first went ADAPTIVE relative to the event's onset, whether it was back in NORMAL at
the end, the least stiffness, ADAPTIVE entries before any event (false alarms) and whether it
got stuck (`export.stuck`). With a recording folder every episode is also written as MCAP with a
manifest (`export.recording`): the stuck ones are the data for another mixture member.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.bundle import BUNDLE_FILE, atomic_write_json, sha256_file
from export.errors import ExportError
from export.recording import EpisodeRecording
from export.runtime import DetectorRuntime
from export.stuck import judge_stuck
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
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
    ) -> Detection:
        """Delegate one sample (command (C,) included); record the score when a window was
        scored."""
        before = self.runtime.ticks
        det = self.runtime.update(t_ns, velocity_tool, force_tool, command)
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


def episode_plan(
    scenarios: Sequence[str], episodes: int | None, seed: int
) -> list[tuple[str, int]]:
    """(scenario, seed) per episode: the scenarios cycled, seeds seed, seed + 1, ..."""
    n = len(scenarios) if episodes is None else episodes
    if not scenarios or n < 1:
        raise ExportError(f"demo: need at least one scenario and one episode (got {n})")
    return [(scenarios[i % len(scenarios)], seed + i) for i in range(n)]


def run_demo(
    bundle_dir: Path | str,
    out_dir: Path | str,
    *,
    scenarios: Sequence[str] = DEMO_SCENARIOS,
    duration_s: float = 10.0,
    seed: int = 7,
    episodes: int | None = None,
    event_start_s: float | None = None,
    record_dir: Path | str | None = None,
    grace_s: float | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Run closed-loop episodes, write plots and summary.json into out_dir; return the summary.

    episodes: how many (scenarios cycled; default one per scenario). event_start_s: fixed event
    onset [s] (default: the scenario's random one). record_dir: also write every episode as MCAP
    with a manifest of stuck verdicts (`export.recording`). grace_s: see `export.stuck`.
    """
    from sim_collect.errors import SimulationError
    from sim_collect.runner import run_episode

    simulator = simulator_sha256()  # the sources just imported, before any episode runs
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = episode_plan(scenarios, episodes, seed)
    runtime = DetectorRuntime(bundle_dir)
    recorder = RecordingDetector(runtime)
    recording = EpisodeRecording(record_dir) if record_dir is not None else None
    overrides = {} if event_start_s is None else {"event_start_s": float(event_start_s)}
    results: list[dict[str, Any]] = []
    try:
        for scenario, ep_seed in plan:
            name = f"demo_{scenario}_{ep_seed}"
            try:
                episode = run_episode(scenario, ep_seed, duration_s, detector=recorder, **overrides)
            except SimulationError as exc:
                failed = {"episode": name, "scenario": scenario, "seed": ep_seed, "error": str(exc)}
                results.append(failed)
                if recording is not None:
                    recording.failed.append(failed)
                continue
            entry = summarize(episode, name)
            verdict = judge_stuck(episode, grace_s)
            entry["stuck"] = verdict["stuck"]
            entry["judgeable"] = verdict["judgeable"]
            entry["stuck_check"] = verdict
            entry["detector_faults"] = runtime.faults
            if plots:
                entry["plot"] = str(_plot(out, name, episode, entry, recorder))
            if recording is not None:
                entry["mcap"] = str(recording.add(episode, name, entry))
            results.append(entry)
        info = {
            "bundle": str(bundle_dir),
            "bundle_sha256": sha256_file(Path(bundle_dir) / BUNDLE_FILE),
            "duration_s": duration_s,
            "event_start_s": event_start_s,
            "scenarios": list(scenarios),
            "seed": seed,
            "simulator_sha256": simulator,
        }
        summary = {**info, "counts": counts_of(results), "episodes": results}
        if recording is not None:
            summary["recording"] = str(recording.finish(info))
    except BaseException:
        if recording is not None:
            recording.abort()
        raise
    atomic_write_json(out / "summary.json", summary)
    return summary


def simulator_sha256() -> str:
    """sha256 over the simulator's sources (sim_collect/*.py): which controller ran the demo."""
    import hashlib

    import sim_collect

    h = hashlib.sha256()
    for path in sorted(Path(sim_collect.__file__).parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def counts_of(results: Sequence[dict[str, Any]]) -> dict[str, int]:
    """Episode counts of a demo: run, failed, with events, detected, back to NORMAL, stuck."""
    ok = [r for r in results if "error" not in r]
    with_events = [r for r in ok if r["events"]]
    return {
        "episodes": len(results),
        "failed": len(results) - len(ok),
        "with_events": len(with_events),
        "detected": sum(1 for r in with_events if r["detected"]),
        "back_to_normal": sum(1 for r in with_events if r["back_to_normal"]),
        "judgeable": sum(1 for r in ok if r["judgeable"]),
        "stuck": sum(1 for r in ok if r["stuck"]),
        "false_alarms": sum(int(r["false_alarms"]) for r in ok),
    }


def _plot(
    out: Path, name: str, episode: EpisodeLog, entry: dict[str, Any], recorder: RecordingDetector
) -> Path:
    from export.plots import plot_closed_loop

    t0 = int(episode.t_ns[0])
    spans = [
        (e["kind"], (e["start_ns"] - t0) / 1e9, (e["end_ns"] - t0) / 1e9) for e in entry["events"]
    ]
    return plot_closed_loop(
        out / f"{name}.png",
        (episode.t_ns - t0) / 1e9,
        episode.stack(list(FORCE_NAMES)),
        episode.columns["target_force.z"],
        (np.asarray(recorder.tick_ns) - t0) / 1e9,
        np.asarray(recorder.scores),
        episode.columns["abnormal_score"],
        recorder.runtime.calibration.threshold,
        episode.columns["mode"],
        episode.columns["stiffness_scale"],
        spans,
        f"{name}: closed loop",
    )
