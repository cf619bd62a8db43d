"""Readers round-trip every synthetic log format: values, header/log stamps, JSON, metadata."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.episode import EpisodeLog
from pipeline.readers import FieldChunk, LogReader, TopicInfo, open_log
from pipeline.readers.mcap import McapLogReader
from pipeline.readers.rosbag1 import Rosbag1LogReader
from pipeline.readers.rosbag2 import Rosbag2LogReader
from pipeline.readers.table import TableLogReader
from sim_collect.mcap_writer import (
    EVENTS_TOPIC,
    STATE_TOPIC,
    TWIST_TOPIC,
    WRENCH_TOPIC,
    metadata_to_record,
)
from tests.synthetic import writers
from tests.synthetic.expected import TOPIC_FIELDS, channel_names
from tests.synthetic.generator import Anomaly, make_episode

N_SAMPLES = 150
CHUNK = 64  # smaller than the episode, so several chunks and a short last one are read

WRITERS: dict[str, tuple[str, Callable[[Path, EpisodeLog], Path], type]] = {
    "mcap_ros2": ("a.mcap", writers.write_mcap_ros2, McapLogReader),
    "mcap_ros1": ("b.mcap", writers.write_mcap_ros1, McapLogReader),
    "mcap_json": ("c.mcap", writers.write_mcap_json, McapLogReader),
    "rosbag1": ("d.bag", writers.write_rosbag1, Rosbag1LogReader),
    "rosbag1_bz2": (
        "e.bag",
        lambda p, e: writers.write_rosbag1(p, e, compression="bz2"),
        Rosbag1LogReader,
    ),
    "rosbag1_lz4": (
        "f.bag",
        lambda p, e: writers.write_rosbag1(p, e, compression="lz4"),
        Rosbag1LogReader,
    ),
    "rosbag2_sqlite3": ("g_bag", writers.write_rosbag2, Rosbag2LogReader),
    "rosbag2_mcap": (
        "h_bag",
        lambda p, e: writers.write_rosbag2(p, e, storage="mcap"),
        Rosbag2LogReader,
    ),
    "csv": ("i.csv", writers.write_csv, TableLogReader),
    "parquet": ("j.parquet", writers.write_parquet, TableLogReader),
}
MESSAGE_FORMATS = [k for k in WRITERS if k not in ("csv", "parquet")]


@pytest.fixture(scope="module")
def episode() -> EpisodeLog:
    # The episode holds an event, so /scenario/events exists in every format.
    return make_episode(
        7, N_SAMPLES / 1000.0, 1000.0, anomalies=[Anomaly("spike", start_s=0.05, duration_s=0.02)]
    )


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory, episode: EpisodeLog) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("logs")
    return {key: write(root / name, episode) for key, (name, write, _) in WRITERS.items()}


def _concat(chunks: list[FieldChunk]) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.concatenate([c.t_ns for c in chunks]),
        np.concatenate([c.values for c in chunks]),
    )


@pytest.mark.parametrize("fmt", list(WRITERS))
def test_open_log_picks_the_reader(fmt: str, logs: dict[str, Path]) -> None:
    reader = open_log(logs[fmt])
    assert type(reader) is WRITERS[fmt][2]
    assert isinstance(reader, LogReader)
    assert reader.path == logs[fmt]


@pytest.mark.parametrize("fmt", MESSAGE_FORMATS)
@pytest.mark.parametrize("topic", [WRENCH_TOPIC, TWIST_TOPIC])
def test_message_logs_round_trip_values_and_header_stamps(
    fmt: str, topic: str, logs: dict[str, Path], episode: EpisodeLog
) -> None:
    reader = open_log(logs[fmt])
    paths = [path for path, _ in TOPIC_FIELDS[topic]]
    chunks = list(reader.read_fields(topic, paths, chunk_size=CHUNK))
    assert [len(c) for c in chunks] == [64, 64, 22]
    assert all(c.t_ns.dtype == np.int64 and c.values.dtype == np.float64 for c in chunks)
    t_ns, values = _concat(chunks)
    np.testing.assert_array_equal(t_ns, episode.t_ns)
    np.testing.assert_array_equal(values, episode.stack(list(channel_names(topic))))


@pytest.mark.parametrize("fmt", MESSAGE_FORMATS)
def test_topics_report_types_and_counts(fmt: str, logs: dict[str, Path]) -> None:
    topics = open_log(logs[fmt]).topics()
    wrench = topics[WRENCH_TOPIC]
    assert isinstance(wrench, TopicInfo)
    assert wrench.count == N_SAMPLES
    assert wrench.msgtype in ("geometry_msgs/msg/WrenchStamped", "geometry_msgs/WrenchStamped")
    assert topics[EVENTS_TOPIC].count == 1


@pytest.mark.parametrize("fmt", ["mcap_ros2", "rosbag1", "rosbag2_sqlite3"])
def test_log_stamps_are_the_record_times(
    fmt: str, logs: dict[str, Path], episode: EpisodeLog
) -> None:
    # The writers log each message at its sample time, so log time equals the header stamp.
    chunks = list(open_log(logs[fmt]).read_fields(WRENCH_TOPIC, ["wrench.force.z"], stamp="log"))
    t_ns, values = _concat(chunks)
    np.testing.assert_array_equal(t_ns, episode.t_ns)
    np.testing.assert_array_equal(values[:, 0], episode.columns["force.z"])


@pytest.mark.parametrize("fmt", MESSAGE_FORMATS)
def test_json_topics_give_events_and_state(
    fmt: str, logs: dict[str, Path], episode: EpisodeLog
) -> None:
    reader = open_log(logs[fmt])
    events = list(reader.read_json(EVENTS_TOPIC))
    assert len(events) == 1
    t_ns, event = events[0]
    assert t_ns == episode.events[0].start_ns
    assert event == episode.events[0].to_json()
    state = list(reader.read_json(STATE_TOPIC))
    assert len(state) == N_SAMPLES
    assert [s["t_ns"] for _, s in state] == episode.t_ns.tolist()


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_tables_round_trip_columns(fmt: str, logs: dict[str, Path], episode: EpisodeLog) -> None:
    reader = open_log(logs[fmt])
    assert list(reader.topics()) == [""]
    names = [*channel_names(WRENCH_TOPIC), *channel_names(TWIST_TOPIC)]
    chunks = list(reader.read_fields("", names, stamp="t_ns", chunk_size=CHUNK))
    assert [len(c) for c in chunks] == [64, 64, 22]
    t_ns, values = _concat(chunks)
    np.testing.assert_array_equal(t_ns, episode.t_ns)
    np.testing.assert_array_equal(values, episode.stack(names))


def test_table_stamps_from_float_seconds_and_split_columns(tmp_path: Path) -> None:
    import pandas as pd

    path = tmp_path / "split.csv"
    pd.DataFrame(
        {
            "secs": [10, 10, 11],
            "nsecs": [0, 500_000_000, 250_000_000],
            "time_s": [10.0, 10.5, 11.25],
            "f": [1.0, 2.0, 3.0],
        }
    ).to_csv(path, index=False)
    reader = open_log(path)
    expected = [10_000_000_000, 10_500_000_000, 11_250_000_000]
    for stamp in ("secs+nsecs:secs,nsecs", "time_s"):
        (chunk,) = reader.read_fields("", ["f"], stamp=stamp)
        assert chunk.t_ns.tolist() == expected
        assert chunk.values[:, 0].tolist() == [1.0, 2.0, 3.0]


def test_metadata_records(logs: dict[str, Path], episode: EpisodeLog) -> None:
    record = metadata_to_record(episode.metadata)
    assert open_log(logs["mcap_ros2"]).metadata()["episode"] == record
    assert open_log(logs["mcap_ros1"]).metadata()["episode"] == record
    assert open_log(logs["rosbag2_sqlite3"]).metadata()["custom_data"] == record
    parquet = open_log(logs["parquet"]).metadata()["parquet"]
    assert json.loads(parquet["forcewatch.episode"])["metadata"] == json.loads(
        json.dumps(episode.metadata)
    )


def test_indexed_fields_of_sequences(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: Any = store.types
    path = tmp_path / "joints"
    with Writer(path, version=9) as writer:
        conn = writer.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=store)
        for i in range(3):
            msg = types["sensor_msgs/msg/JointState"](
                header=types["std_msgs/msg/Header"](
                    stamp=types["builtin_interfaces/msg/Time"](sec=5, nanosec=i), frame_id=""
                ),
                name=["a1", "a2"],
                position=np.array([0.1 * i, 0.2 * i]),
                velocity=np.array([], dtype=np.float64),
                effort=np.array([], dtype=np.float64),
            )
            writer.write(conn, 100 + i, store.serialize_cdr(msg, msg.__msgtype__))
    (chunk,) = open_log(path).read_fields("/joint_states", ["position[1]", "position[0]"])
    assert chunk.t_ns.tolist() == [5_000_000_000, 5_000_000_001, 5_000_000_002]
    np.testing.assert_allclose(chunk.values, [[0.0, 0.0], [0.2, 0.1], [0.4, 0.2]])
