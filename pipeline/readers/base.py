"""The reader interface of every log format: topics, numeric fields in chunks, JSON, metadata.

A reader streams: `read_fields` fills fixed-size numpy chunks while it iterates messages, so memory
does not grow with the size of the file.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

DEFAULT_CHUNK_SIZE = 65536
"""Messages per `FieldChunk` unless a caller asks for another size."""


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: its message type, message count (None when unknown) and encoding.

    `encoding` is the message encoding ("ros2msg", "ros1msg", "cdr", "json", "table").
    """

    name: str
    msgtype: str
    count: int | None
    encoding: str


@dataclass(frozen=True)
class FieldChunk:
    """Numeric fields of consecutive messages, in file order.

    t_ns: (n,) int64 stamps in nanoseconds (header stamp or log time, as asked).
    values: (n, k) float64, one column per requested field, in the order asked.
    """

    t_ns: npt.NDArray[np.int64]
    values: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@runtime_checkable
class LogReader(Protocol):
    """A log file (or bag directory) opened for reading; see `pipeline.readers.open_log`."""

    path: Path

    def topics(self) -> dict[str, TopicInfo]:
        """Topics of the log by name (tables have one topic named "")."""
        ...

    def read_fields(
        self,
        topic: str,
        fields: Sequence[str],
        *,
        stamp: str = "header",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> Iterator[FieldChunk]:
        """Yield chunks of the numeric `fields` of `topic`, in file order.

        Fields are dotted paths into the decoded message ("wrench.force.x", "pose.orientation.w").
        `stamp` is "header" (header.stamp) or "log" (the log/receive time). Tables: topic "" is the
        table, fields are column names, and `stamp` is a column name (float seconds or int
        nanoseconds) or "secs+nsecs:<secs col>,<nsecs col>".
        Raises ReaderError for a missing topic or field or a non-numeric field.
        """
        ...

    def read_json(self, topic: str) -> Iterator[tuple[int, dict[str, object]]]:
        """Yield (log time ns, decoded object) for each message of a JSON topic (events, state)."""
        ...

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (MCAP metadata; empty for formats without them)."""
        ...
