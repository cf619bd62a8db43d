"""Per-event closed-loop verdicts (sim_collect.closed_loop.recovery) on synthetic mode records with
known answers."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.episode import EpisodeLog, Event
from pipeline.schema import Mode
from sim_collect.closed_loop.demo import counts_of, plot_title, summarize
from sim_collect.closed_loop.recovery import judge_events

S = 1_000_000_000  # ns per s


def _episode(mode: list[tuple[float, Mode]], end_s: float, events: list[Event]) -> EpisodeLog:
    """A 1 kHz episode of end_s seconds whose mode switches at the given times [s]."""
    t_ns = np.arange(round(end_s * 1000), dtype=np.int64) * 1_000_000
    codes = np.zeros(t_ns.size)
    for start, m in mode:
        codes[t_ns >= start * 1e9] = float(m)
    sigma = np.where(codes == Mode.NORMAL, 1.0, 0.5)
    cols = {"mode": codes, "stiffness_scale": sigma}
    return EpisodeLog(t_ns=t_ns, columns=cols, events=events, metadata={"scenario": "sequence"})


def test_two_events_each_detected_and_back_in_time() -> None:
    events = [
        Event("collision", 3 * S, 4 * S, released_ns=5 * S),
        Event("dragging", 12 * S, 14 * S, released_ns=14 * S),
    ]
    modes = [
        (3.02, Mode.ADAPTIVE),
        (5.1, Mode.RECOVERY),
        (7.7, Mode.NORMAL),
        (12.4, Mode.ADAPTIVE),
        (14.1, Mode.RECOVERY),
        (16.7, Mode.NORMAL),
    ]
    v = judge_events(_episode(modes, 20, events))
    assert v["grace_s"] == pytest.approx(3.5)
    first, second = v["events"]
    assert first["detected"] and first["latency_ms"] == pytest.approx(20.0, abs=1.0)
    assert first["judgeable"] and first["back_to_normal"]
    assert first["back_s"] == pytest.approx(2.7, abs=2e-3)
    assert second["latency_ms"] == pytest.approx(400.0, abs=1.0) and second["back_to_normal"]
    assert v["adaptive_entries"] == 2 and v["chatter"] == 0
    assert v["false_alarms"] == 0 and v["outside_entries"] == 0
    # The dragging's one entry (its detection) is not chatter, though its release is not later.
    assert first["entries_after_release"] == second["entries_after_release"] == 0
    assert v["chatter_after_release"] == 0


def test_chatter_late_return_and_alarms_are_counted() -> None:
    events = [Event("blocking", 3 * S, 5 * S, released_ns=5 * S)]
    modes = [
        (1.0, Mode.ADAPTIVE),  # a false alarm before the event
        (1.3, Mode.RECOVERY),
        (2.0, Mode.NORMAL),
        (3.05, Mode.ADAPTIVE),
        (4.0, Mode.RECOVERY),
        (4.5, Mode.ADAPTIVE),  # chatter: back in before the obstacle left
        (5.3, Mode.RECOVERY),
        (9.5, Mode.NORMAL),  # later than release + 3.5 s
        (12.0, Mode.ADAPTIVE),  # an alarm away from the event
        (12.2, Mode.RECOVERY),
        (14.9, Mode.NORMAL),
    ]
    ep = _episode(modes, 16, events)
    v = judge_events(ep)
    (e,) = v["events"]
    assert e["detected"] and e["adaptive_entries"] == 2 and v["chatter"] == 1
    # The re-entry at 4.5 s met the forearm still there: chatter, but not after the release.
    assert e["entries_after_release"] == 0 and v["chatter_after_release"] == 0
    assert e["judgeable"] and e["back_to_normal"] is False
    # back_s: NORMAL for good only from 14.9 s on (the outside alarm counts too).
    assert e["back_s"] == pytest.approx(14.9 - 5.0, abs=2e-3)
    assert v["false_alarms"] == 1 and v["outside_entries"] == 2 and v["adaptive_entries"] == 4
    summary = summarize(ep, "x")
    assert summary["back_to_normal"] is False and summary["chatter"] == 1
    counts = counts_of([{**summary, "stuck": True, "judgeable": True}])
    assert counts["events"] == 1 and counts["events_back_to_normal"] == 0
    assert counts["adaptive_entries_per_event"] == 4.0
    assert counts["chatter"] == 1 and counts["chatter_after_release"] == 0


def test_chatter_after_the_release_is_told_apart() -> None:
    # Detected, RECOVERY before the tray is taken away, back in at 4.6 s (still there) and at
    # 6.0 s (after the release at 5 s: the recovery itself chatters).
    events = [Event("collision", 3 * S, 4 * S, released_ns=5 * S)]
    modes = [
        (3.01, Mode.ADAPTIVE),
        (4.2, Mode.RECOVERY),
        (4.6, Mode.ADAPTIVE),
        (5.2, Mode.RECOVERY),
        (6.0, Mode.ADAPTIVE),
        (6.4, Mode.RECOVERY),
        (8.0, Mode.NORMAL),
    ]
    v = judge_events(_episode(modes, 14, events))
    (e,) = v["events"]
    assert e["adaptive_entries"] == 3 and v["chatter"] == 2
    assert e["entries_after_release"] == 1 and v["chatter_after_release"] == 1
    assert summarize(_episode(modes, 14, events), "z")["chatter_after_release"] == 1
    # Unknown release (the tray stays): no split.
    (e,) = judge_events(_episode(modes, 14, [Event("collision", 3 * S, 4 * S)]))["events"]
    assert e["entries_after_release"] is None


def test_missed_event_and_one_too_short_to_judge() -> None:
    events = [Event("contact_loss", 3 * S, int(3.2 * S), released_ns=int(3.2 * S))]
    ep = _episode([], 5, events)  # never left NORMAL: missed, but back (never away)
    (e,) = judge_events(ep)["events"]
    assert not e["detected"] and e["latency_ms"] is None
    assert not e["judgeable"] and e["back_to_normal"] is None and e["back_s"] == 0.0
    # An event whose physical end is unknown (the obstacle stays): never judgeable.
    stays = Event("collision", 3 * S, 4 * S)
    ep = _episode([(3.1, Mode.ADAPTIVE)], 12, [stays])
    (e,) = judge_events(ep)["events"]
    assert e["released_s"] is None and not e["judgeable"] and e["back_s"] is None
    assert summarize(ep, "y")["back_to_normal"] is False


def test_stuck_episodes_are_marked_in_plot_titles() -> None:
    stuck = {"stuck": True, "stuck_check": {"reason": "final mode ADAPTIVE, 3.00 s after"}}
    assert plot_title("demo_x: closed loop", stuck) == (
        "demo_x: closed loop\nSTUCK: final mode ADAPTIVE, 3.00 s after"
    )
    assert plot_title("demo_x: closed loop", {"stuck": False}) == "demo_x: closed loop"
    assert plot_title("t", {"stuck": True}) == "t\nSTUCK: not back in NORMAL"
