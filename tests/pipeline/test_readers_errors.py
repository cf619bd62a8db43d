"""Readers' errors name file, topic/field and reason exactly; known library pitfalls are handled."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
import yaml

from pipeline.episode import EpisodeLog
from pipeline.errors import ReaderError
from pipeline.readers import open_log
from pipeline.readers.rosbag2 import Rosbag2LogReader
from sim_collect.mcap_writer import STATE_TOPIC, WRENCH_TOPIC
from tests.synthetic import writers
from tests.synthetic.generator import make_episode

N = 40


@pytest.fixture(scope="module")
def episode() -> EpisodeLog:
    return make_episode(3, N / 1000.0, 1000.0)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory, episode: EpisodeLog) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("good")
    return {
        "mcap": writers.write_mcap_ros2(root / "a.mcap", episode),
        "mcap_json": writers.write_mcap_json(root / "c.mcap", episode),
        "bag": writers.write_rosbag1(root / "d.bag", episode, compression="lz4"),
        "ros2": writers.write_rosbag2(root / "g", episode),
        "csv": writers.write_csv(root / "h.csv", episode),
        "parquet": writers.write_parquet(root / "i.parquet", episode),
    }


def _message(exc: pytest.ExceptionInfo[ReaderError]) -> str:
    return str(exc.value)


# -- file-level errors ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["x.mcap", "x.bag", "x.db3", "x.csv", "x.parquet"])
def test_missing_file(tmp_path: Path, name: str) -> None:
    with pytest.raises(ReaderError) as exc:
        open_log(tmp_path / name)
    assert _message(exc) == f"file not found: {tmp_path / name}"


@pytest.mark.parametrize("name", ["x.mcap", "x.bag", "x.db3", "x.csv", "x.parquet"])
def test_zero_byte_file(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.touch()
    with pytest.raises(ReaderError) as exc:
        open_log(path)
    assert _message(exc) == f"empty file (0 bytes): {path}"


def test_unknown_format_and_bad_magic(tmp_path: Path) -> None:
    other = tmp_path / "x.h5"
    other.write_text("1 2 3\n")
    with pytest.raises(ReaderError) as exc:
        open_log(other)
    assert _message(exc) == (
        f"unknown log format: {other} (expected .mcap, .bag, .db3, .csv, .tsv, .txt, .dat, "
        ".parquet or a ROS2 bag directory)"
    )
    fake = tmp_path / "x.mcap"
    fake.write_bytes(b"not an mcap file at all, just text\n" * 4)
    with pytest.raises(ReaderError) as exc:
        open_log(fake)
    assert _message(exc) == f"not an MCAP file: {fake} (bad magic)"
    fake_bag = tmp_path / "x.bag"
    fake_bag.write_bytes(b"#NOTABAG\n" * 4)
    with pytest.raises(ReaderError) as exc:
        open_log(fake_bag)
    assert _message(exc) == f"not a ROS1 bag: {fake_bag} (File magic is invalid.)"
    folder = tmp_path / "nobag"
    folder.mkdir()
    with pytest.raises(ReaderError) as exc:
        open_log(folder)
    assert _message(exc) == f"not a ROS2 bag directory: {folder} (no metadata.yaml)"


def _cut(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


@pytest.mark.parametrize(
    ("key", "fraction", "reason"),
    [
        ("mcap", 0.5, "EndOfFile"),
        ("mcap", 0.97, None),
        ("bag", 0.5, "Bag index looks damaged: ('Header could not be read from file.',)"),
        ("parquet", 0.9, None),
        ("csv", 0.5, None),
    ],
)
def test_truncated_file(
    files: dict[str, Path], tmp_path: Path, key: str, fraction: float, reason: str | None
) -> None:
    src = files[key]
    cut = _cut(src, tmp_path / f"cut{src.suffix}", fraction)
    with pytest.raises(ReaderError) as exc:
        reader = open_log(cut)
        topic, field = (
            ("", "force.z") if key in ("csv", "parquet") else (WRENCH_TOPIC, "wrench.force.z")
        )
        for _ in reader.read_fields(topic, [field], stamp="t_ns" if topic == "" else "header"):
            pass
    assert _message(exc).startswith(f"truncated or damaged file: {cut} (")
    if reason is not None:
        assert _message(exc) == f"truncated or damaged file: {cut} ({reason})"


def test_mcap_is_read_chunk_by_chunk(tmp_path: Path) -> None:
    """Damage the last chunk: the first messages still come out, then the damage is an error."""
    from mcap.reader import SeekingReader

    from sim_collect.mcap_writer import McapEpisodeWriter

    long = make_episode(5, 0.5, 1000.0)
    path = tmp_path / "long.mcap"
    with McapEpisodeWriter(path, long.metadata, chunk_size=1 << 14) as writer:
        writer.write_samples(long.t_ns, long.columns)
    with path.open("rb") as stream:
        summary = SeekingReader(stream).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 3
    last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(path.read_bytes())
    middle = last.chunk_start_offset + last.chunk_length // 2
    data[middle : middle + 64] = bytes(64)
    path.write_bytes(bytes(data))
    chunks = open_log(path).read_fields(WRENCH_TOPIC, ["wrench.force.z"], chunk_size=100)
    assert len(next(chunks)) == 100
    with pytest.raises(ReaderError) as exc:
        for _ in chunks:
            pass
    assert _message(exc).startswith(f"truncated or damaged file: {path} (")


def test_truncated_ros2_storage(files: dict[str, Path], tmp_path: Path) -> None:
    bag = tmp_path / "g"
    bag.mkdir()
    (bag / "metadata.yaml").write_text((files["ros2"] / "metadata.yaml").read_text())
    _cut(files["ros2"] / "g.db3", bag / "g.db3", 0.5)
    with pytest.raises(ReaderError) as exc:
        open_log(bag)
    assert _message(exc).startswith(f"truncated or damaged file: {bag} (")


# -- topic and field errors ----------------------------------------------------------------------


def test_missing_topic(files: dict[str, Path]) -> None:
    have = "/controller/state, /ft_sensor/wrench, /tcp/pose, /tcp/twist"
    with pytest.raises(ReaderError) as exc:
        open_log(files["mcap"]).read_fields("/x", ["a"])  # raised at the call, not later
    assert _message(exc) == f"topic /x not found in a.mcap (have: {have})"
    with pytest.raises(ReaderError) as exc:
        list(open_log(files["bag"]).read_fields("/x", ["a"]))
    assert _message(exc) == (
        "topic /x not found in d.bag (have: /controller/state, /episode/metadata, "
        "/ft_sensor/wrench, /scenario/events, /tcp/pose, /tcp/twist)"
    )
    with pytest.raises(ReaderError) as exc:
        list(open_log(files["csv"]).read_fields("/x", ["force.x"]))
    assert _message(exc) == 'h.csv is a table: its topic is "" (asked for /x)'


@pytest.mark.parametrize(
    ("key", "name", "msgtype"),
    [
        ("mcap", "a.mcap", "geometry_msgs/msg/WrenchStamped"),
        ("mcap_json", "c.mcap", "geometry_msgs/msg/WrenchStamped"),
        ("bag", "d.bag", "geometry_msgs/msg/WrenchStamped"),
        ("ros2", "g", "geometry_msgs/msg/WrenchStamped"),
    ],
)
def test_missing_and_non_numeric_fields(
    files: dict[str, Path], key: str, name: str, msgtype: str
) -> None:
    reader = open_log(files[key])
    where = f"{msgtype} on {WRENCH_TOPIC} in {name}"
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields(WRENCH_TOPIC, ["wrench.force.x", "wrench.force.q"]))
    assert _message(exc) == (
        f"field wrench.force.q not found in {where} (wrench.force has: x, y, z)"
    )
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields(WRENCH_TOPIC, ["wrenchh.force.x"]))
    assert _message(exc) == (
        f"field wrenchh.force.x not found in {where} (the message has: header, wrench)"
    )
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields(WRENCH_TOPIC, ["header.frame_id"]))
    assert _message(exc) == f"field header.frame_id of {where} is not numeric (str)"
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields(WRENCH_TOPIC, ["wrench.force"]))
    assert _message(exc) == (
        f"field wrench.force of {where} is not numeric (a message with fields x, y, z)"
    )


def test_no_header_stamp(files: dict[str, Path]) -> None:
    with pytest.raises(ReaderError) as exc:
        list(open_log(files["mcap"]).read_fields(STATE_TOPIC, ["mode"]))
    assert _message(exc) == (
        f"JSON in std_msgs/msg/String on {STATE_TOPIC} in a.mcap has no header stamp (the "
        "message has: t_ns, mode, stiffness_scale, target_force, height_over_path); use stamp 'log'"
    )
    # A JSON field holding int nanoseconds can be the stamp.
    chunks = list(open_log(files["mcap"]).read_fields(STATE_TOPIC, ["mode"], stamp="t_ns"))
    assert sum(len(c) for c in chunks) == N


def test_non_json_topic(files: dict[str, Path]) -> None:
    with pytest.raises(ReaderError) as exc:
        list(open_log(files["mcap"]).read_json(WRENCH_TOPIC))
    assert _message(exc) == (
        f"topic {WRENCH_TOPIC} in a.mcap is not JSON (encoding cdr; expected JSON, or "
        "std_msgs/msg/String with channel metadata content_type: application/json)"
    )
    with pytest.raises(ReaderError) as exc:
        list(open_log(files["ros2"]).read_json(WRENCH_TOPIC))
    assert _message(exc) == (
        f"topic {WRENCH_TOPIC} in g is not JSON (geometry_msgs/msg/WrenchStamped; "
        "expected std_msgs/msg/String holding JSON)"
    )


def test_json_message_without_the_field(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "x.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        channel = writer.register_channel(
            "/j", "json", writer.register_schema("s", "jsonschema", b"{}")
        )
        for t, obj in enumerate([{"f": 1.0}, {"f": 2.0}, {"g": 3.0}]):
            writer.add_message(channel, log_time=t, data=json.dumps(obj).encode(), publish_time=t)
        writer.finish()  # type: ignore[no-untyped-call]
    with pytest.raises(ReaderError) as exc:
        list(open_log(path).read_fields("/j", ["f"], stamp="log"))
    assert _message(exc) == "message 2 of s on /j in x.mcap lacks a field of f (KeyError: 'f')"


def test_table_column_errors(files: dict[str, Path], tmp_path: Path) -> None:
    reader = open_log(files["csv"])
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields("", ["force.q"], stamp="t_ns"))
    assert _message(exc).startswith("column force.q not found in h.csv (have: t_ns, force.x, ")
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields("", ["force.x"]))
    assert _message(exc) == (
        "table h.csv has no header.stamp.secs/nsecs columns; give stamp as a column or "
        "'secs+nsecs:<secs col>,<nsecs col>'"
    )
    text = tmp_path / "text.csv"
    text.write_text("t,f\n1,2.0\n2,oops\n")
    with pytest.raises(ReaderError) as exc:
        list(open_log(text).read_fields("", ["f"], stamp="t"))
    assert _message(exc) == "column f of text.csv is not numeric (rows 0..1 hold e.g. 'oops')"


# -- pitfalls of the libraries (DESIGN.md) -------------------------------------------------------


def test_mcap_summary_without_channels_falls_back_to_streaming(
    tmp_path: Path, episode: EpisodeLog
) -> None:
    from mcap.reader import SeekingReader
    from mcap.writer import Writer

    path = tmp_path / "nosummary.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream, chunk_size=512, repeat_channels=False, repeat_schemas=False)
        writer.start(profile="", library="test")
        schema = writer.register_schema("s", "jsonschema", b"{}")
        channel = writer.register_channel("/f", "json", schema)
        for i, t in enumerate(episode.t_ns.tolist()):
            data = json.dumps({"f": float(episode.columns["force.z"][i])}).encode()
            writer.add_message(channel, log_time=t, data=data, publish_time=t)
        writer.finish()  # type: ignore[no-untyped-call]
    with path.open("rb") as stream, pytest.raises(KeyError):  # the pitfall is real
        list(SeekingReader(stream).iter_messages())
    reader = open_log(path)
    assert reader.topics()["/f"].count == N
    (chunk,) = reader.read_fields("/f", ["f"], stamp="log")
    np.testing.assert_array_equal(chunk.t_ns, episode.t_ns)
    np.testing.assert_array_equal(chunk.values[:, 0], episode.columns["force.z"])


def _qos(reliability: str) -> dict[str, Any]:
    zero = {"sec": 0, "nsec": 0}
    return {
        "history": "keep_last",
        "depth": 10,
        "reliability": reliability,
        "durability": "volatile",
        "deadline": zero,
        "lifespan": zero,
        "liveliness": "automatic",
        "liveliness_lease_duration": zero,
        "avoid_ros_namespace_conventions": False,
    }


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_qos_mismatch_falls_back_to_storage(
    tmp_path: Path, episode: EpisodeLog, storage: Literal["sqlite3", "mcap"]
) -> None:
    from rosbags.rosbag2 import Reader

    bag = writers.write_rosbag2(tmp_path / "qos", episode, storage=storage)
    meta_path = bag / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for topic in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if topic["topic_metadata"]["name"] == WRENCH_TOPIC:
            topic["topic_metadata"]["offered_qos_profiles"] = [_qos("best_effort")]
    meta_path.write_text(yaml.safe_dump(meta))
    with Reader(bag) as bare:  # the pitfall is real: rosbags reads nothing
        conns = [c for c in bare.connections if c.topic == WRENCH_TOPIC]
        assert conns[0].msgcount == N
        assert sum(1 for _ in bare.messages(connections=conns)) == 0
    chunks = list(open_log(bag).read_fields(WRENCH_TOPIC, ["wrench.force.z"]))
    (chunk,) = chunks
    np.testing.assert_array_equal(chunk.t_ns, episode.t_ns)
    np.testing.assert_array_equal(chunk.values[:, 0], episode.columns["force.z"])


def test_ros2_declared_count_mismatch_is_an_error(tmp_path: Path, episode: EpisodeLog) -> None:
    bag = writers.write_rosbag2(tmp_path / "count", episode)
    meta_path = bag / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for topic in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if topic["topic_metadata"]["name"] == WRENCH_TOPIC:
            topic["message_count"] = N + 5
    meta_path.write_text(yaml.safe_dump(meta))
    with pytest.raises(ReaderError) as exc:
        list(open_log(bag).read_fields(WRENCH_TOPIC, ["wrench.force.z"]))
    assert _message(exc) == (
        f"read {N} of {N + 5} messages declared for topic {WRENCH_TOPIC} in count "
        "(metadata and storage disagree)"
    )


def test_ros2_service_event_topics_are_filtered(tmp_path: Path) -> None:
    path = writers.write_service_event_bag(tmp_path / "srv")
    reader = open_log(path)
    assert isinstance(reader, Rosbag2LogReader)
    assert list(reader.topics()) == ["/w"]
    assert reader.service_event_topics == ["/add/_service_event"]
    (chunk,) = reader.read_fields("/w", ["data"], stamp="log")
    assert chunk.t_ns.tolist() == [2] and chunk.values.tolist() == [[2.5]]
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields("/add/_service_event", ["a"], stamp="log"))
    assert _message(exc) == (
        "topic /add/_service_event in srv is a ROS2 service-event topic (not read)"
    )
