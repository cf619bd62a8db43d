"""ROS1 bag reader (rosbags): bz2/lz4 chunks, unsorted chunks, several connections per topic.

rosbags yields a topic's messages merged over its connections in log-time order, which is also
the order of unsorted chunks once merged.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader
from rosbags.rosbag1 import ReaderError as RosbagsReaderError
from rosbags.typesys import Stores
from rosbags.typesys.store import Typestore

from pipeline.errors import ReaderError
from pipeline.readers.guards import check_file, truncated
from pipeline.readers.rosbags_base import Closing, Deserializer, RosbagsLogReader


class Rosbag1LogReader(RosbagsLogReader):
    """Reads one ROS1 bag (format 2.0); see `pipeline.readers.base.LogReader`."""

    encoding = "ros1msg"
    default_store = Stores.ROS1_NOETIC

    def __init__(self, path: Path, typestore: Stores | None = None) -> None:
        super().__init__(path, typestore)
        check_file(path)
        self._connections = self._open_first()

    def _open(self) -> Closing:
        reader = Reader(self.path)
        try:
            reader.open()
        except RosbagsReaderError as exc:
            text = str(exc)
            if "magic" in text.lower():
                raise ReaderError(f"not a ROS1 bag: {self.path} ({text})") from None
            if "not supported" in text or "not indexed" in text:
                raise ReaderError(f"cannot read ROS1 bag {self.path} ({text})") from None
            raise truncated(self.path, exc) from None
        except (OSError, EOFError, ValueError, KeyError, IndexError) as exc:
            raise truncated(self.path, exc) from None
        return Closing(reader)

    def _messages(self, topic: str) -> Iterator[tuple[Connection, int, bytes]]:
        try:
            yield from super()._messages(topic)
        except (RosbagsReaderError, OSError, EOFError, ValueError) as exc:
            raise truncated(self.path, exc) from None

    def _deserialize_with(self, store: Typestore) -> Deserializer:
        return store.deserialize_ros1
