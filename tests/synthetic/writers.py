"""Put one EpisodeLog into every log format the pipeline reads, with the libraries' own writers.

All formats carry the same topics as DESIGN.md contract 1 (see `sim_collect.mcap_writer`):
wrench/twist/pose as geometry_msgs (header stamp = record time = sample `t_ns`), and
/controller/state and /scenario/events as JSON. Where JSON cannot be a channel encoding (ROS1
and ROS2 bags) those two topics are std_msgs/msg/String holding the same JSON text. Episode
metadata goes where each format keeps it:

- MCAP (ros2msg, ros1msg, json encodings): metadata record "episode" (`metadata_to_record`)
- ROS2 bags (sqlite3, mcap storage): metadata.yaml custom_data, same key/value strings
- ROS1 bag: one std_msgs/msg/String on /episode/metadata at the first stamp, JSON of metadata
- CSV: flat columns t_ns + channels + label + event; Parquet: the same plus schema metadata
  key "forcewatch.episode" = JSON {"metadata": ..., "events": [...]}

Every writer writes to a temporary name beside the target and renames it; returns the path.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.episode import EpisodeLog
from pipeline.errors import SchemaError
from pipeline.schema import CHANNELS
from sim_collect.mcap_writer import (
    EVENT_JSON_SCHEMA,
    EVENT_SCHEMA_NAME,
    EVENTS_TOPIC,
    METADATA_NAME,
    POSE_TOPIC,
    STATE_FIELDS,
    STATE_JSON_SCHEMA,
    STATE_SCHEMA_NAME,
    STATE_TOPIC,
    TOOL_FRAME,
    TWIST_TOPIC,
    WORLD_FRAME,
    WRENCH_TOPIC,
    McapEpisodeWriter,
    metadata_to_record,
    write_episode_mcap,
)

METADATA_TOPIC = "/episode/metadata"  # ROS1 bags only
PARQUET_METADATA_KEY = b"forcewatch.episode"
STRING_TYPE = "std_msgs/msg/String"
POSE_COLUMNS: tuple[str, ...] = ("pos.x", "pos.y", "pos.z", "quat.w", "quat.x", "quat.y", "quat.z")
GEOMETRY_TOPICS: tuple[tuple[str, str], ...] = (
    (WRENCH_TOPIC, "geometry_msgs/msg/WrenchStamped"),
    (TWIST_TOPIC, "geometry_msgs/msg/TwistStamped"),
    (POSE_TOPIC, "geometry_msgs/msg/PoseStamped"),
)


def _discard(tmp: Path) -> None:
    if tmp.is_dir():
        shutil.rmtree(tmp)
    else:
        tmp.unlink(missing_ok=True)


def _atomic(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Call write(tmp) inside a private temporary folder beside path, then rename tmp to path.

    tmp has the final name (rosbag2 names its storage file after the bag folder).
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    _discard(staging)
    staging.mkdir()
    try:
        tmp = staging / target.name
        write(tmp)
        if target.is_dir():
            shutil.rmtree(target)
        tmp.replace(target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def has_pose(episode: EpisodeLog) -> bool:
    """Whether the episode has pos.* and quat.* columns (then /tcp/pose is written).

    Raises SchemaError when only some of them are present, as the MCAP writer does.
    """
    present = [k in episode.columns for k in POSE_COLUMNS]
    if any(present) and not all(present):
        missing = ", ".join(k for k, p in zip(POSE_COLUMNS, present, strict=True) if not p)
        raise SchemaError(f"pose columns are incomplete (missing: {missing})")
    return all(present)


def state_json(episode: EpisodeLog, i: int) -> str:
    """The /controller/state JSON text of sample i (same keys as the MCAP writer)."""
    out: dict[str, Any] = {"t_ns": int(episode.t_ns[i])}
    for key, name in STATE_FIELDS:
        if name in episode.columns:
            value = float(episode.columns[name][i])
            if key == "mode":
                out[key] = int(value)
            elif np.isfinite(value):
                out[key] = value
    return json.dumps(out)


def _has_state(episode: EpisodeLog) -> bool:
    return any(name in episode.columns for _, name in STATE_FIELDS)


def ros_message_dict(episode: EpisodeLog, topic: str, i: int) -> dict[str, Any]:
    """Sample i of a geometry topic as a nested dict in ROS2 field names (JSON MCAP payload)."""
    c = episode.columns
    t = int(episode.t_ns[i])
    header = {
        "stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000},
        "frame_id": WORLD_FRAME if topic == POSE_TOPIC else TOOL_FRAME,
    }

    def vec(prefix: str) -> dict[str, float]:
        return {ax: float(c[f"{prefix}.{ax}"][i]) for ax in ("x", "y", "z")}

    if topic == WRENCH_TOPIC:
        return {"header": header, "wrench": {"force": vec("force"), "torque": vec("torque")}}
    if topic == TWIST_TOPIC:
        return {"header": header, "twist": {"linear": vec("lin_vel"), "angular": vec("ang_vel")}}
    quat = {ax: float(c[f"quat.{ax}"][i]) for ax in ("x", "y", "z", "w")}
    return {"header": header, "pose": {"position": vec("pos"), "orientation": quat}}


def iter_records(episode: EpisodeLog) -> Iterator[tuple[int, str, int]]:
    """(t_ns, topic, sample index or event index) of every record in time order.

    Events come at their start stamp, before the samples of that stamp; geometry topics come
    wrench, twist, pose, then state.
    """
    topics = [t for t, _ in GEOMETRY_TOPICS if t != POSE_TOPIC or has_pose(episode)]
    if _has_state(episode):
        topics.append(STATE_TOPIC)
    events = sorted(range(len(episode.events)), key=lambda k: episode.events[k].start_ns)
    e = 0
    for i, t in enumerate(episode.t_ns.tolist()):
        while e < len(events) and episode.events[events[e]].start_ns <= t:
            yield episode.events[events[e]].start_ns, EVENTS_TOPIC, events[e]
            e += 1
        for topic in topics:
            yield t, topic, i
    for k in events[e:]:
        yield episode.events[k].start_ns, EVENTS_TOPIC, k


def _ros_message(typestore: Any, episode: EpisodeLog, topic: str, i: int, ros1: bool) -> Any:
    types = typestore.types
    t = int(episode.t_ns[i])
    stamp = types["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
    frame = WORLD_FRAME if topic == POSE_TOPIC else TOOL_FRAME
    header_cls = types["std_msgs/msg/Header"]
    header = (
        header_cls(seq=i, stamp=stamp, frame_id=frame)
        if ros1
        else header_cls(stamp=stamp, frame_id=frame)
    )
    vec3 = types["geometry_msgs/msg/Vector3"]
    c = episode.columns

    def v(prefix: str) -> Any:
        return vec3(
            x=float(c[f"{prefix}.x"][i]), y=float(c[f"{prefix}.y"][i]), z=float(c[f"{prefix}.z"][i])
        )

    if topic == WRENCH_TOPIC:
        wrench = types["geometry_msgs/msg/Wrench"](force=v("force"), torque=v("torque"))
        return types["geometry_msgs/msg/WrenchStamped"](header=header, wrench=wrench)
    if topic == TWIST_TOPIC:
        twist = types["geometry_msgs/msg/Twist"](linear=v("lin_vel"), angular=v("ang_vel"))
        return types["geometry_msgs/msg/TwistStamped"](header=header, twist=twist)
    point = types["geometry_msgs/msg/Point"](
        x=float(c["pos.x"][i]), y=float(c["pos.y"][i]), z=float(c["pos.z"][i])
    )
    quat = types["geometry_msgs/msg/Quaternion"](
        x=float(c["quat.x"][i]),
        y=float(c["quat.y"][i]),
        z=float(c["quat.z"][i]),
        w=float(c["quat.w"][i]),
    )
    pose = types["geometry_msgs/msg/Pose"](position=point, orientation=quat)
    return types["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)


def _json_text(episode: EpisodeLog, topic: str, index: int) -> str:
    if topic == EVENTS_TOPIC:
        return json.dumps(episode.events[index].to_json())
    return state_json(episode, index)


# --- MCAP ----------------------------------------------------------------------------------------


def write_mcap_ros2(path: str | os.PathLike[str], episode: EpisodeLog, **kwargs: Any) -> Path:
    """MCAP with ROS2 CDR encoding: exactly `sim_collect.mcap_writer.write_episode_mcap`."""
    return write_episode_mcap(path, episode, **kwargs)


def _geometry_json_schema(msgtype: str) -> dict[str, Any]:
    num = {"type": "number"}
    vec = {"type": "object", "properties": {"x": num, "y": num, "z": num}}
    header = {
        "type": "object",
        "properties": {
            "stamp": {
                "type": "object",
                "properties": {"sec": {"type": "integer"}, "nanosec": {"type": "integer"}},
            },
            "frame_id": {"type": "string"},
        },
    }
    body: dict[str, Any]
    if msgtype.endswith("WrenchStamped"):
        body = {"wrench": {"type": "object", "properties": {"force": vec, "torque": vec}}}
    elif msgtype.endswith("TwistStamped"):
        body = {"twist": {"type": "object", "properties": {"linear": vec, "angular": vec}}}
    else:
        quat = {"type": "object", "properties": {k: num for k in ("x", "y", "z", "w")}}
        body = {"pose": {"type": "object", "properties": {"position": vec, "orientation": quat}}}
    return {"title": msgtype, "type": "object", "properties": {"header": header, **body}}


def write_mcap_encoded(
    path: str | os.PathLike[str],
    episode: EpisodeLog,
    encoding: Literal["ros1", "json"],
    *,
    compression: Literal["zstd", "lz4", "none"] = "zstd",
) -> Path:
    """MCAP whose geometry topics use ros1msg/ros1 (rosbags serializer) or jsonschema/json.

    Schema names: ROS1 style "geometry_msgs/WrenchStamped" for ros1, ROS2 style
    "geometry_msgs/msg/WrenchStamped" for json. State and events are JSON in both.
    """
    from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
        compression
    ]
    typestore = get_typestore(Stores.ROS1_NOETIC)

    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            w = Writer(f, compression=comp)
            w.start(
                profile=Profile.ROS1 if encoding == "ros1" else "",
                library="forcewatch tests.synthetic.writers",
            )
            w.add_metadata(METADATA_NAME, metadata_to_record(episode.metadata))
            channels: dict[str, int] = {}
            for topic, msgtype in GEOMETRY_TOPICS:
                if topic == POSE_TOPIC and not has_pose(episode):
                    continue
                if encoding == "ros1":
                    msgdef, _ = typestore.generate_msgdef(msgtype)
                    sid = w.register_schema(
                        msgtype.replace("/msg/", "/"), SchemaEncoding.ROS1, msgdef.encode()
                    )
                    menc = MessageEncoding.ROS1
                else:
                    sid = w.register_schema(
                        msgtype,
                        SchemaEncoding.JSONSchema,
                        json.dumps(_geometry_json_schema(msgtype)).encode(),
                    )
                    menc = MessageEncoding.JSON
                channels[topic] = w.register_channel(topic, menc, sid)
            for topic, name, schema in (
                (STATE_TOPIC, STATE_SCHEMA_NAME, STATE_JSON_SCHEMA),
                (EVENTS_TOPIC, EVENT_SCHEMA_NAME, EVENT_JSON_SCHEMA),
            ):
                sid = w.register_schema(
                    name, SchemaEncoding.JSONSchema, json.dumps(schema).encode()
                )
                channels[topic] = w.register_channel(topic, MessageEncoding.JSON, sid)
            seq: dict[str, int] = dict.fromkeys(channels, 0)
            for t, topic, i in iter_records(episode):
                if topic in (STATE_TOPIC, EVENTS_TOPIC):
                    data = _json_text(episode, topic, i).encode()
                elif encoding == "ros1":
                    msg = _ros_message(typestore, episode, topic, i, ros1=True)
                    data = bytes(typestore.serialize_ros1(msg, msg.__msgtype__))
                else:
                    data = json.dumps(ros_message_dict(episode, topic, i)).encode()
                w.add_message(
                    channel_id=channels[topic],
                    log_time=t,
                    data=data,
                    publish_time=t,
                    sequence=seq[topic],
                )
                seq[topic] += 1
            w.finish()  # type: ignore[no-untyped-call]

    return _atomic(path, write)


def write_mcap_ros1(path: str | os.PathLike[str], episode: EpisodeLog) -> Path:
    """MCAP with ros1msg schemas and ros1-encoded geometry messages."""
    return write_mcap_encoded(path, episode, "ros1")


def write_mcap_json(path: str | os.PathLike[str], episode: EpisodeLog) -> Path:
    """MCAP with jsonschema schemas and JSON-encoded geometry messages."""
    return write_mcap_encoded(path, episode, "json")


# --- ROS bags ------------------------------------------------------------------------------------


def write_rosbag1(
    path: str | os.PathLike[str],
    episode: EpisodeLog,
    *,
    compression: Literal["none", "bz2", "lz4"] = "none",
) -> Path:
    """ROS1 bag (rosbags rosbag1 Writer, ROS1 Noetic typestore), optional chunk compression."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS1_NOETIC)
    string = typestore.types[STRING_TYPE]

    def write(tmp: Path) -> None:
        writer = Writer(tmp)
        if compression != "none":
            writer.set_compression(Writer.CompressionFormat[compression.upper()])
        with writer:
            conns = {
                topic: writer.add_connection(topic, msgtype, typestore=typestore)
                for topic, msgtype in GEOMETRY_TOPICS
                if topic != POSE_TOPIC or has_pose(episode)
            }
            for topic in (STATE_TOPIC, EVENTS_TOPIC):
                conns[topic] = writer.add_connection(topic, STRING_TYPE, typestore=typestore)
            meta = writer.add_connection(
                METADATA_TOPIC, STRING_TYPE, typestore=typestore, latching=1
            )
            text = json.dumps(episode.metadata, sort_keys=True)
            writer.write(
                meta, int(episode.t_ns[0]), typestore.serialize_ros1(string(data=text), STRING_TYPE)
            )
            for t, topic, i in iter_records(episode):
                if topic in (STATE_TOPIC, EVENTS_TOPIC):
                    msg = string(data=_json_text(episode, topic, i))
                else:
                    msg = _ros_message(typestore, episode, topic, i, ros1=True)
                writer.write(conns[topic], t, typestore.serialize_ros1(msg, msg.__msgtype__))

    return _atomic(path, write)


def write_rosbag2(
    path: str | os.PathLike[str],
    episode: EpisodeLog,
    *,
    storage: Literal["sqlite3", "mcap"] = "sqlite3",
    version: Literal[8, 9] = 9,
    compression: Literal["none", "file", "message"] = "none",
) -> Path:
    """ROS2 bag directory (rosbags rosbag2 Writer, Humble typestore), sqlite3 or mcap storage.

    Episode metadata goes to metadata.yaml custom_data; compression is zstd per file or message.
    """
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    string = typestore.types[STRING_TYPE]
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]

    def write(tmp: Path) -> None:
        writer = Writer(tmp, version=version, storage_plugin=plugin)
        if compression != "none":
            writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
        for key, value in metadata_to_record(episode.metadata).items():
            writer.set_custom_data(key, value)
        with writer:
            conns = {
                topic: writer.add_connection(topic, msgtype, typestore=typestore)
                for topic, msgtype in GEOMETRY_TOPICS
                if topic != POSE_TOPIC or has_pose(episode)
            }
            for topic in (STATE_TOPIC, EVENTS_TOPIC):
                conns[topic] = writer.add_connection(topic, STRING_TYPE, typestore=typestore)
            for t, topic, i in iter_records(episode):
                if topic in (STATE_TOPIC, EVENTS_TOPIC):
                    msg = string(data=_json_text(episode, topic, i))
                else:
                    msg = _ros_message(typestore, episode, topic, i, ros1=False)
                writer.write(conns[topic], t, typestore.serialize_cdr(msg, msg.__msgtype__))

    return _atomic(path, write)


# --- tables --------------------------------------------------------------------------------------


def episode_table(episode: EpisodeLog) -> dict[str, Any]:
    """Flat columns: t_ns, the episode's channels in schema order, label (int8), event (str)."""
    order = [c.name for c in CHANNELS if c.name in episode.columns and c.name != "label"]
    extra = sorted(k for k in episode.columns if k not in order and k != "label")
    table: dict[str, Any] = {"t_ns": np.asarray(episode.t_ns, dtype=np.int64)}
    for name in order + extra:
        table[name] = np.asarray(episode.columns[name], dtype=np.float64)
    table["label"] = episode.labels()
    table["event"] = np.asarray(episode.event_names(), dtype=object)
    return table


def write_csv(path: str | os.PathLike[str], episode: EpisodeLog) -> Path:
    """CSV with a header row of column names (see `episode_table`); floats round-trip exactly."""
    import pandas as pd

    frame = pd.DataFrame(episode_table(episode))

    def write(tmp: Path) -> None:
        frame.to_csv(tmp, index=False)

    return _atomic(path, write)


def write_parquet(path: str | os.PathLike[str], episode: EpisodeLog) -> Path:
    """Parquet of `episode_table` with metadata and events as JSON in the schema metadata."""
    # pyarrow ships no type information; use it through Any.
    pa: Any = importlib.import_module("pyarrow")
    pq: Any = importlib.import_module("pyarrow.parquet")

    table = pa.table(episode_table(episode))
    extra = {"metadata": episode.metadata, "events": [e.to_json() for e in episode.events]}
    table = table.replace_schema_metadata(
        {**(table.schema.metadata or {}), PARQUET_METADATA_KEY: json.dumps(extra).encode()}
    )

    def write(tmp: Path) -> None:
        pq.write_table(table, tmp)

    return _atomic(path, write)


# --- large files ---------------------------------------------------------------------------------


def write_large_mcap(
    path: str | os.PathLike[str],
    target_bytes: int,
    *,
    seed: int = 0,
    chunk_s: float = 10.0,
    rate_hz: float = 1000.0,
) -> tuple[Path, int]:
    """Stream a synthetic MCAP of at least target_bytes without holding it in memory.

    One continuous episode (stamps and velocity continue across chunks of chunk_s seconds; the
    pose holds for one sample at each seam); returns (path, samples written). Memory stays at
    one chunk; about 9 MB/s on one core (the mcap library's per-message cost dominates).
    """
    from tests.synthetic.generator import DEFAULT_START_NS, POSE_START, make_episode

    metadata = {
        "scenario": "synthetic_large",
        "seed": seed,
        "surface": "synthetic_plane",
        "gains": {},
        "versions": {},
        "rate_hz": rate_hz,
    }
    n_chunk = round(chunk_s * rate_hz)
    period_ns = 1e9 / rate_hz
    pose: tuple[float, ...] = POSE_START
    k = 0
    with McapEpisodeWriter(path, metadata) as writer:
        while True:
            start_ns = DEFAULT_START_NS + round(k * n_chunk * period_ns)
            ep = make_episode(
                seed,
                chunk_s,
                rate_hz,
                start_ns=start_ns,
                t0_s=k * n_chunk / rate_hz,
                pose_start=pose,
            )
            writer.write_samples(ep.t_ns, ep.columns)
            pose = tuple(
                float(ep.columns[n][-1])
                for n in ("pos.x", "pos.y", "pos.z", "quat.w", "quat.x", "quat.y", "quat.z")
            )
            k += 1
            # the file on disk lags by at most one MCAP chunk (1 MiB)
            if writer.bytes_written >= target_bytes:
                break
    return Path(path), k * n_chunk


__all__ = [
    "METADATA_TOPIC",
    "PARQUET_METADATA_KEY",
    "episode_table",
    "iter_records",
    "ros_message_dict",
    "state_json",
    "write_csv",
    "write_large_mcap",
    "write_mcap_encoded",
    "write_mcap_json",
    "write_mcap_ros1",
    "write_mcap_ros2",
    "write_parquet",
    "write_rosbag1",
    "write_rosbag2",
]


def write_service_event_bag(path: Path, storage: Literal["sqlite3", "mcap"] = "sqlite3") -> Path:
    """A rosbag2 folder (rosbags writer, Humble types) holding one message of the ROS2 service-
    event topic /add/_service_event and one std_msgs/Float64 2.5 on /w, at log times 1 and 2."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    # rosbags names the type example_interfaces/srv/msg/AddTwoInts_Event
    typs = get_types_from_msg("int64 a\nint64 b", "example_interfaces/srv/AddTwoInts_Event")
    store.register(typs)
    (event_type,) = typs
    types: Any = store.types
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        event = writer.add_connection("/add/_service_event", event_type, typestore=store)
        value = writer.add_connection("/w", "std_msgs/msg/Float64", typestore=store)
        writer.write(event, 1, store.serialize_cdr(types[event_type](a=1, b=2), event_type))
        msg = types["std_msgs/msg/Float64"](data=2.5)
        writer.write(value, 2, store.serialize_cdr(msg, "std_msgs/msg/Float64"))
    return path
