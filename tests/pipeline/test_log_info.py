"""`forcewatch info` on files written by the libraries' own writers and on real recordings."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mcap.writer import Writer as McapWriter
from typer.testing import CliRunner

from forcewatch.cli import build_app
from pipeline.episode import EpisodeLog
from sim_collect.mcap_writer import EVENTS_TOPIC, POSE_TOPIC, TWIST_TOPIC, WRENCH_TOPIC
from tests.synthetic import writers
from tests.synthetic.generator import Anomaly, make_episode

REPO = Path(__file__).resolve().parents[2]
REALDATA = REPO.parent / "shared" / "realdata"
needs_realdata = pytest.mark.skipif(
    not REALDATA.is_dir(), reason=f"real recordings not found at {REALDATA}"
)
N = 200

WRITERS: dict[str, tuple[str, str, Callable[[Path, EpisodeLog], Path]]] = {
    "mcap_ros2": ("a.mcap", "mcap", writers.write_mcap_ros2),
    "mcap_ros1": ("b.mcap", "mcap", writers.write_mcap_ros1),
    "mcap_json": ("c.mcap", "mcap", writers.write_mcap_json),
    "rosbag1": ("d.bag", "ros1", writers.write_rosbag1),
    "rosbag2_sqlite3": ("e_bag", "ros2", writers.write_rosbag2),
    "rosbag2_mcap": ("f_bag", "ros2", lambda p, e: writers.write_rosbag2(p, e, storage="mcap")),
    "csv": ("g.csv", "csv", writers.write_csv),
    "parquet": ("h.parquet", "parquet", writers.write_parquet),
}


@pytest.fixture(scope="module")
def episode() -> EpisodeLog:
    return make_episode(3, N / 1000.0, 1000.0, anomalies=[Anomaly("spike", 0.05, 0.02)])


def _info(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(build_app(), ["info", *args])
    return result.exit_code, result.output


def _json(*args: str) -> dict[str, Any]:
    code, out = _info(*args, "--json")
    assert code == 0, out
    data: dict[str, Any] = json.loads(out)
    return data


@pytest.mark.parametrize("kind", list(WRITERS))
def test_info_on_every_format(kind: str, episode: EpisodeLog, tmp_path: Path) -> None:
    name, fmt, write = WRITERS[kind]
    path = write(tmp_path / name, episode)
    data = _json(str(path))
    t0, t1 = int(episode.t_ns[0]), int(episode.t_ns[-1])
    assert data["path"] == str(path) and data["format"] == fmt
    assert data["start_ns"] == t0 and data["end_ns"] == t1
    assert data["duration_s"] == pytest.approx((t1 - t0) / 1e9)
    topics = {t["topic"]: t for t in data["topics"]}
    signals = ["force.x", "lin_vel.z"] if fmt in ("csv", "parquet") else [WRENCH_TOPIC, TWIST_TOPIC]
    for topic in signals:
        entry = topics[topic]
        assert entry["readable"] is True, entry
        assert entry["messages"] == N
        assert entry["rate_hz"] == pytest.approx(1000.0, rel=1e-3)
        assert entry["start_ns"] == t0 and entry["end_ns"] == t1
    if fmt not in ("csv", "parquet"):
        assert topics[WRENCH_TOPIC]["type"].startswith("geometry_msgs/")
        assert topics[WRENCH_TOPIC]["type"].endswith("WrenchStamped")
        assert topics[POSE_TOPIC]["readable"] is True
        assert topics[EVENTS_TOPIC]["readable"] is True and topics[EVENTS_TOPIC]["messages"] == 1
    else:
        assert topics["event"]["readable"] is False  # event kind names are text, not numbers
        assert "is not numeric" in topics["event"]["reason"]
    assert [t["topic"] for t in data["topics"]] != []


def test_text_report_and_recipe_channels(episode: EpisodeLog, tmp_path: Path) -> None:
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)
    code, out = _info(str(path), "--recipe", str(REPO / "datasets" / "sim.yaml"))
    assert code == 0, out
    lines = out.splitlines()
    assert lines[0] == f"path:      {path}" and lines[1] == "format:    mcap"
    assert lines[2] == f"duration:  {(N - 1) / 1000:.3f} s"
    wrench = next(line for line in lines if line.strip().startswith(WRENCH_TOPIC))
    assert f"{N} msgs" in wrench and "1000.0 Hz" in wrench
    assert wrench.endswith("readable [force, torque]")
    events = next(line for line in lines if line.strip().startswith(EVENTS_TOPIC))
    assert events.endswith("readable [events]")


def test_recipe_fields_a_file_lacks_are_not_readable(episode: EpisodeLog, tmp_path: Path) -> None:
    # ROS1 bags carry the controller state as std_msgs/String JSON: sim.yaml's numeric fields
    # of /controller/state are not in it, and info says so (as `dataset` would fail).
    path = writers.write_rosbag1(tmp_path / "ep.bag", episode)
    data = _json(str(path), "--recipe", str(REPO / "datasets" / "sim.yaml"))
    state = {t["topic"]: t for t in data["topics"]}["/controller/state"]
    assert state["readable"] is False
    assert state["channels"] == ["target_force.z", "height_over_path", "stiffness_scale", "mode"]
    assert state["reason"].startswith("field target_force not found in std_msgs/msg/String")


def test_undecodable_topic_is_listed_not_readable(tmp_path: Path) -> None:
    path = tmp_path / "bad_topic.mcap"
    with path.open("wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="ros2")
        schema = writer.register_schema(
            "geometry_msgs/msg/Vector3", "ros2msg", b"float64 x\nfloat64 y\nfloat64 z\n"
        )
        good = writer.register_channel("/good", "cdr", schema)
        bad = writer.register_channel("/bad", "cdr", schema)
        cdr = b"\x00\x01\x00\x00" + b"\x00" * 24  # CDR header + three float64
        for i in range(10):
            t = 1_000_000_000 + i * 10_000_000
            writer.add_message(good, t, cdr, t)
            writer.add_message(bad, t, b"\x00\x01", t)  # too short to hold a Vector3
        writer.finish()  # type: ignore[no-untyped-call]
    data = _json(str(path))
    topics = {t["topic"]: t for t in data["topics"]}
    assert topics["/good"]["readable"] is True and topics["/good"]["messages"] == 10
    assert topics["/good"]["rate_hz"] == pytest.approx(100.0)
    assert topics["/good"]["fields"] == ["x"]
    assert topics["/bad"]["readable"] is False and topics["/bad"]["messages"] == 10
    assert topics["/bad"]["reason"].startswith("cannot decode message 0 on topic /bad")
    code, out = _info(str(path))
    assert code == 0
    assert "NOT readable: cannot decode message 0 on topic /bad" in out


def test_bad_files_are_one_error_line(episode: EpisodeLog, tmp_path: Path) -> None:
    good = writers.write_mcap_ros2(tmp_path / "ok.mcap", episode)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:4000])
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    cases = {
        garbage: f"error: not an MCAP file: {garbage} (bad magic)",
        cut: f"error: truncated or damaged file: {cut} (EndOfFile)",
        empty: f"error: empty file (0 bytes): {empty}",
        tmp_path / "nope.mcap": f"error: file not found: {tmp_path / 'nope.mcap'}",
        tmp_path / "notes.txt": f"error: file not found: {tmp_path / 'notes.txt'}",
    }
    for path, message in cases.items():
        code, out = _info(str(path))
        assert code == 1, out
        assert out.strip() == message


@needs_realdata
def test_real_ros1_bag() -> None:
    data = _json(str(REALDATA / "ros1" / "example.bag"))
    assert data["format"] == "ros1"
    assert data["duration_s"] == pytest.approx(21.7, abs=0.01)
    assert sum(t["messages"] for t in data["topics"]) == 8647
    assert all(t["readable"] for t in data["topics"])
    pose = {t["topic"]: t for t in data["topics"]}["/turtle1/pose"]
    assert pose["type"] == "turtlesim/msg/Pose" and pose["messages"] == 1344
    assert pose["rate_hz"] == pytest.approx(62.5, rel=0.01)


@needs_realdata
@pytest.mark.parametrize(
    "rel", ["ros2/test_bag_mcap", "ros2/test_bag_sqlite3/test_bag_sqlite3.db3"]
)
def test_real_ros2_bags(rel: str) -> None:
    data = _json(str(REALDATA / rel))
    assert data["format"] == "ros2" and len(data["topics"]) == 94
    topics = {t["topic"]: t for t in data["topics"]}
    wrench = topics["/test/geometry_msgs/wrench_stamped"]
    assert wrench["readable"] is True and wrench["messages"] == 2
    not_read = sorted(t["topic"] for t in data["topics"] if t["readable"] is not True)
    # No number to read and not JSON: listed as not checked, not as unreadable.
    assert not_read == ["/test/std_msgs/empty", "/test/std_msgs/string"]
    assert {topics[t]["readable"] for t in not_read} == {None}


@needs_realdata
def test_real_kuka_csv_with_its_recipe() -> None:
    csv = REALDATA / "csv" / "kuka_iiwa_tag_multimodal.csv"
    data = _json(str(csv), "--recipe", str(REPO / "datasets" / "kuka_iiwa.yaml"))
    assert data["format"] == "csv" and data["duration_s"] == pytest.approx(30.1, abs=0.05)
    topics = {t["topic"]: t for t in data["topics"]}
    fz = topics[".CartesianWrench.wrench.force.z"]
    assert fz["readable"] is True and fz["messages"] == 3012 and fz["channels"] == ["force"]
    assert fz["stamp"].startswith("secs+nsecs:.CartesianWrench.header.stamp.secs")
    assert topics["time"]["readable"] is False  # "2018/01/25/10:47:34.471524" is text


@needs_realdata
def test_real_empty_bag_is_an_error() -> None:
    empty = REALDATA / "ros1" / "empty-file.bag"
    code, out = _info(str(empty))
    assert code == 1 and out.strip() == f"error: empty file (0 bytes): {empty}"


def test_recipe_topics_a_log_lacks(tmp_path: Path) -> None:
    # A simulated normal episode (sim_collect, no events) read with sim.yaml: no events topic
    # is fine (all normal); a turtlesim bag has none of the recipe's topics.
    from sim_collect.collect import EpisodeJob, collect

    collect([EpisodeJob("flat", 0, 1.0)], tmp_path / "ep")
    data = _json(
        str(tmp_path / "ep" / "flat_s0.mcap"), "--recipe", str(REPO / "datasets" / "sim.yaml")
    )
    topics = {t["topic"]: t for t in data["topics"]}
    assert all(topics[t]["readable"] for t in (WRENCH_TOPIC, TWIST_TOPIC, POSE_TOPIC))
    assert topics[WRENCH_TOPIC]["stamp"] == "header" and topics[WRENCH_TOPIC]["messages"] == 1000
    assert topics[EVENTS_TOPIC]["readable"] is None and topics[EVENTS_TOPIC]["messages"] == 0
    assert topics[EVENTS_TOPIC]["reason"] == (
        f"topic {EVENTS_TOPIC} not in flat_s0.mcap: no events, all samples normal"
    )


@needs_realdata
def test_real_bag_lacks_the_recipe_topics() -> None:
    data = _json(
        str(REALDATA / "ros1" / "example.bag"), "--recipe", str(REPO / "datasets" / "sim.yaml")
    )
    wrench = {t["topic"]: t for t in data["topics"]}[WRENCH_TOPIC]
    assert wrench["readable"] is False and wrench["channels"] == ["force", "torque"]
    assert wrench["reason"].startswith(
        f"topic {WRENCH_TOPIC} not found in example.bag (have: /rosout,"
    )
