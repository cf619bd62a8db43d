"""tests.synthetic.writers: each format read back with the bare library gives the episode back."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.typesys import Stores, get_typestore

from pipeline.episode import EpisodeLog, Event
from pipeline.errors import SchemaError
from sim_collect.mcap_writer import (
    EVENTS_TOPIC,
    METADATA_NAME,
    POSE_TOPIC,
    STATE_TOPIC,
    TWIST_TOPIC,
    WRENCH_TOPIC,
)
from tests.synthetic import writers
from tests.synthetic.expected import TOPIC_FIELDS, TOPIC_FRAMES, channel_names, field, stamp_ns
from tests.synthetic.generator import Anomaly, make_episode

Rows = dict[str, list[tuple[int, Any]]]  # topic -> [(record time ns, decoded message)]


@pytest.fixture(scope="module")
def episode() -> EpisodeLog:
    return make_episode(21, 2.0, anomalies=[Anomaly("spike", 0.5), Anomaly("spike", 1.2)])


def check(ep: EpisodeLog, rows: Rows, json_strings: bool = False) -> None:
    """Geometry values, stamps and frames equal the episode; state and events JSON likewise."""
    for topic in (WRENCH_TOPIC, TWIST_TOPIC, POSE_TOPIC):
        got = rows[topic]
        assert [t for t, _ in got] == ep.t_ns.tolist()
        assert [stamp_ns(m) for _, m in got] == ep.t_ns.tolist()
        assert {field(m, "header.frame_id") for _, m in got} == {TOPIC_FRAMES[topic]}
        values = np.array([[field(m, p) for p, _ in TOPIC_FIELDS[topic]] for _, m in got])
        np.testing.assert_array_equal(values, ep.stack(channel_names(topic)))

    def text(m: Any) -> dict[str, Any]:
        out: dict[str, Any] = json.loads(m.data) if json_strings else m
        return out

    state = [text(m) for _, m in rows[STATE_TOPIC]]
    assert [s["t_ns"] for s in state] == ep.t_ns.tolist()
    np.testing.assert_array_equal([s["target_force"] for s in state], ep.columns["target_force.z"])
    events = rows[EVENTS_TOPIC]
    assert [Event.from_json(text(m)) for _, m in events] == ep.events
    assert [t for t, _ in events] == [e.start_ns for e in ep.events]


def read_mcap(path: Path, decode: Any) -> tuple[Rows, dict[str, dict[str, str]], str]:
    rows: Rows = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                value: Any = json.loads(message.data)
            else:
                assert schema is not None
                value = decode(message.data, schema.name)
            rows.setdefault(channel.topic, []).append((message.log_time, value))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        profile = reader.get_header().profile
    return rows, meta, profile


def test_mcap_ros1_encoding(tmp_path: Path, episode: EpisodeLog):
    store = get_typestore(Stores.ROS1_NOETIC)
    path = writers.write_mcap_ros1(tmp_path / "r1.mcap", episode)

    def decode(data: bytes, name: str) -> Any:
        assert name.startswith("geometry_msgs/") and "/msg/" not in name
        return store.deserialize_ros1(data, name.replace("/", "/msg/", 1))

    rows, meta, profile = read_mcap(path, decode)
    check(episode, rows)
    assert profile == "ros1"
    assert [m.header.seq for _, m in rows[WRENCH_TOPIC]] == list(range(len(episode)))
    assert json.loads(meta[METADATA_NAME]["seed"]) == 21


def test_mcap_json_encoding(tmp_path: Path, episode: EpisodeLog):
    path = writers.write_mcap_json(tmp_path / "j.mcap", episode)
    rows, meta, _ = read_mcap(path, None)
    check(episode, rows)
    assert meta[METADATA_NAME]["scenario"] == "synthetic"
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    names = {
        summary.channels[c].topic: s.name
        for c, s in ((c, summary.schemas[ch.schema_id]) for c, ch in summary.channels.items())
    }
    assert names[WRENCH_TOPIC] == "geometry_msgs/msg/WrenchStamped"


def test_mcap_ros2_is_the_sim_writer(tmp_path: Path, episode: EpisodeLog):
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    path = writers.write_mcap_ros2(tmp_path / "r2.mcap", episode)
    rows: Rows = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            decoder = factory.decoder_for(channel.message_encoding, schema)
            assert decoder is not None, channel.topic  # every channel is ROS 2, JSON ones too
            rows.setdefault(channel.topic, []).append((message.log_time, decoder(message.data)))
    check(episode, rows, json_strings=True)


@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_rosbag1(tmp_path: Path, episode: EpisodeLog, compression: str):
    store = get_typestore(Stores.ROS1_NOETIC)
    path = writers.write_rosbag1(tmp_path / "ep.bag", episode, compression=compression)  # type: ignore[arg-type]
    rows: Rows = {}
    with Reader1(path) as reader:
        assert reader.message_count == 4 * len(episode) + len(episode.events) + 1
        for conn, t, raw in reader.messages():
            rows.setdefault(conn.topic, []).append((t, store.deserialize_ros1(raw, conn.msgtype)))
        kinds = {c.topic: c.msgtype for c in reader.connections}
    assert kinds[WRENCH_TOPIC] == "geometry_msgs/msg/WrenchStamped"
    assert kinds[STATE_TOPIC] == "std_msgs/msg/String"
    check(episode, rows, json_strings=True)
    (meta,) = rows[writers.METADATA_TOPIC]
    assert json.loads(meta[1].data) == episode.metadata
    assert f"compression={compression}".encode() in path.read_bytes()  # chunk record header


@pytest.mark.parametrize(
    ("storage", "compression"), [("sqlite3", "none"), ("mcap", "none"), ("sqlite3", "message")]
)
def test_rosbag2(tmp_path: Path, episode: EpisodeLog, storage: str, compression: str):
    store = get_typestore(Stores.ROS2_HUMBLE)
    path = writers.write_rosbag2(
        tmp_path / "bag",
        episode,
        storage=storage,  # type: ignore[arg-type]
        compression=compression,  # type: ignore[arg-type]
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    suffix = {"sqlite3": ".db3", "mcap": ".mcap"}[storage]
    assert [p.name for p in path.iterdir() if p.suffix == suffix] == [f"bag{suffix}"]
    rows: Rows = {}
    with Reader2(path) as reader:
        declared = reader.message_count
        for conn, t, raw in reader.messages():
            rows.setdefault(conn.topic, []).append((t, store.deserialize_cdr(raw, conn.msgtype)))
        assert reader.compression_mode == ("" if compression == "none" else compression)
    assert declared == sum(len(v) for v in rows.values()) == 4 * len(episode) + 2
    check(episode, rows, json_strings=True)
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    custom = info["custom_data"]
    assert custom["scenario"] == "synthetic"
    assert json.loads(custom["versions"]) == episode.metadata["versions"]


def test_csv_and_parquet(tmp_path: Path, episode: EpisodeLog):
    csv = writers.write_csv(tmp_path / "ep.csv", episode)
    pq = writers.write_parquet(tmp_path / "ep.parquet", episode)
    for frame in (pd.read_csv(csv, keep_default_na=False), pd.read_parquet(pq)):
        assert frame["t_ns"].dtype == np.int64
        np.testing.assert_array_equal(frame["t_ns"].to_numpy(), episode.t_ns)
        for name, values in episode.columns.items():
            np.testing.assert_array_equal(frame[name].to_numpy(dtype=np.float64), values)
        np.testing.assert_array_equal(frame["label"].to_numpy(), episode.labels())
        assert frame["event"].astype(str).tolist() == episode.event_names()
    papq: Any = importlib.import_module("pyarrow.parquet")  # pyarrow has no type information
    meta = papq.read_schema(pq).metadata[writers.PARQUET_METADATA_KEY]
    extra = json.loads(meta)
    assert [Event.from_json(e) for e in extra["events"]] == episode.events
    assert extra["metadata"] == episode.metadata


def test_writer_failure_leaves_nothing(tmp_path: Path, episode: EpisodeLog):
    broken = EpisodeLog(episode.t_ns, {k: v for k, v in episode.columns.items() if k != "pos.y"})
    with pytest.raises(SchemaError, match=r"pose columns are incomplete \(missing: pos\.y\)"):
        writers.write_rosbag2(tmp_path / "bag", broken)
    with pytest.raises(KeyError, match=r"'force\.x'"):  # the test writer's own lookup
        writers.write_rosbag1(tmp_path / "ep.bag", EpisodeLog(episode.t_ns, {}))
    assert list(tmp_path.iterdir()) == []


def test_large_mcap_streams(tmp_path: Path):
    path, n = writers.write_large_mcap(tmp_path / "big.mcap", 3_000_000, chunk_s=2.0)
    assert path.stat().st_size >= 3_000_000 - (1 << 20)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    stats = summary.statistics
    assert stats.message_count == 4 * n
    assert stats.message_end_time - stats.message_start_time == (n - 1) * 1_000_000
