"""What the ROS1 and ROS2 bag readers share: rosbags connections, type store, field chunks.

Messages are deserialised with rosbags' own deserialisers; the message types are taken from the
definitions stored in the bag, lazily and per topic read, so a type that rosbags cannot parse
(for example a ROS2 service-event type) only matters when its topic is read. Types the bag does
not define come from rosbags' built-in store of a ROS distribution: the reader's default, or the
one a recipe names (`typestore`), since bags recorded before ROS2 Iron carry no definitions and a
type may have changed between distributions.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Hashable, Iterator, Sequence
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, Protocol

from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.serde import SerdeError
from rosbags.typesys import (
    Stores,
    TypesysError,
    get_types_from_idl,
    get_types_from_msg,
    get_typestore,
)
from rosbags.typesys.store import Typestore

from pipeline.errors import ReaderError
from pipeline.readers.base import DEFAULT_CHUNK_SIZE, FieldChunk, TopicInfo
from pipeline.readers.fields import (
    FieldAccess,
    Where,
    check_request,
    compile_access,
    fill_chunks,
)
from pipeline.readers.guards import topic_not_found

_IDL_SEPARATOR = "=" * 80 + "\n"
TYPESTORE_EXAMPLES = "ros1_noetic, ros2_foxy, ros2_humble, ros2_jazzy, latest"


class RosbagsReader(Protocol):
    """The part of rosbags' rosbag1/rosbag2 `Reader` that the bag readers use."""

    @property
    def connections(self) -> list[Connection]: ...

    def messages(
        self, connections: Sequence[Connection] = ...
    ) -> Iterator[tuple[Connection, int, bytes]]: ...


Deserializer = Callable[[bytes, str], object]
"""A type store's deserialize_cdr or deserialize_ros1: (raw bytes, msgtype) -> message."""


class _Openable(Protocol):
    def close(self) -> None: ...


class Closing(AbstractContextManager[Any]):
    """Context manager around an opened rosbags reader that closes it on exit."""

    def __init__(self, reader: _Openable) -> None:
        self.reader: Any = reader

    def __enter__(self) -> Any:
        return self.reader

    def __exit__(self, *exc: object) -> None:
        self.reader.close()


class RosbagsLogReader:
    """Base of the bag readers; subclasses say how to open the bag and which store is default."""

    path: Path
    encoding: str = "cdr"
    default_store: Stores = Stores.LATEST

    def __init__(self, path: Path, typestore: Stores | None = None) -> None:
        self.path = path
        self.store = self.default_store if typestore is None else typestore
        """The built-in store for types the bag does not define."""
        self._types = get_typestore(Stores.EMPTY)
        self._default: Typestore | None = None
        self._deserializers: dict[str, Deserializer] = {}
        self._connections: list[Connection] = []
        self._spare: Closing | None = None
        self._builtin: set[str] = set()
        """Message types deserialised with the built-in store (the bag has no definition)."""

    # -- what subclasses provide -------------------------------------------------------------
    def _open(self) -> Closing:
        raise NotImplementedError

    def _deserialize_with(self, store: Typestore) -> Deserializer:
        raise NotImplementedError

    # -- shared ------------------------------------------------------------------------------
    def _open_first(self) -> list[Connection]:
        """Open the bag to learn its connections; the open reader serves the first read."""
        self._spare = self._open()
        return list(self._spare.reader.connections)

    def _reader(self) -> AbstractContextManager[RosbagsReader]:
        spare, self._spare = self._spare, None
        return spare if spare is not None else self._open()

    def _messages(self, topic: str) -> Iterator[tuple[Connection, int, bytes]]:
        """Raw messages of `topic` in the library's order; subclasses add guards."""
        with self._reader() as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if conns:
                yield from reader.messages(connections=conns)

    def _topic_connections(self, topic: str) -> list[Connection]:
        conns = [c for c in self._connections if c.topic == topic]
        if not conns:
            raise topic_not_found(topic, self.path.name, sorted(self.topics()))
        return conns

    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name; count sums the connections of a topic (None when unknown)."""
        found: dict[str, TopicInfo] = {}
        for conn in self._connections:
            old = found.get(conn.topic)
            count = int(conn.msgcount) + ((old.count or 0) if old is not None else 0)
            found[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, self.encoding)
        return found

    def _deserializer(self, conn: Connection) -> Deserializer:
        """The deserialiser of the connection's type, registering the bag's definition once."""
        msgtype = conn.msgtype
        known = self._deserializers.get(msgtype)
        if known is not None:
            return known
        where = f"{msgtype} on {conn.topic} in {self.path.name}"
        try:
            store = self._store_for(conn)
        except (TypesysError, ValueError, KeyError) as exc:
            raise ReaderError(f"cannot parse the message definition of {where} ({exc})") from None
        deserialize = self._deserializers[msgtype] = self._deserialize_with(store)
        return deserialize

    def _store_for(self, conn: Connection) -> Typestore:
        msgdef = conn.msgdef
        if msgdef.format == MessageDefinitionFormat.MSG and msgdef.data:
            self._types.register(get_types_from_msg(msgdef.data, conn.msgtype))
            return self._types
        if msgdef.format == MessageDefinitionFormat.IDL and msgdef.data:
            data = msgdef.data
            if data.startswith(f"{_IDL_SEPARATOR}IDL: "):
                for part in data.split(_IDL_SEPARATOR)[1:]:
                    self._types.register(get_types_from_idl(part.split("\n", 1)[1]))
            else:
                self._types.register(get_types_from_idl(data))
            return self._types
        if self._default is None:
            self._default = get_typestore(self.store)
        if conn.msgtype not in self._default.fielddefs:
            raise ReaderError(
                f"no message definition for {conn.msgtype} on {conn.topic} in {self.path.name} "
                f"(the bag has none and rosbags' {self.store.value} store lacks it; set the "
                f"recipe key typestore to the bag's ROS distro, e.g. {TYPESTORE_EXAMPLES})"
            )
        self._builtin.add(conn.msgtype)
        return self._default

    def _decoded(self, topic: str) -> Iterator[tuple[int, object, Hashable]]:
        """(log time ns, deserialised message, msgtype) of `topic`."""
        self._topic_connections(topic)
        by_connection: dict[int, Deserializer] = {}
        conn: Connection | None = None
        try:
            for conn, timestamp, raw in self._messages(topic):
                deserialize = by_connection.get(conn.id)
                if deserialize is None:
                    deserialize = by_connection[conn.id] = self._deserializer(conn)
                yield timestamp, deserialize(raw, conn.msgtype), conn.msgtype
        except (SerdeError, ValueError, IndexError, KeyError) as exc:
            msgtype = conn.msgtype if conn is not None else "message"
            hint = ""
            if msgtype in self._builtin:
                hint = (
                    f"; the bag has no definition of {msgtype}, so rosbags' {self.store.value} "
                    "store was used: if the bag was recorded with another ROS distro, set the "
                    f"recipe key typestore (e.g. {TYPESTORE_EXAMPLES})"
                )
            raise ReaderError(
                f"cannot deserialise {msgtype} on {topic} in {self.path.name} ({exc}){hint}"
            ) from None

    def read_fields(
        self,
        topic: str,
        fields: Sequence[str],
        *,
        stamp: str = "header",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> Iterator[FieldChunk]:
        """Chunks of the numeric `fields` of `topic`; see `LogReader.read_fields`.

        A missing topic, an empty field list or a bad chunk size raise here; a missing field on
        the first message read.
        """
        fields = list(fields)
        self._topic_connections(topic)
        check_request(fields, chunk_size, topic, self.path.name)

        def where(key: Hashable) -> Where:
            return Where(self.path.name, topic, str(key))

        def access_for(key: Hashable, sample: object) -> FieldAccess:
            return compile_access(sample, fields, stamp, where(key))

        return fill_chunks(self._decoded(topic), access_for, fields, where, chunk_size)

    def read_json(self, topic: str) -> Iterator[tuple[int, dict[str, object]]]:
        """(log time ns, object) for a std_msgs/String topic whose data are JSON objects."""
        for conn in self._topic_connections(topic):
            if conn.msgtype != "std_msgs/msg/String":
                raise ReaderError(
                    f"topic {topic} in {self.path.name} is not JSON ({conn.msgtype}; "
                    "expected std_msgs/msg/String holding JSON)"
                )
        return self._json_objects(topic)

    def _json_objects(self, topic: str) -> Iterator[tuple[int, dict[str, object]]]:
        for i, (timestamp, msg, _) in enumerate(self._decoded(topic)):
            data: Any = getattr(msg, "data", None)
            try:
                obj = json.loads(data)
            except (TypeError, ValueError) as exc:
                raise ReaderError(
                    f"message {i} on {topic} in {self.path.name} is not JSON ({exc})"
                ) from None
            if not isinstance(obj, dict):
                raise ReaderError(
                    f"message {i} on {topic} in {self.path.name} holds JSON "
                    f"{type(obj).__name__}, expected an object"
                )
            yield timestamp, obj

    def metadata(self) -> dict[str, dict[str, str]]:
        """Bags have no metadata records; subclasses may add some."""
        return {}
