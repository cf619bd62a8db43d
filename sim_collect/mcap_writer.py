"""Write an episode as one MCAP file per DESIGN.md contract 1 (ROS2 CDR, real geometry_msgs types).

Topics (log_time and header stamp = the sample's `t_ns`):
- `/ft_sensor/wrench` geometry_msgs/msg/WrenchStamped, frame_id "tool" (force.*, torque.*)
- `/tcp/twist` geometry_msgs/msg/TwistStamped, frame_id "tool" (lin_vel.*, ang_vel.*)
- `/tcp/pose` geometry_msgs/msg/PoseStamped, frame_id "world" (pos.*, quat.*), if present
- `/controller/state` std_msgs/msg/String holding a JSON object (t_ns, mode, stiffness_scale,
  target_force, height_over_path, abnormal_score), the keys whose columns are present
- `/scenario/events` std_msgs/msg/String holding a JSON object (kind, start_ns, end_ns and,
  when known, released_ns: when the disturbance physically ended), one message per event at
  log_time start_ns

Every channel is CDR with a ros2msg schema, so ROS 2 tools (rosbags' AnyReader, `ros2 bag`,
Foxglove) open the file; the two JSON channels carry channel metadata `content_type:
application/json` and their JSON schema (`json_schema`), by which `pipeline.readers.mcap`
hands their messages on as decoded objects. (Earlier files had JSON-encoded channels with
jsonschema schemas; the readers still take them, AnyReader does not.)
- metadata record "episode": the episode's metadata, str values verbatim, others JSON-encoded.

Other columns (label, event, ...) are not written: labels follow from the events.

Decimation: `decimation={"/tcp/pose": 10}` writes only samples whose running index is a multiple
of 10 on that topic (the index counts samples across `write_samples` calls). Default: every topic
at the full sample rate.

The CDR payloads are packed for all samples at once with numpy (a fixed byte layout that is
byte-identical to mcap_ros2's encoder, checked in tests/test_mcap_writer.py); per-message
dynamic serialisation was the cost of writing 60k messages. Files are written to a temporary
name beside the target and renamed on success; on error the temporary file is removed.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal

import numpy as np
from numpy.typing import NDArray

from forcewatch.base.files import AtomicFile
from pipeline.episode import EpisodeLog, Event
from pipeline.errors import SchemaError
from pipeline.readers.mcap import CONTENT_TYPE_KEY, JSON_CONTENT_TYPE
from pipeline.schema import FORCE_NAMES, TORQUE_NAMES, VELOCITY_NAMES

WRENCH_TOPIC = "/ft_sensor/wrench"
TWIST_TOPIC = "/tcp/twist"
POSE_TOPIC = "/tcp/pose"
STATE_TOPIC = "/controller/state"
EVENTS_TOPIC = "/scenario/events"
METADATA_NAME = "episode"
TOOL_FRAME = "tool"
WORLD_FRAME = "world"

WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"
TWIST_TYPE = "geometry_msgs/msg/TwistStamped"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
STRING_TYPE = "std_msgs/msg/String"
STRING_MSGDEF = "string data\n"
STATE_SCHEMA_NAME = "forcewatch/ControllerState"
EVENT_SCHEMA_NAME = "forcewatch/ScenarioEvent"
_CDR_LE = b"\x00\x01\x00\x00"
_UINT32 = struct.Struct("<I")

POSITION_NAMES: tuple[str, ...] = ("pos.x", "pos.y", "pos.z")
# geometry_msgs/Quaternion field order is x, y, z, w.
QUAT_MSG_NAMES: tuple[str, ...] = ("quat.x", "quat.y", "quat.z", "quat.w")
POSE_NAMES: tuple[str, ...] = POSITION_NAMES + QUAT_MSG_NAMES
# /controller/state JSON key -> channel name.
STATE_FIELDS: tuple[tuple[str, str], ...] = (
    ("mode", "mode"),
    ("stiffness_scale", "stiffness_scale"),
    ("target_force", "target_force.z"),
    ("height_over_path", "height_over_path"),
    ("abnormal_score", "abnormal_score"),
)

_SEP = "=" * 80 + "\n"
_HEADER_DEFS = (
    f"{_SEP}MSG: std_msgs/Header\n"
    "# Standard metadata for higher-level stamped data types.\n"
    "builtin_interfaces/Time stamp\n"
    "string frame_id\n"
    f"{_SEP}MSG: builtin_interfaces/Time\n"
    "int32 sec\n"
    "uint32 nanosec\n"
)
_VECTOR3_DEF = f"{_SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"

WRENCH_MSGDEF = (
    "std_msgs/Header header\nWrench wrench\n"
    + _HEADER_DEFS
    + f"{_SEP}MSG: geometry_msgs/Wrench\nVector3  force\nVector3  torque\n"
    + _VECTOR3_DEF
)
TWIST_MSGDEF = (
    "std_msgs/Header header\nTwist twist\n"
    + _HEADER_DEFS
    + f"{_SEP}MSG: geometry_msgs/Twist\nVector3  linear\nVector3  angular\n"
    + _VECTOR3_DEF
)
POSE_MSGDEF = (
    "std_msgs/Header header\nPose pose\n"
    + _HEADER_DEFS
    + f"{_SEP}MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n"
    + f"{_SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    + f"{_SEP}MSG: geometry_msgs/Quaternion\n"
    "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
)

STATE_JSON_SCHEMA: dict[str, Any] = {
    "title": STATE_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "description": "sample time [ns]"},
        "mode": {"type": "integer", "description": "pipeline.schema.Mode code"},
        "stiffness_scale": {"type": "number", "description": "K_c / K_c,max [1]"},
        "target_force": {"type": "number", "description": "target normal force, tool z [N]"},
        "height_over_path": {
            "type": "number",
            "description": "tool height above its reference path, world z [m]",
        },
        "abnormal_score": {"type": "number", "description": "detector's integrated score"},
    },
    "required": ["t_ns"],
}
EVENT_JSON_SCHEMA: dict[str, Any] = {
    "title": EVENT_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "kind": {"type": "string"},
        "start_ns": {"type": "integer"},
        "end_ns": {"type": "integer"},
        "released_ns": {
            "type": "integer",
            "description": "when the disturbance physically ended [ns]; absent: not in the log",
        },
    },
    "required": ["kind", "start_ns", "end_ns"],
}

Compression = Literal["zstd", "lz4", "none"]


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def metadata_to_record(metadata: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata strings: str values verbatim, everything else JSON-encoded.

    numpy scalars and arrays become JSON numbers and lists; other objects raise SchemaError.
    """
    out: dict[str, str] = {}
    for key, value in metadata.items():
        if isinstance(value, str):
            out[str(key)] = value
            continue
        try:
            out[str(key)] = json.dumps(value, sort_keys=True, default=_json_default)
        except (TypeError, ValueError) as exc:
            raise SchemaError(
                f"episode metadata {key!r} cannot be stored as JSON ({exc})"
            ) from None
    return out


def _payload_offset(frame_id: str) -> int:
    """Byte offset of the first float64 in a Stamped CDR message with this frame_id."""
    # 4 encapsulation bytes, then sec, nanosec, string length, frame_id + NUL; float64s are
    # aligned to 8 relative to the end of the encapsulation header.
    end = 4 + 12 + len(frame_id.encode()) + 1
    return 4 + (-(-(end - 4) // 8)) * 8


def encode_stamped_cdr(
    t_ns: NDArray[np.int64], frame_id: str, values: NDArray[np.float64]
) -> tuple[bytes, int]:
    """CDR (little endian) payloads of N Stamped messages of float64 fields, packed end to end.

    t_ns: (N,) int64 header stamps [ns]; values: (N, K) float64 fields after the header in
    message order (e.g. force xyz, torque xyz for WrenchStamped). Returns (buffer, size): message
    i is buffer[i * size:(i + 1) * size].
    """
    frame = frame_id.encode()
    n, k = values.shape
    offset = _payload_offset(frame_id)
    size = offset + 8 * k
    rec = np.zeros((n, size), dtype=np.uint8)
    rec[:, 1] = 1  # encapsulation CDR_LE: 00 01 00 00
    t = np.asarray(t_ns, dtype=np.int64)
    sec = np.floor_divide(t, 1_000_000_000)
    if n and (sec.min() < -(2**31) or sec.max() >= 2**31):
        raise SchemaError("t_ns does not fit a builtin_interfaces/Time (int32 seconds)")
    rec[:, 4:8] = sec.astype("<i4").view(np.uint8).reshape(n, 4)
    rec[:, 8:12] = (t - sec * 1_000_000_000).astype("<u4").view(np.uint8).reshape(n, 4)
    rec[:, 12:16] = np.frombuffer(np.uint32(len(frame) + 1).astype("<u4").tobytes(), np.uint8)
    rec[:, 16 : 16 + len(frame)] = np.frombuffer(frame, dtype=np.uint8)
    rec[:, offset:] = np.ascontiguousarray(values, dtype="<f8").view(np.uint8).reshape(n, 8 * k)
    return rec.tobytes(), size


def cdr_string(text: bytes) -> bytes:
    """A std_msgs/msg/String CDR_LE payload holding `text` (UTF-8): encapsulation, uint32
    length with the NUL, the bytes, NUL (what mcap_ros2's encoder writes)."""
    return _CDR_LE + _UINT32.pack(len(text) + 1) + text + b"\x00"


def _state_json(t_ns: int, fields: list[tuple[str, float]]) -> bytes:
    parts = [f'"t_ns":{t_ns}']
    for key, value in fields:
        if key == "mode":
            parts.append(f'"mode":{int(value)}')
        elif math.isfinite(value):
            parts.append(f'"{key}":{float(value)!r}')
    return cdr_string(("{" + ",".join(parts) + "}").encode())


class McapEpisodeWriter:
    """Streaming MCAP episode writer: samples go in chunk by chunk, nothing is held in memory.

    Use as a context manager; `write_samples` may be called any number of times with strictly
    increasing stamps, `write_event` at any time. The file appears under `path` only when the
    block exits without an exception.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Any] | None = None,
        *,
        decimation: Mapping[str, int] | None = None,
        compression: Compression = "zstd",
        chunk_size: int = 1 << 20,
    ) -> None:
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._decimation = {WRENCH_TOPIC: 1, TWIST_TOPIC: 1, POSE_TOPIC: 1, STATE_TOPIC: 1}
        for topic, every in (decimation or {}).items():
            if topic not in self._decimation:
                raise SchemaError(
                    f"{self.path}: cannot decimate topic {topic!r} "
                    f"(have: {', '.join(self._decimation)})"
                )
            if int(every) < 1:
                raise SchemaError(f"{self.path}: decimation of {topic} must be >= 1, got {every}")
            self._decimation[topic] = int(every)
        comp = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[compression]
        record = metadata_to_record(metadata or {})
        self._atomic = AtomicFile(self.path)
        self._file: IO[bytes] | None = self._atomic.tmp.open("wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile="ros2", library="forcewatch.sim_collect.mcap_writer")
        self._writer.add_metadata(METADATA_NAME, record)
        self._schema_ids = {
            WRENCH_TOPIC: self._writer.register_schema(
                WRENCH_TYPE, SchemaEncoding.ROS2, WRENCH_MSGDEF.encode()
            ),
            TWIST_TOPIC: self._writer.register_schema(
                TWIST_TYPE, SchemaEncoding.ROS2, TWIST_MSGDEF.encode()
            ),
            POSE_TOPIC: self._writer.register_schema(
                POSE_TYPE, SchemaEncoding.ROS2, POSE_MSGDEF.encode()
            ),
        }
        string_schema = self._writer.register_schema(
            STRING_TYPE, SchemaEncoding.ROS2, STRING_MSGDEF.encode()
        )
        self._schema_ids[STATE_TOPIC] = self._schema_ids[EVENTS_TOPIC] = string_schema
        self._frames = {WRENCH_TOPIC: TOOL_FRAME, TWIST_TOPIC: TOOL_FRAME, POSE_TOPIC: WORLD_FRAME}
        self._json_schemas = {STATE_TOPIC: STATE_JSON_SCHEMA, EVENTS_TOPIC: EVENT_JSON_SCHEMA}
        self._cdr = MessageEncoding.CDR
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._n_samples = 0
        self._last_t_ns: int | None = None
        self._has_pose: bool | None = None
        self._state_keys: tuple[tuple[str, str], ...] | None = None

    @property
    def samples_written(self) -> int:
        """Samples passed to `write_samples` so far."""
        return self._n_samples

    @property
    def bytes_written(self) -> int:
        """Bytes in the temporary file so far (the current MCAP chunk is still in memory)."""
        if self._file is None:
            return self.path.stat().st_size
        return self._file.tell()

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            meta = {"frame_id": self._frames[topic]} if topic in self._frames else {}
            if topic in self._json_schemas:
                meta = {
                    CONTENT_TYPE_KEY: JSON_CONTENT_TYPE,
                    "json_schema": json.dumps(self._json_schemas[topic], sort_keys=True),
                }
            cid = self._writer.register_channel(topic, self._cdr, self._schema_ids[topic], meta)
            self._channels[topic] = cid
            self._sequence[topic] = 0
        return cid

    def write_event(self, event: Event) -> None:
        """One /scenario/events message (a String of JSON `Event.to_json`) at log_time
        start_ns."""
        cid = self._channel(EVENTS_TOPIC)
        seq = self._sequence[EVENTS_TOPIC]
        self._sequence[EVENTS_TOPIC] = seq + 1
        data = cdr_string(json.dumps(event.to_json()).encode())
        self._writer.add_message(
            channel_id=cid,
            log_time=int(event.start_ns),
            data=data,
            publish_time=int(event.start_ns),
            sequence=seq,
        )

    def _stack(
        self, columns: Mapping[str, NDArray[Any]], names: tuple[str, ...], n: int
    ) -> NDArray[np.float64]:
        out = np.empty((n, len(names)), dtype=np.float64)
        for j, name in enumerate(names):
            if name not in columns:
                have = ", ".join(sorted(columns)) or "none"
                raise SchemaError(f"{self.path}: column {name!r} is missing (have: {have})")
            col = np.asarray(columns[name], dtype=np.float64)
            if col.shape != (n,):
                raise SchemaError(
                    f"{self.path}: column {name!r} has shape {col.shape}, expected ({n},)"
                )
            bad = ~np.isfinite(col)
            if bad.any():
                i = int(np.argmax(bad))
                raise SchemaError(
                    f"{self.path}: column {name!r} has a non-finite value "
                    f"({col[i]}) at row {self._n_samples + i}"
                )
            out[:, j] = col
        return out

    def write_samples(self, t_ns: NDArray[np.int64], columns: Mapping[str, NDArray[Any]]) -> None:
        """Write samples t_ns (N,) int64 [ns] with channel columns (N,) (see module docstring).

        force.*, torque.*, lin_vel.*, ang_vel.* are required; pose and state topics are written
        when their columns are present in the first call (and must then stay present).
        """
        t = np.asarray(t_ns)
        if t.ndim != 1 or t.dtype.kind not in "iu":
            raise SchemaError(
                f"{self.path}: t_ns must be a 1-D int64 array, got {t.dtype} {t.shape}"
            )
        t = t.astype(np.int64)
        n = int(t.shape[0])
        if n == 0:
            return
        dt = np.diff(t)
        if (dt <= 0).any() or (self._last_t_ns is not None and t[0] <= self._last_t_ns):
            raise SchemaError(
                f"{self.path}: t_ns must be strictly increasing "
                f"(sample {self._n_samples + int(np.argmax(dt <= 0)) + 1})"
                if (dt <= 0).any()
                else f"{self.path}: t_ns must be strictly increasing "
                f"({self._last_t_ns} -> {int(t[0])} ns between chunks)"
            )
        if self._has_pose is None:
            present = [k for k in POSE_NAMES if k in columns]
            if present and len(present) < len(POSE_NAMES):
                missing = ", ".join(k for k in POSE_NAMES if k not in columns)
                raise SchemaError(f"{self.path}: pose columns are incomplete (missing: {missing})")
            self._has_pose = bool(present)
            self._state_keys = tuple((k, c) for k, c in STATE_FIELDS if c in columns)
        assert self._state_keys is not None

        streams: list[tuple[str, NDArray[np.int64], list[bytes]]] = []
        for topic, names, frame in (
            (WRENCH_TOPIC, FORCE_NAMES + TORQUE_NAMES, TOOL_FRAME),
            (TWIST_TOPIC, VELOCITY_NAMES, TOOL_FRAME),
            (POSE_TOPIC, POSE_NAMES, WORLD_FRAME),
        ):
            if topic == POSE_TOPIC and not self._has_pose:
                continue
            idx = self._selected(topic, n)
            values = self._stack(columns, names, n)[idx]
            buf, size = encode_stamped_cdr(t[idx], frame, values)
            msgs = [buf[i : i + size] for i in range(0, len(buf), size)]
            streams.append((topic, idx, msgs))
        if self._state_keys:
            idx = self._selected(STATE_TOPIC, n)
            state = self._stack(
                columns, tuple(c for _, c in self._state_keys if c != "abnormal_score"), n
            )
            keys = [k for k, c in self._state_keys if c != "abnormal_score"]
            score = (
                np.asarray(columns["abnormal_score"], dtype=np.float64)
                if any(c == "abnormal_score" for _, c in self._state_keys)
                else None
            )
            msgs = []
            for i in idx.tolist():
                fields = list(zip(keys, state[i].tolist(), strict=True))
                if score is not None:
                    fields.append(("abnormal_score", float(score[i])))
                msgs.append(_state_json(int(t[i]), fields))
            streams.append((STATE_TOPIC, idx, msgs))

        # Interleave in time order: sample by sample, topics in a fixed order.
        add = self._writer.add_message
        cids = [self._channel(topic) for topic, _, _ in streams]
        pos = [0] * len(streams)
        positions = [idx.tolist() for _, idx, _ in streams]
        t_list = t.tolist()
        for i in range(n):
            ti = t_list[i]
            for s, (topic, _, msgs) in enumerate(streams):
                p = pos[s]
                if p < len(msgs) and positions[s][p] == i:
                    seq = self._sequence[topic]
                    add(
                        channel_id=cids[s], log_time=ti, data=msgs[p], publish_time=ti, sequence=seq
                    )
                    self._sequence[topic] = seq + 1
                    pos[s] = p + 1
        self._n_samples += n
        self._last_t_ns = int(t[-1])

    def _selected(self, topic: str, n: int) -> NDArray[np.int64]:
        every = self._decimation[topic]
        first = (-self._n_samples) % every
        return np.arange(first, n, every, dtype=np.int64)

    def close(self) -> Path:
        """Finish the file and rename it into place; return the final path."""
        if self._file is None:
            return self.path
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._file.close()
        self._file = None
        return self._atomic.commit()

    def abort(self) -> None:
        """Drop the temporary file; nothing appears under `path`."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self._atomic.abort()

    def __enter__(self) -> McapEpisodeWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_episode_mcap(
    path: str | os.PathLike[str],
    episode: EpisodeLog,
    *,
    decimation: Mapping[str, int] | None = None,
    compression: Compression = "zstd",
) -> Path:
    """Write `episode` to `path` (MCAP, contract 1); events are interleaved at their start time."""
    events: Iterable[Event] = sorted(episode.events, key=lambda e: e.start_ns)
    with McapEpisodeWriter(
        path, episode.metadata, decimation=decimation, compression=compression
    ) as writer:
        start = 0
        for ev in events:
            cut = int(np.searchsorted(episode.t_ns, ev.start_ns, side="left"))
            if cut > start:
                writer.write_samples(
                    episode.t_ns[start:cut], {k: v[start:cut] for k, v in episode.columns.items()}
                )
                start = cut
            writer.write_event(ev)
        if start < len(episode) or len(episode) == 0:
            writer.write_samples(
                episode.t_ns[start:], {k: v[start:] for k, v in episode.columns.items()}
            )
    return Path(path)


__all__ = [
    "EVENTS_TOPIC",
    "METADATA_NAME",
    "POSE_MSGDEF",
    "POSE_TOPIC",
    "STATE_TOPIC",
    "TWIST_MSGDEF",
    "TWIST_TOPIC",
    "WRENCH_MSGDEF",
    "WRENCH_TOPIC",
    "McapEpisodeWriter",
    "encode_stamped_cdr",
    "metadata_to_record",
    "write_episode_mcap",
]
