"""Message definitions of a log's types, and the first numeric field of a type (for probing).

Definitions come from the file (MCAP schemas, the bag's stored msgdefs) where it has them, else
from rosbags' built-in store of the ROS distribution. Only `pipeline.log_info` uses this: to
check that a topic decodes, it asks the reader for one numeric field of every message.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

FieldDefs = dict[str, Any]
"""rosbags fielddefs: msgtype -> (constants, [(name, (Nodetype, details)), ...])."""

_NUMERIC = {
    "bool",
    "byte",
    "char",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "float32",
    "float64",
}
_EMPTY_PAD = "structure_needs_at_least_one_member"  # rosbags' member of empty ROS2 types
_TIME_TYPES = ("builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration")


def _normal(msgtype: str) -> str:
    """pkg/Name -> pkg/msg/Name, as rosbags names types."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def _register(defs: FieldDefs, encoding: str, name: str, text: str) -> None:
    """Add the types of one definition text (ros2msg/ros1msg or IDL); unparsable ones are left."""
    try:
        if encoding.endswith("idl"):
            defs.update(get_types_from_idl(text))
        else:
            defs.update(get_types_from_msg(text, _normal(name)))
    except Exception:  # a definition rosbags cannot parse only loses the probe
        pass


def _mcap_schemas(path: Path) -> list[tuple[str, str, str]]:
    """(encoding, name, text) of every schema of an MCAP file (streamed: no index needed)."""
    from mcap.records import Schema
    from mcap.stream_reader import StreamReader

    found: list[tuple[str, str, str]] = []
    try:
        with path.open("rb") as stream:
            for record in StreamReader(stream).records:
                if isinstance(record, Schema) and record.data:
                    found.append(
                        (record.encoding, record.name, record.data.decode(errors="replace"))
                    )
    except Exception:  # a damaged file shows up when the reader reads it
        pass
    return found


def _bag_schemas(path: Path, fmt: str) -> list[tuple[str, str, str]]:
    """(format, msgtype, text) of the msgdefs a ROS1 bag or ROS2 bag directory stores."""
    found: list[tuple[str, str, str]] = []
    try:
        if fmt == "ros1":
            from rosbags.rosbag1 import Reader as Reader1

            reader: Any = Reader1(path)
        else:
            from rosbags.rosbag2 import Reader as Reader2

            reader = Reader2(path if path.is_dir() else path.parent)
        reader.open()
        try:
            for conn in reader.connections:
                if conn.msgdef.data:
                    kind = "idl" if conn.msgdef.format.name == "IDL" else "msg"
                    found.append((kind, conn.msgtype, conn.msgdef.data))
        finally:
            reader.close()
    except Exception:  # no stored definitions: the built-in store is used
        pass
    return found


def type_definitions(path: Path, fmt: str) -> FieldDefs:
    """Field definitions of the types a log uses: the file's own first, then rosbags' store."""
    store = Stores.ROS1_NOETIC if fmt == "ros1" else Stores.LATEST
    defs: FieldDefs = dict(get_typestore(store).fielddefs)
    schemas = _mcap_schemas(path) if fmt == "mcap" else _bag_schemas(path, fmt)
    for encoding, name, text in schemas:
        if encoding in ("ros2msg", "ros1msg", "msg", "ros2idl", "idl"):
            _register(defs, encoding, name, text)
    return defs


def numeric_leaf(defs: FieldDefs, msgtype: str, *, mcap_ros1: bool = False) -> str | None:
    """Dotted path of the first numeric field of `msgtype`, None when it has none.

    Fields at a fixed path come first; time stamps next (`secs` for MCAP ros1msg, which
    mcap_ros1 decodes as secs/nsecs); then the first element of an array or sequence.
    """
    for allow_time, allow_seq in ((False, False), (True, False), (True, True)):
        leaf = _walk(defs, _normal(msgtype), "", allow_time, allow_seq, mcap_ros1, 0)
        if leaf is not None:
            return leaf
    return None


def _walk(
    defs: FieldDefs, msgtype: str, prefix: str, time: bool, seq: bool, ros1: bool, depth: int
) -> str | None:
    entry = defs.get(msgtype)
    if entry is None or depth > 8:
        return None
    if msgtype in _TIME_TYPES:
        if not time:
            return None
        return f"{prefix}secs" if ros1 else f"{prefix}sec"
    for name, (node, details) in entry[1]:
        if name == _EMPTY_PAD:
            continue
        path = f"{prefix}{name}"
        if node in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            if not seq:
                continue
            node, details, path = details[0][0], details[0][1], f"{path}[0]"
        if node == Nodetype.BASE and details[0] in _NUMERIC:
            return path
        if node == Nodetype.NAME:
            leaf = _walk(defs, _normal(details), f"{path}.", time, seq, ros1, depth + 1)
            if leaf is not None:
                return leaf
    return None
