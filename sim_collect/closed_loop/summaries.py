"""The shapes of the closed loop's JSON: demo summary.json entries and `adapt compare`'s file.

TypedDicts, so the keys that `summary.json` promises (issue 10: `counts`, and per episode
`episode`, `scenario`, `events`, `detected`, `latency_ms`, `back_to_normal`, ...) are checked
by mypy where they are written. Times are s from the episode start, latencies ms.
"""

from __future__ import annotations

from typing import Any, NotRequired, TypedDict


class EventVerdict(TypedDict):
    """One ground-truth event of a closed-loop episode (`recovery.judge_events`).

    judgeable: the span from the release to the next event (or the end) is at least the grace
    time 1/beta + 1 s; back_to_normal: in NORMAL from release + grace on (None when not
    judgeable); back_s: time from the release to NORMAL for good (None: never before the span
    ends, or no release); entries_after_release: the event's ADAPTIVE entries from the release
    on (None: no release).
    """

    kind: str
    start_s: float
    end_s: float
    released_s: float | None
    detected: bool
    latency_ms: float | None
    adaptive_entries: int
    entries_after_release: int | None
    judgeable: bool
    back_to_normal: bool | None
    back_s: float | None


class EventVerdicts(TypedDict):
    """Per-event verdicts and the episode's ADAPTIVE entry counts (`recovery.judge_events`)."""

    grace_s: float
    events: list[EventVerdict]
    adaptive_entries: int
    false_alarms: int
    outside_entries: int
    chatter: int
    chatter_after_release: int


class DemoEpisode(TypedDict):
    """One episode of a demo's summary.json (`demo.summarize`, then `demo` adds the rest).

    An episode whose simulation failed has only episode, scenario, seed and error.
    """

    episode: str
    scenario: str | None
    events: NotRequired[list[dict[str, Any]]]
    event_results: NotRequired[list[EventVerdict]]
    onset_s: NotRequired[float | None]
    adaptive_entries: NotRequired[int]
    false_alarms: NotRequired[int]
    outside_entries: NotRequired[int]
    chatter: NotRequired[int]
    chatter_after_release: NotRequired[int]
    detected: NotRequired[bool]
    latency_ms: NotRequired[float | None]
    final_mode: NotRequired[str]
    back_to_normal: NotRequired[bool]
    min_stiffness_scale: NotRequired[float]
    duration_s: NotRequired[float]
    stability: NotRequired[dict[str, Any]]
    seed: NotRequired[int]
    stuck: NotRequired[bool]
    judgeable: NotRequired[bool]
    stuck_check: NotRequired[dict[str, Any]]
    detector_faults: NotRequired[int]
    plot: NotRequired[str]
    fig7: NotRequired[str]
    mcap: NotRequired[str]
    error: NotRequired[str]


class DemoCounts(TypedDict):
    """summary.json `counts` (`demo.counts_of`)."""

    episodes: int
    failed: int
    with_events: int
    detected: int
    back_to_normal: int
    judgeable: int
    stuck: int
    false_alarms: int
    events: int
    events_detected: int
    events_judgeable: int
    events_back_to_normal: int
    adaptive_entries_per_event: float
    chatter: int
    chatter_after_release: int
    outside_entries: int


class BundleFigures(TypedDict):
    """A calibrated bundle's members and calibration figures (`adapt.bundle_figures`)."""

    bundle: str
    members: int
    member_weights: list[float]
    score_reference: float | None
    threshold: float | None
    events: int | None
    misses: int | None
    latency_ms: dict[str, Any] | None
    false_alarms_normal: int | None
    false_alarms_per_hour_normal: float | None
    false_alarms_outside_events: int | None
    normal_minutes: float | None


class BundleColumn(BundleFigures):
    """One bundle's column of a comparison: its figures and its closed-loop demo's."""

    demo: str
    seed: int | None
    simulator_sha256: str | None
    closed_loop: dict[str, Any]


class AdaptComparison(TypedDict):
    """`forcewatch adapt compare`'s JSON (`adapt.compare`)."""

    recording: dict[str, Any]
    same_episodes: bool
    same_simulator: bool
    bundles: list[BundleColumn]
