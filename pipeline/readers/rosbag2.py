"""ROS2 bag reader (rosbags): bag directories and bare .db3/.mcap storage files.

Guards for DESIGN.md's pitfalls: rosbags 0.11.9 can read 0 messages from a bag directory whose
metadata.yaml and storage file disagree on QoS, so messages read are counted against the count
the metadata declares and the storage files are read directly when the directory gave none.
ROS2 service-event topics ("<service>/_service_event") are left out of the topics.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

import apsw
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader
from rosbags.rosbag2 import ReaderError as RosbagsReaderError
from rosbags.typesys import Stores
from rosbags.typesys.store import Typestore

from pipeline.errors import ReaderError
from pipeline.readers.guards import (
    check_file,
    is_service_event,
    service_event_not_read,
    truncated,
)
from pipeline.readers.rosbags_base import Closing, Deserializer, RosbagsLogReader

STORAGE_SUFFIXES = (".db3", ".mcap")
# apsw.Error: rosbags reads .db3 files with apsw, whose CorruptError surfaces mid-read.
_STORAGE_ERRORS = (
    RosbagsReaderError,
    apsw.Error,
    sqlite3.Error,
    OSError,
    EOFError,
    ValueError,
    KeyError,
)


class Rosbag2LogReader(RosbagsLogReader):
    """Reads a ROS2 bag directory or one .db3/.mcap storage file; see `LogReader`."""

    encoding = "cdr"
    default_store = Stores.LATEST

    def __init__(self, path: Path, typestore: Stores | None = None) -> None:
        super().__init__(path, typestore)
        if path.is_dir():
            if not (path / "metadata.yaml").is_file():
                raise ReaderError(f"not a ROS2 bag directory: {path} (no metadata.yaml)")
        else:
            check_file(path)
        self._metadata: dict[str, dict[str, str]] = {}
        conns = self._open_first()
        assert self._spare is not None
        bag_metadata = getattr(getattr(self._spare.reader, "storage", None), "metadata", None)
        custom_data = getattr(bag_metadata, "custom", None)
        if isinstance(custom_data, dict) and custom_data:
            self._metadata["custom_data"] = {str(k): str(v) for k, v in custom_data.items()}
        self.service_event_topics = sorted(
            {c.topic for c in conns if is_service_event(c.topic, c.msgtype)}
        )
        """Service-event topics that the bag holds and this reader leaves out."""
        self._connections = [c for c in conns if not is_service_event(c.topic, c.msgtype)]

    def _open(self, path: Path | None = None) -> Closing:
        target = self.path if path is None else path
        try:
            reader = Reader(target)
            reader.open()
        except _STORAGE_ERRORS as exc:
            text = str(exc)
            if "not supported" in text or "Unrecognized" in text:
                raise ReaderError(f"cannot read ROS2 bag {target} ({text})") from None
            raise truncated(target, exc) from None
        return Closing(reader)

    def _topic_connections(self, topic: str) -> list[Connection]:
        if topic in self.service_event_topics:
            raise service_event_not_read(topic, self.path.name)
        return super()._topic_connections(topic)

    def _storage_files(self) -> list[Path]:
        if not self.path.is_dir():
            return []
        return sorted(p for p in self.path.iterdir() if p.suffix in STORAGE_SUFFIXES)

    def _messages(self, topic: str) -> Iterator[tuple[Connection, int, bytes]]:
        declared = sum(int(c.msgcount) for c in self._topic_connections(topic))
        read = 0
        try:
            for item in super()._messages(topic):
                read += 1
                yield item
            if read == 0 and declared > 0:
                # rosbags matched no storage connection (QoS in metadata.yaml differs): read the
                # storage files themselves.
                for storage in self._storage_files():
                    with self._open(storage) as reader:
                        conns = [c for c in reader.connections if c.topic == topic]
                        if conns:
                            for item in reader.messages(connections=conns):
                                read += 1
                                yield item
        except _STORAGE_ERRORS as exc:
            raise truncated(self.path, exc) from None
        if read != declared:
            raise ReaderError(
                f"read {read} of {declared} messages declared for topic {topic} in "
                f"{self.path.name} (metadata and storage disagree)"
            )

    def _deserialize_with(self, store: Typestore) -> Deserializer:
        return store.deserialize_cdr

    def metadata(self) -> dict[str, dict[str, str]]:
        """The bag's custom_data from metadata.yaml, when it has any."""
        return {name: dict(values) for name, values in self._metadata.items()}
