"""An episode in memory: uniform or not, samples as columns plus events and metadata.

This is what the simulator and the synthetic generator produce, what the MCAP writer writes,
and what readers give back before resampling. Columns follow `pipeline.schema`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.schema import EVENT_COLUMN, TIME_COLUMN, is_abnormal_event, validate_columns


@dataclass(frozen=True)
class Event:
    """A ground-truth event: its kind, its [start, end) time and when it physically ended [ns].

    [start_ns, end_ns) is what labels samples and what detections are matched on (robot-obstacle
    contact, the pull, loss to regain of contact). released_ns: when the disturbance itself
    ended (tray taken away, forearm withdrawn and off the robot, pull released, contact back
    after a table drop), the point from which a closed-loop controller should return to stiff
    wiping; None when it did not end within the episode (or the source does not say).
    """

    kind: str
    start_ns: int
    end_ns: int
    released_ns: int | None = None

    def to_json(self) -> dict[str, Any]:
        """Plain dict for JSON: kind, start_ns, end_ns, and released_ns when it is known."""
        out: dict[str, Any] = {
            "kind": self.kind,
            "start_ns": int(self.start_ns),
            "end_ns": int(self.end_ns),
        }
        if self.released_ns is not None:
            out["released_ns"] = int(self.released_ns)
        return out

    @staticmethod
    def from_json(data: dict[str, Any]) -> Event:
        """Inverse of `to_json` (a missing or null released_ns reads as None)."""
        released = data.get("released_ns")
        return Event(
            str(data["kind"]),
            int(data["start_ns"]),
            int(data["end_ns"]),
            None if released is None else int(released),
        )


@dataclass
class EpisodeLog:
    """Samples of one episode.

    t_ns: (N,) int64 stamps in nanoseconds, strictly increasing.
    columns: channel name -> (N,) float64 array (see `pipeline.schema.CHANNELS`).
    events: ground-truth events; `labels()` derives the per-sample label from them.
    metadata: JSON-serialisable facts (scenario, seed, surface, gains, versions).
    """

    t_ns: NDArray[np.int64]
    columns: dict[str, NDArray[np.float64]]
    events: list[Event] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def validate(self, source: str = "episode") -> None:
        """Raise SchemaError if columns do not satisfy the canonical schema."""
        validate_columns({TIME_COLUMN: self.t_ns, **self.columns}, source)

    def stack(self, names: tuple[str, ...] | list[str]) -> NDArray[np.float64]:
        """Columns `names` as one (N, len(names)) float64 array."""
        return np.stack([np.asarray(self.columns[n], dtype=np.float64) for n in names], axis=1)

    def labels(self) -> NDArray[np.int8]:
        """(N,) int8: 1 where a sample lies inside an abnormal event, else 0."""
        out = np.zeros(len(self), dtype=np.int8)
        for ev in self.events:
            if is_abnormal_event(ev.kind):
                out[(self.t_ns >= ev.start_ns) & (self.t_ns < ev.end_ns)] = 1
        return out

    def event_names(self) -> list[str]:
        """(N,) event kind of each sample, "" outside events (the canonical `event` column)."""
        names = [""] * len(self)
        for ev in self.events:
            idx = np.flatnonzero((self.t_ns >= ev.start_ns) & (self.t_ns < ev.end_ns))
            for i in idx:
                names[int(i)] = ev.kind
        return names


__all__ = ["EVENT_COLUMN", "EpisodeLog", "Event"]
