"""Closed-loop demo: the reference controller with the bundle's DetectorRuntime, with events.

Each episode runs `sim_collect.runner.run_episode(..., detector=...)`: the runtime scores at the
dataset rate inside the 1 kHz loop and its flag switches NORMAL/ADAPTIVE/RECOVERY. Per episode
the demo writes a plot (force, score, A, mode, stiffness) and a summary entry: when the
controller first went ADAPTIVE relative to the event's onset, whether it was back in NORMAL at
the end, the least stiffness, ADAPTIVE entries before any event (false alarms) and whether it
got stuck (`sim_collect.closed_loop.stuck`). With a recording folder every episode is also written
as MCAP with a
manifest (`sim_collect.closed_loop.recording`): the stuck ones are the data for another mixture
member.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.errors import ExportError
from export.runtime.bundle import BUNDLE_FILE, atomic_write_json, sha256_file
from export.runtime.detection import Detection
from export.runtime.detector import DetectorRuntime
from pipeline.episode import EpisodeLog
from pipeline.schema import FORCE_NAMES, Mode, is_abnormal_event
from sim_collect.closed_loop.recording import EpisodeRecording
from sim_collect.closed_loop.recovery import judge_events
from sim_collect.closed_loop.stuck import judge_stuck
from sim_collect.closed_loop.summaries import DemoCounts, DemoEpisode, EventVerdict

DEMO_SCENARIOS = ("collision", "blocking", "dragging", "contact_loss", "flat")
# Its episodes also get the paper's Fig. 7 (`export.calibration.plots.plot_fig7`).
FIG7_SCENARIO = "sequence"


class RecordingDetector:
    """A Detector that delegates to a runtime and records each model tick's score."""

    def __init__(self, runtime: DetectorRuntime) -> None:
        self.runtime = runtime
        self.tick_ns: list[int] = []
        self.scores: list[float] = []

    @property
    def aux_names(self) -> tuple[str, ...]:
        """The controller signals the runtime's rules read (`DetectorRuntime.aux_names`)."""
        return self.runtime.aux_names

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
        aux: Sequence[float] | None = None,
    ) -> Detection:
        """Delegate one sample (command (C,) and aux (A,) included); record the score when a
        window was scored."""
        before = self.runtime.ticks
        det = self.runtime.update(t_ns, velocity_tool, force_tool, command, aux)
        if self.runtime.ticks != before:
            self.tick_ns.append(int(self.runtime.last_tick_ns or t_ns))
            self.scores.append(det.score)
        return det


def summarize(episode: EpisodeLog, name: str, grace_s: float | None = None) -> DemoEpisode:
    """Mode record of a closed-loop episode against its ground-truth events
    (`sim_collect.closed_loop.recovery.judge_events`): per-event detection, recovery and ADAPTIVE
    entries.

    Episode-level keys: `detected` (every event detected), `latency_ms` (the first event's),
    `back_to_normal` (every judgeable event back in NORMAL in time, the others NORMAL for good
    before the end; without events: the final mode is NORMAL), `adaptive_entries` (all of
    them), `false_alarms` (entries before the first event), `outside_entries` (entries away
    from every event), `chatter` (entries beyond the first per event; `chatter_after_release`
    those from the disturbance's release on) and `event_results`
    (the per-event verdicts).
    """
    t_s = (episode.t_ns - episode.t_ns[0]) / 1e9
    mode = episode.columns["mode"].astype(np.int64)
    verdicts = judge_events(episode, grace_s)
    results = verdicts["events"]
    events = [e for e in episode.events if is_abnormal_event(e.kind)]
    final_normal = bool(mode[-1] == Mode.NORMAL)

    def event_back(v: EventVerdict) -> bool:
        if v["judgeable"]:
            return bool(v["back_to_normal"])
        # Too short to judge in time: NORMAL for good before the end (or at the end when the
        # release is unknown).
        return v["back_s"] is not None if v["released_s"] is not None else final_normal

    back = all(event_back(v) for v in results) if results else final_normal
    return {
        "episode": name,
        "scenario": episode.metadata.get("scenario"),
        "events": [e.to_json() for e in events],
        "event_results": results,
        "onset_s": results[0]["start_s"] if results else None,
        "adaptive_entries": verdicts["adaptive_entries"],
        "false_alarms": verdicts["false_alarms"],
        "outside_entries": verdicts["outside_entries"],
        "chatter": verdicts["chatter"],
        "chatter_after_release": verdicts["chatter_after_release"],
        "detected": bool(results) and all(v["detected"] for v in results),
        "latency_ms": results[0]["latency_ms"] if results else None,
        "final_mode": Mode(int(mode[-1])).name,
        "back_to_normal": back,
        "min_stiffness_scale": float(np.min(episode.columns["stiffness_scale"])),
        "duration_s": float(t_s[-1]),
        "stability": episode.metadata.get("stability", {}),
    }


def episode_plan(
    scenarios: Sequence[str], episodes: int | None, seed: int
) -> list[tuple[str, int]]:
    """(scenario, seed) per episode: the scenarios cycled, seeds seed, seed + 1, ..."""
    n = len(scenarios) if episodes is None else episodes
    if not scenarios or n < 1:
        raise ExportError(f"demo: need at least one scenario and one episode (got {n})")
    return [(scenarios[i % len(scenarios)], seed + i) for i in range(n)]


_WORKER: dict[str, Any] = {}


def _init_worker(bundle_dir: str, out_dir: str, settings: dict[str, Any]) -> None:
    """One runtime per process (ONNX Runtime sessions are not shared across processes)."""
    _use_runtime(DetectorRuntime(bundle_dir), out_dir, settings)


def _use_runtime(runtime: DetectorRuntime, out_dir: str, settings: dict[str, Any]) -> None:
    _WORKER.update(
        runtime=runtime, recorder=RecordingDetector(runtime), out=Path(out_dir), **settings
    )


def _run_one(job: tuple[str, int]) -> tuple[DemoEpisode, EpisodeLog | None]:
    """Simulate one closed-loop episode; (summary entry, the episode when recording)."""
    from sim_collect.errors import SimulationError
    from sim_collect.runner import run_episode

    scenario, ep_seed = job
    w = _WORKER
    runtime: DetectorRuntime = w["runtime"]
    name = f"demo_{scenario}_{ep_seed}"
    faults = runtime.faults
    try:
        episode = run_episode(
            scenario, ep_seed, w["duration_s"], detector=w["recorder"], **w["overrides"]
        )
    except SimulationError as exc:
        return {"episode": name, "scenario": scenario, "seed": ep_seed, "error": str(exc)}, None
    entry = summarize(episode, name, w["grace_s"])
    verdict = judge_stuck(episode, w["grace_s"])
    entry["seed"] = ep_seed
    entry["stuck"] = verdict["stuck"]
    entry["judgeable"] = verdict["judgeable"]
    entry["stuck_check"] = verdict
    entry["detector_faults"] = runtime.faults - faults
    if w["plots"]:
        entry["plot"] = str(_plot(w["out"], name, episode, entry, w["recorder"]))
        if scenario == FIG7_SCENARIO:
            entry["fig7"] = str(_fig7(w["out"], name, episode, entry, runtime))
    return entry, episode if w["record"] else None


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
    jobs: int = 1,
    on_done: Callable[[DemoEpisode, int, int], None] | None = None,
) -> dict[str, Any]:
    """Run closed-loop episodes, write plots and summary.json into out_dir; return the summary.

    episodes: how many (scenarios cycled; default one per scenario). event_start_s: fixed event
    onset [s] (default: the scenario's random one). record_dir: also write every episode as MCAP
    with a manifest of stuck verdicts (`sim_collect.closed_loop.recording`). grace_s: see
    `sim_collect.closed_loop.stuck`.
    jobs: episodes simulated in parallel processes (one runtime each); results keep plan order.
    on_done(entry, done, total) is called as each episode finishes.
    """
    simulator = simulator_sha256()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = episode_plan(scenarios, episodes, seed)
    recording = EpisodeRecording(record_dir) if record_dir is not None else None
    overrides = {} if event_start_s is None else {"event_start_s": float(event_start_s)}
    settings = {
        "duration_s": duration_s,
        "overrides": overrides,
        "grace_s": grace_s,
        "plots": plots,
        "record": recording is not None,
    }
    runtime = DetectorRuntime(bundle_dir)  # a bad bundle fails here, in one line
    args = (str(bundle_dir), str(out), settings)
    results: list[DemoEpisode] = []
    try:
        if jobs <= 1 or len(plan) <= 1:
            _use_runtime(runtime, str(out), settings)
            done: Iterable[tuple[DemoEpisode, EpisodeLog | None]] = map(_run_one, plan)
            pool = None
        else:
            ctx = multiprocessing.get_context("forkserver")
            pool = ProcessPoolExecutor(
                max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=args
            )
            done = pool.map(_run_one, plan, chunksize=1)
        try:
            for entry, episode in done:
                if recording is not None:
                    if "error" in entry:
                        recording.failed.append(entry)
                    elif episode is not None:
                        entry["mcap"] = str(recording.add(episode, entry["episode"], entry))
                results.append(entry)
                if on_done is not None:
                    on_done(entry, len(results), len(plan))
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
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


def simulator_sources() -> list[Path]:
    """The files that decide what the simulated controller does: sim_collect/*.py and the
    runtime contract it follows (the Detection type and the gain law of eqs. 7/8); the
    closed-loop bookkeeping in sim_collect/closed_loop/ is not among them."""
    import sim_collect
    from export.runtime import detection, gain_law

    core = sorted(Path(sim_collect.__file__).parent.glob("*.py"))
    return [*core, Path(detection.__file__), Path(gain_law.__file__)]


def simulator_sha256() -> str:
    """sha256 over `simulator_sources()` (names and bytes): which controller ran the demo."""
    import hashlib

    h = hashlib.sha256()
    for path in simulator_sources():
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def counts_of(results: Sequence[DemoEpisode]) -> DemoCounts:
    """Counts of a demo: episodes run and failed; with events, detected (all their events),
    back to NORMAL, stuck; per event: detected, judgeable, back to NORMAL; ADAPTIVE entries per
    event episode, chatter, entries outside events and false alarms."""
    ok = [r for r in results if "error" not in r]
    with_events = [r for r in ok if r["events"]]
    per_event = [v for r in with_events for v in r.get("event_results", [])]
    judged = [v for v in per_event if v["judgeable"]]
    entries = sum(int(r["adaptive_entries"]) for r in with_events)
    return {
        "episodes": len(results),
        "failed": len(results) - len(ok),
        "with_events": len(with_events),
        "detected": sum(1 for r in with_events if r["detected"]),
        "back_to_normal": sum(1 for r in with_events if r["back_to_normal"]),
        "judgeable": sum(1 for r in ok if r["judgeable"]),
        "stuck": sum(1 for r in ok if r["stuck"]),
        "false_alarms": sum(int(r["false_alarms"]) for r in ok),
        "events": len(per_event),
        "events_detected": sum(1 for v in per_event if v["detected"]),
        "events_judgeable": len(judged),
        "events_back_to_normal": sum(1 for v in judged if v["back_to_normal"]),
        "adaptive_entries_per_event": entries / len(per_event) if per_event else 0.0,
        "chatter": sum(int(r.get("chatter", 0)) for r in ok),
        "chatter_after_release": sum(int(r.get("chatter_after_release", 0)) for r in ok),
        "outside_entries": sum(int(r.get("outside_entries", 0)) for r in ok),
    }


def _plot(
    out: Path, name: str, episode: EpisodeLog, entry: DemoEpisode, recorder: RecordingDetector
) -> Path:
    from export.calibration.plots import plot_closed_loop

    t0 = int(episode.t_ns[0])
    spans = _spans(episode, entry, to_release=False)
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
        plot_title(f"{name}: closed loop", entry),
    )


def plot_title(title: str, entry: Mapping[str, Any]) -> str:
    """The plot title, with a second line "STUCK: <reason>" when the episode got stuck (the
    episodes `adapt` trains the next member on are the ones to look at)."""
    if not entry.get("stuck"):
        return title
    reason = str(entry.get("stuck_check", {}).get("reason", "not back in NORMAL"))
    return f"{title}\nSTUCK: {reason}"


def _spans(
    episode: EpisodeLog, entry: DemoEpisode, to_release: bool
) -> list[tuple[str, float, float]]:
    """(kind, start, end) [s from the first sample] of the entry's events; with to_release the
    span ends at the physical end (`released_ns`) when it is known."""
    t0 = int(episode.t_ns[0])
    out = []
    for e in entry["events"]:
        end = (e.get("released_ns") or e["end_ns"]) if to_release else e["end_ns"]
        out.append((e["kind"], (e["start_ns"] - t0) / 1e9, (end - t0) / 1e9))
    return out


def _fig7(
    out: Path, name: str, episode: EpisodeLog, entry: DemoEpisode, runtime: DetectorRuntime
) -> Path:
    """The paper's Fig. 7 for one episode: the logged windows scored again by the full graph
    (band and member scores), beside the logged A, mode and stiffness."""
    from export.calibration.calibration_run import episode_outputs
    from export.calibration.plots import plot_fig7

    tick_s, force, outs = episode_outputs(runtime, episode, name)
    z = list(runtime.bundle.target_names).index("force.z")
    band = np.stack([outs["mean"][:, -1, z], outs["std"][:, -1, z]], axis=1)
    t0 = int(episode.t_ns[0])
    return plot_fig7(
        out / f"{name}_fig7.png",
        tick_s,
        force[:, z],
        band,
        outs["member_scores"],
        outs["score"],
        (episode.t_ns - t0) / 1e9,
        episode.columns["abnormal_score"],
        runtime.calibration.threshold,
        episode.columns["mode"],
        episode.columns["stiffness_scale"],
        _spans(episode, entry, to_release=True),
        plot_title(f"{name}: closed loop (Fig. 7), shaded from event start to release", entry),
    )
