"""Did the closed loop recover? Each abnormal event's detection, recovery and chatter.

Per event e (ground truth [start, end) and, when the simulator knows it, `released_ns`: when
the disturbance physically ended; else `end`):
- detected: the controller entered ADAPTIVE in [start, end + DETECT_GRACE_S) (the window
  `forcewatch evaluate` matches flags in); latency from start to that entry [ms];
- judgeable: the episode goes on, without a next event, at least `grace_s` past the release
  (grace = 1 / beta + 1 s by default: the RECOVERY ramp from zero gains plus a margin);
- back_to_normal: from release + grace to the next event's start (or the episode end) the mode is
  NORMAL throughout (full stiffness: NORMAL is entered only at k_max);
- back_s: seconds from the release until the mode is NORMAL for good within that span;
- adaptive_entries: ADAPTIVE entries from start to release + grace (1 is the right answer;
  `chatter` counts the entries beyond the first); entries_after_release: those of them from
  the release on (the recovery itself chattering; the others re-detect a disturbance that is
  still on: the controller left ADAPTIVE and met the tray, forearm or pull again). None
  without a release.
ADAPTIVE entries outside every event's [start, release + grace) are `outside_entries`; those
before the first event are the episode's false alarms.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.episode import EpisodeLog
from pipeline.schema import Mode, is_abnormal_event
from sim_collect.closed_loop.stuck import default_grace_s
from sim_collect.closed_loop.summaries import EventVerdict, EventVerdicts

DETECT_GRACE_S = 0.5  # s after an event's end where an ADAPTIVE entry still counts for it


def adaptive_entries(mode: NDArray[np.int64]) -> NDArray[np.int64]:
    """Indices (K,) where the mode switches into ADAPTIVE (from NORMAL or RECOVERY)."""
    prev = np.concatenate([[Mode.NORMAL], mode[:-1]])
    return np.flatnonzero((mode == Mode.ADAPTIVE) & (prev != Mode.ADAPTIVE))


def _after_release(mine: NDArray[np.float64], release: float | None) -> int | None:
    """Of an event's entry times (K,) [s], those from the release on, its first one (the
    detection) not counted; None without a release."""
    if release is None:
        return None
    return int(np.count_nonzero(mine[1:] >= release))


def judge_events(episode: EpisodeLog, grace_s: float | None = None) -> EventVerdicts:
    """Per-event verdicts (see the module docstring) and the episode's entry counts.

    Returns {"grace_s", "events": [...], "adaptive_entries", "false_alarms",
    "outside_entries", "chatter", "chatter_after_release"}; times in s from the episode start.
    """
    grace = default_grace_s(episode) if grace_s is None else float(grace_s)
    t0 = int(episode.t_ns[0])
    t_s = (episode.t_ns - t0) / 1e9
    duration = float(t_s[-1])
    mode = episode.columns["mode"].astype(np.int64)
    entries = t_s[adaptive_entries(mode)]
    events = sorted(
        (e for e in episode.events if is_abnormal_event(e.kind)), key=lambda e: e.start_ns
    )
    claimed = np.zeros(entries.shape[0], dtype=bool)
    out: list[EventVerdict] = []
    for j, e in enumerate(events):
        start, end = (e.start_ns - t0) / 1e9, (e.end_ns - t0) / 1e9
        released_ns = e.released_ns
        release = (released_ns - t0) / 1e9 if released_ns is not None else None
        span_end = (events[j + 1].start_ns - t0) / 1e9 if j + 1 < len(events) else duration
        hit = entries[(entries >= start) & (entries < end + DETECT_GRACE_S)]
        settle_until = (release if release is not None else end) + grace
        mine = (entries >= start) & (entries < min(settle_until, span_end))
        claimed |= mine
        verdict: EventVerdict = {
            "kind": e.kind,
            "start_s": start,
            "end_s": end,
            "released_s": release,
            "detected": bool(hit.size),
            "latency_ms": 1000.0 * float(hit[0] - start) if hit.size else None,
            "adaptive_entries": int(np.count_nonzero(mine)),
            "entries_after_release": _after_release(entries[mine], release),
            "judgeable": release is not None and span_end - release >= grace,
            "back_to_normal": None,
            "back_s": None,
        }
        if release is not None:
            span = (t_s >= release) & (t_s < span_end)
            off = span & (mode != Mode.NORMAL)
            last_off = float(t_s[np.flatnonzero(off)[-1]]) if off.any() else None
            if last_off is None:
                verdict["back_s"] = 0.0
            elif last_off + 2e-3 < span_end:  # NORMAL for good before the span ends
                verdict["back_s"] = last_off + 1e-3 - release
            if verdict["judgeable"]:
                late = span & (t_s >= release + grace)
                verdict["back_to_normal"] = bool(np.all(mode[late] == Mode.NORMAL))
        out.append(verdict)
    first = (events[0].start_ns - t0) / 1e9 if events else np.inf
    return {
        "grace_s": grace,
        "events": out,
        "adaptive_entries": int(entries.shape[0]),
        "false_alarms": int(np.count_nonzero(entries < first)),
        "outside_entries": int(np.count_nonzero(~claimed)),
        "chatter": int(sum(max(v["adaptive_entries"] - 1, 0) for v in out)),
        "chatter_after_release": int(sum(v["entries_after_release"] or 0 for v in out)),
    }
