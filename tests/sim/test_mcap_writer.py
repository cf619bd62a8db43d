"""sim_collect.mcap_writer: files read back with the bare mcap reader and mcap_ros2's decoder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from pipeline.episode import EpisodeLog, Event
from pipeline.errors import SchemaError
from sim_collect.mcap_writer import (
    EVENTS_TOPIC,
    METADATA_NAME,
    POSE_MSGDEF,
    POSE_TOPIC,
    STATE_TOPIC,
    STRING_MSGDEF,
    STRING_TYPE,
    TWIST_MSGDEF,
    TWIST_TOPIC,
    WRENCH_MSGDEF,
    WRENCH_TOPIC,
    McapEpisodeWriter,
    cdr_string,
    encode_stamped_cdr,
    write_episode_mcap,
)
from tests.synthetic.expected import TOPIC_FIELDS, TOPIC_FRAMES, channel_names, field, stamp_ns
from tests.synthetic.generator import make_episode

GEOMETRY = (WRENCH_TOPIC, TWIST_TOPIC, POSE_TOPIC)


def read_all(path: Path, seeking: bool = True) -> dict[str, list[tuple[int, int, Any]]]:
    """topic -> [(log_time, publish_time, decoded)] in file order; the JSON in the Strings of
    channels marked content_type application/json decoded by json."""
    out: dict[str, list[tuple[int, int, Any]]] = {}
    with path.open("rb") as f:
        cls = SeekingReader if seeking else NonSeekingReader
        reader = cls(f, decoder_factories=[DecoderFactory()])
        ros2 = DecoderFactory()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            decoder = ros2.decoder_for(channel.message_encoding, schema)
            assert decoder is not None
            value: Any = decoder(message.data)
            if channel.metadata.get("content_type") == "application/json":
                value = json.loads(value.data)
            out.setdefault(channel.topic, []).append(
                (message.log_time, message.publish_time, value)
            )
    return out


def check_geometry(
    ep: EpisodeLog, got: dict[str, list[tuple[int, int, Any]]], every: dict[str, int] | None = None
) -> None:
    every = every or {}
    for topic in GEOMETRY:
        rows = got[topic]
        k = every.get(topic, 1)
        t_exp = ep.t_ns[::k]
        assert [r[0] for r in rows] == t_exp.tolist()
        assert [r[1] for r in rows] == t_exp.tolist()
        assert [stamp_ns(r[2]) for r in rows] == t_exp.tolist()
        assert {r[2].header.frame_id for r in rows} == {TOPIC_FRAMES[topic]}
        values = np.array([[field(r[2], p) for p, _ in TOPIC_FIELDS[topic]] for r in rows])
        np.testing.assert_array_equal(values, ep.stack(channel_names(topic))[::k])


@pytest.fixture(scope="module")
def episode() -> EpisodeLog:
    return make_episode(7, 3.0, anomalies=("spike",))


def test_round_trip_values_stamps_frames_events_metadata(tmp_path: Path, episode: EpisodeLog):
    path = write_episode_mcap(tmp_path / "ep.mcap", episode)
    assert path == tmp_path / "ep.mcap"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.mcap"]  # no temp file left
    got = read_all(path)
    check_geometry(episode, got)

    state = got[STATE_TOPIC]
    assert [r[0] for r in state] == episode.t_ns.tolist()
    assert [r[2]["t_ns"] for r in state] == episode.t_ns.tolist()
    assert [r[2]["mode"] for r in state] == [0] * len(episode)
    np.testing.assert_array_equal(
        [r[2]["target_force"] for r in state], episode.columns["target_force.z"]
    )
    np.testing.assert_array_equal(
        [r[2]["stiffness_scale"] for r in state], episode.columns["stiffness_scale"]
    )
    assert all("abnormal_score" not in r[2] for r in state)

    events = got[EVENTS_TOPIC]
    assert [Event.from_json(r[2]) for r in events] == episode.events
    assert [r[0] for r in events] == [e.start_ns for e in episode.events]

    with path.open("rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        assert header.profile == "ros2"
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary = reader.get_summary()
    record = meta[METADATA_NAME]
    assert record["scenario"] == "synthetic"
    assert json.loads(record["seed"]) == 7
    assert record["surface"] == "synthetic_plane"
    assert json.loads(record["gains"]) == {}
    assert json.loads(record["versions"]) == episode.metadata["versions"]
    assert summary is not None
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert schemas[WRENCH_TOPIC].name == "geometry_msgs/msg/WrenchStamped"
    assert schemas[TWIST_TOPIC].name == "geometry_msgs/msg/TwistStamped"
    assert schemas[POSE_TOPIC].name == "geometry_msgs/msg/PoseStamped"
    assert {schemas[t].encoding for t in GEOMETRY} == {"ros2msg"}
    # The JSON topics are std_msgs/String (a ros2msg schema, CDR) marked as JSON, with the
    # JSON schema of their objects in the channel metadata: every channel is ROS 2.
    assert {schemas[t].encoding for t in (STATE_TOPIC, EVENTS_TOPIC)} == {"ros2msg"}
    assert {schemas[t].name for t in (STATE_TOPIC, EVENTS_TOPIC)} == {"std_msgs/msg/String"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    marked = {c.topic: c.metadata for c in summary.channels.values() if "json_schema" in c.metadata}
    assert set(marked) == {STATE_TOPIC, EVENTS_TOPIC}
    assert {m["content_type"] for m in marked.values()} == {"application/json"}
    assert json.loads(marked[STATE_TOPIC]["json_schema"])["required"] == ["t_ns"]
    assert summary.statistics is not None
    stats = summary.statistics.channel_message_counts
    counts = {summary.channels[cid].topic: n for cid, n in stats.items()}
    assert counts == {
        WRENCH_TOPIC: 3000,
        TWIST_TOPIC: 3000,
        POSE_TOPIC: 3000,
        STATE_TOPIC: 3000,
        EVENTS_TOPIC: 1,
    }
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}


def test_non_seeking_reader_and_lz4(tmp_path: Path, episode: EpisodeLog):
    path = write_episode_mcap(tmp_path / "ep.mcap", episode, compression="lz4")
    check_geometry(episode, read_all(path, seeking=False))
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {ci.compression for ci in summary.chunk_indexes} == {"lz4"}


@pytest.mark.parametrize(
    ("topic", "msgtype", "msgdef"),
    [
        (WRENCH_TOPIC, "geometry_msgs/msg/WrenchStamped", WRENCH_MSGDEF),
        (TWIST_TOPIC, "geometry_msgs/msg/TwistStamped", TWIST_MSGDEF),
        (POSE_TOPIC, "geometry_msgs/msg/PoseStamped", POSE_MSGDEF),
    ],
)
def test_cdr_bytes_match_mcap_ros2_encoder(topic: str, msgtype: str, msgdef: str):
    frame = TOPIC_FRAMES[topic]
    paths = [p for p, _ in TOPIC_FIELDS[topic]]
    t = np.array([0, 1, 999_999_999, 1_000_000_000, 1_700_000_123_456_789_012, -1_500_000_000])
    values = np.random.default_rng(0).normal(size=(t.size, len(paths)))
    buf, size = encode_stamped_cdr(t, frame, values)
    assert len(buf) == size * t.size
    encoder = serialize_dynamic(msgtype, msgdef)[msgtype]
    for i in range(t.size):
        sec, nsec = divmod(int(t[i]), 1_000_000_000)
        msg: dict[str, Any] = {
            "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame}
        }
        for j, path in enumerate(paths):
            *parents, leaf = path.split(".")
            node = msg
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = float(values[i, j])
        assert buf[i * size : (i + 1) * size] == bytes(encoder(msg))


def test_streaming_chunks_and_decimation(tmp_path: Path, episode: EpisodeLog):
    every = {POSE_TOPIC: 10, STATE_TOPIC: 7}
    path = tmp_path / "stream.mcap"
    with McapEpisodeWriter(path, episode.metadata, decimation=every) as writer:
        for lo, hi in ((0, 333), (333, 1000), (1000, 1001), (1001, len(episode))):
            writer.write_samples(
                episode.t_ns[lo:hi], {k: v[lo:hi] for k, v in episode.columns.items()}
            )
        for ev in episode.events:
            writer.write_event(ev)
        assert not path.exists()  # only the temporary file exists until the block ends
    assert writer.samples_written == len(episode)
    got = read_all(path)
    check_geometry(episode, got, every)
    assert [r[0] for r in got[STATE_TOPIC]] == episode.t_ns[::7].tolist()


def test_abnormal_score_written_when_finite(tmp_path: Path, episode: EpisodeLog):
    cols = dict(episode.columns)
    score = np.linspace(-5.0, 0.0, len(episode))
    score[:10] = np.nan  # no detector output yet
    cols["abnormal_score"] = score
    cols["mode"] = np.where(np.arange(len(episode)) > 2000, 1.0, 0.0)
    ep = EpisodeLog(episode.t_ns, cols, episode.events, episode.metadata)
    state = [r[2] for r in read_all(write_episode_mcap(tmp_path / "s.mcap", ep))[STATE_TOPIC]]
    assert all("abnormal_score" not in s for s in state[:10])
    np.testing.assert_array_equal([s["abnormal_score"] for s in state[10:]], score[10:])
    assert [s["mode"] for s in state] == cols["mode"].astype(int).tolist()


def test_bad_input_raises_and_leaves_no_file(tmp_path: Path, episode: EpisodeLog):
    path = tmp_path / "bad.mcap"
    cols = {k: v for k, v in episode.columns.items() if k != "torque.y"}
    with pytest.raises(SchemaError, match=r"bad\.mcap: column 'torque\.y' is missing"):
        write_episode_mcap(path, EpisodeLog(episode.t_ns, cols))
    cols = dict(episode.columns)
    cols["force.z"] = cols["force.z"].copy()
    cols["force.z"][17] = np.nan
    with pytest.raises(SchemaError, match=r"column 'force\.z' has a non-finite value .* row 17"):
        write_episode_mcap(path, EpisodeLog(episode.t_ns, cols))
    first = {k: v[:10] for k, v in episode.columns.items()}
    overlap = {k: v[5:15] for k, v in episode.columns.items()}
    with pytest.raises(SchemaError, match="strictly increasing"), McapEpisodeWriter(path) as w:
        w.write_samples(episode.t_ns[:10], first)
        w.write_samples(episode.t_ns[5:15], overlap)
    cols = {k: v for k, v in episode.columns.items() if k != "quat.w"}
    with pytest.raises(SchemaError, match=r"pose columns are incomplete \(missing: quat\.w\)"):
        write_episode_mcap(path, EpisodeLog(episode.t_ns, cols))
    with pytest.raises(SchemaError, match="cannot decimate topic '/nope'"):
        McapEpisodeWriter(path, decimation={"/nope": 2})
    assert list(tmp_path.iterdir()) == []


def test_metadata_strings(tmp_path: Path, episode: EpisodeLog):
    meta = {"scenario": "wipe", "seed": np.int64(4), "gains": {"K_c": np.array([1.0, 2.0])}}
    path = write_episode_mcap(
        tmp_path / "m.mcap", EpisodeLog(episode.t_ns, episode.columns, [], meta)
    )
    with path.open("rb") as f:
        (record,) = [dict(m.metadata) for m in make_reader(f).iter_metadata()]
    assert record == {"scenario": "wipe", "seed": "4", "gains": '{"K_c": [1.0, 2.0]}'}
    bad = EpisodeLog(episode.t_ns, episode.columns, [], {"surface": object()})
    with pytest.raises(SchemaError, match="episode metadata 'surface' cannot be stored as JSON"):
        write_episode_mcap(tmp_path / "bad.mcap", bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.mcap"]


def test_without_pose_or_state(tmp_path: Path, episode: EpisodeLog):
    keep = ("force.", "torque.", "lin_vel.", "ang_vel.")
    cols = {k: v for k, v in episode.columns.items() if k.startswith(keep)}
    got = read_all(write_episode_mcap(tmp_path / "min.mcap", EpisodeLog(episode.t_ns, cols)))
    assert sorted(got) == sorted([WRENCH_TOPIC, TWIST_TOPIC])


def test_twenty_seconds_at_1khz_round_trips_every_message(tmp_path: Path):
    # Its speed is measured by tests/bench/bench_mcap_writer.py (a wall-time bound here failed
    # on a loaded machine at 70 times its idle figure; tests check behaviour).
    ep = make_episode(1, 20.0)
    got = read_all(write_episode_mcap(tmp_path / "long.mcap", ep))
    assert {topic: len(msgs) for topic, msgs in got.items()}[WRENCH_TOPIC] == 20_000
    assert all(len(msgs) == 20_000 for topic, msgs in got.items() if topic != EVENTS_TOPIC)


def test_simulator_episode_round_trips(tmp_path: Path):
    from sim_collect.runner import run_episode

    ep = run_episode("flat", 1, 1.0)  # abnormal_score is nan without a detector
    got = read_all(write_episode_mcap(tmp_path / "sim.mcap", ep))
    check_geometry(ep, got)
    state = [r[2] for r in got[STATE_TOPIC]]
    assert len(state) == len(ep) and all("abnormal_score" not in s for s in state)
    np.testing.assert_array_equal(
        [s["stiffness_scale"] for s in state], ep.columns["stiffness_scale"]
    )


@pytest.mark.parametrize("text", ["", "{}", '{"kind":"collision","start_ns":1}', "é" * 3])
def test_string_payloads_are_byte_identical_to_mcap_ros2(text: str) -> None:
    encoder = serialize_dynamic(STRING_TYPE, STRING_MSGDEF)[STRING_TYPE]
    assert cdr_string(text.encode()) == bytes(encoder({"data": text}))
