"""Readers on recordings made by other projects (../shared/realdata; skipped when absent)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.errors import ReaderError
from pipeline.readers import LogReader, open_log
from pipeline.readers.rosbag1 import Rosbag1LogReader
from pipeline.readers.rosbag2 import Rosbag2LogReader

REALDATA = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
pytestmark = pytest.mark.skipif(
    not REALDATA.is_dir(), reason=f"real recordings not found at {REALDATA}"
)

ROS1_TOPIC_COUNTS = {
    "/rosout": 10,
    "/tf": 2688,
    "/tf_static": 1,
    "/turtle1/cmd_vel": 357,
    "/turtle1/color_sensor": 1351,
    "/turtle1/pose": 1344,
    "/turtle2/cmd_vel": 208,
    "/turtle2/color_sensor": 1344,
    "/turtle2/pose": 1344,
}


def _read(reader: LogReader, topic: str, fields: list[str], stamp: str) -> tuple[Any, Any]:
    chunks = list(reader.read_fields(topic, fields, stamp=stamp, chunk_size=500))
    return np.concatenate([c.t_ns for c in chunks]), np.concatenate([c.values for c in chunks])


@pytest.mark.parametrize("name", ["example.bag", "example-bz2.bag", "example-lz4.bag"])
def test_ros1_turtlesim_bags(name: str) -> None:
    reader = open_log(REALDATA / "ros1" / name)
    assert isinstance(reader, Rosbag1LogReader)
    topics = reader.topics()
    assert {k: v.count for k, v in topics.items()} == ROS1_TOPIC_COUNTS
    assert topics["/turtle1/pose"].msgtype == "turtlesim/msg/Pose"
    t_ns, values = _read(reader, "/turtle1/pose", ["x", "y", "theta", "linear_velocity"], "log")
    assert values.shape == (1344, 4)
    assert np.all(np.diff(t_ns) >= 0)
    assert values[:, 0].min() > 0.0 and values[:, 0].max() < 11.1  # turtlesim's 11 m square
    # /rosout has three connections (one per publishing node); all are merged, stamped by header.
    t_ns, values = _read(reader, "/rosout", ["level"], "header")
    assert len(t_ns) == 10 and set(values[:, 0].tolist()) <= {1.0, 2.0, 4.0, 8.0, 16.0}


def test_ros1_compressions_give_identical_values() -> None:
    fields = ["linear.x", "angular.z"]
    plain = _read(open_log(REALDATA / "ros1" / "example.bag"), "/turtle1/cmd_vel", fields, "log")
    for name in ("example-bz2.bag", "example-lz4.bag"):
        other = _read(open_log(REALDATA / "ros1" / name), "/turtle1/cmd_vel", fields, "log")
        np.testing.assert_array_equal(other[0], plain[0])
        np.testing.assert_array_equal(other[1], plain[1])


def test_ros1_unsorted_chunks_and_json_strings() -> None:
    reader = open_log(REALDATA / "ros1" / "example-unsorted-chunks.bag")
    assert reader.topics()["foo"].count == 3
    # The messages are the strings "1", "2", "3": valid JSON, but not JSON objects.
    with pytest.raises(ReaderError) as exc:
        list(reader.read_json("foo"))
    assert str(exc.value) == (
        "message 0 on foo in example-unsorted-chunks.bag holds JSON int, expected an object"
    )
    chunks = list(Rosbag1LogReader(reader.path)._decoded("foo"))
    assert [t for t, _, _ in chunks] == [1_000_000_000, 2_000_000_000, 3_000_000_000]
    assert [m.data for _, m, _ in chunks] == ["1", "2", "3"]  # type: ignore[attr-defined]


def test_ros1_no_messages_and_empty_file() -> None:
    reader = open_log(REALDATA / "ros1" / "no-messages.bag")
    assert reader.topics() == {}
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields("/tf", ["x"]))
    assert str(exc.value) == "topic /tf not found in no-messages.bag (have: no topics)"
    empty = REALDATA / "ros1" / "empty-file.bag"
    with pytest.raises(ReaderError) as exc:
        open_log(empty)
    assert str(exc.value) == f"empty file (0 bytes): {empty}"


@pytest.mark.parametrize(
    "rel",
    [
        "ros2/test_bag_mcap",
        "ros2/test_bag_sqlite3",
        "ros2/test_bag_sqlite3/test_bag_sqlite3.db3",
        "ros2/test_bag_mcap/test_bag_mcap.mcap",
    ],
)
def test_ros2_bags_and_storage_files(rel: str) -> None:
    reader = open_log(REALDATA / rel)
    if not rel.endswith(".mcap"):
        assert isinstance(reader, Rosbag2LogReader)
    topics = reader.topics()
    assert len(topics) == 94
    # This MCAP storage file has no statistics record, so the MCAP reader cannot count.
    expected_count = None if rel.endswith(".mcap") else 2
    assert all(info.count == expected_count for info in topics.values())
    wrench = "/test/geometry_msgs/wrench_stamped"
    assert topics[wrench].msgtype == "geometry_msgs/msg/WrenchStamped"
    fields = [f"wrench.{a}.{b}" for a in ("force", "torque") for b in "xyz"]
    t_ns, values = _read(reader, wrench, fields, "header")
    assert len(t_ns) == 2 and t_ns[0] > 1_700_000_000 * 10**9
    np.testing.assert_allclose(values[0], [10.0, 5.0, 2.0, 0.1, 0.2, 0.3])
    t_ns, values = _read(
        reader, "/test/geometry_msgs/twist_stamped", ["twist.linear.x", "twist.angular.z"], "log"
    )
    assert values.shape == (2, 2)
    t_ns, values = _read(reader, "/test/sensor_msgs/joint_state", ["position[0]"], "header")
    assert values.shape == (2, 1)


def test_kuka_iiwa_csv() -> None:
    reader = open_log(REALDATA / "csv" / "kuka_iiwa_tag_multimodal.csv")
    wrench = [f".CartesianWrench.wrench.{a}.{b}" for a in ("force", "torque") for b in "xyz"]
    split = "secs+nsecs:.CartesianWrench.header.stamp.secs,.CartesianWrench.header.stamp.nsecs"
    t_ns, values = _read(reader, "", wrench, split)
    assert values.shape == (3012, 6)
    assert np.all(np.isfinite(values))
    duration_s = (t_ns[-1] - t_ns[0]) / 1e9
    assert 25.0 < duration_s < 35.0
    np.testing.assert_allclose(values[0, :3], [0.335797492892, 0.358354211829, 1.31488206976])
    # "header" finds the first header.stamp.secs/nsecs pair (the recording's own header).
    t_header, _ = _read(reader, "", wrench[:1], "header")
    assert t_header[0] == 1516841020 * 10**9 + 145_000_000
    with pytest.raises(ReaderError) as exc:
        _read(reader, "", [".CartesianWrench.header.frame_id"], "header")
    assert str(exc.value) == (
        "column .CartesianWrench.header.frame_id of kuka_iiwa_tag_multimodal.csv is not "
        "numeric (rows 0..499 hold e.g. 'Flange of LBR_iiwa_7_R800_1')"
    )
