"""Simulated episodes on disk: MCAP read back with rosbags' AnyReader; collect and plot."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import NonSeekingReader
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from forcewatch.cli import build_app
from sim_collect.collect import EpisodeJob, collect
from sim_collect.errors import SimError
from sim_collect.mcap_writer import write_episode_mcap
from sim_collect.runner import run_episode


def _read(path: Path) -> tuple[dict[str, list[Any]], dict[str, str], dict[str, str]]:
    """Decoded messages per topic, type per topic, and the episode metadata record.

    Messages are read with rosbags' AnyReader, as a ROS 2 user would open the file (it refuses
    files with a channel that is not ROS 2); the JSON in the String topics is decoded by json.
    """
    by_topic: dict[str, list[Any]] = {}
    schemas: dict[str, str] = {}
    with AnyReader([path]) as reader:
        for conn in reader.connections:
            schemas[conn.topic] = conn.msgtype
        for conn, timestamp, raw in reader.messages(connections=reader.connections):
            decoded: Any = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype == "std_msgs/msg/String":
                decoded = json.loads(decoded.data)
            by_topic.setdefault(conn.topic, []).append((timestamp, decoded))
    with path.open("rb") as f:
        meta = {r.name: dict(r.metadata) for r in NonSeekingReader(f).iter_metadata()}
    return by_topic, schemas, meta["episode"]


def test_episode_mcap_has_types_rates_frames_and_events(tmp_path: Path) -> None:
    ep = run_episode("dragging", 2, 3.0, event_start_s=1.6, surface="flat")
    path = write_episode_mcap(tmp_path / "drag.mcap", ep)
    topics, schemas, meta = _read(path)
    assert schemas["/ft_sensor/wrench"] == "geometry_msgs/msg/WrenchStamped"
    assert schemas["/tcp/twist"] == "geometry_msgs/msg/TwistStamped"
    assert schemas["/tcp/pose"] == "geometry_msgs/msg/PoseStamped"
    assert schemas["/controller/state"] == schemas["/scenario/events"] == "std_msgs/msg/String"
    for topic, frame in (
        ("/ft_sensor/wrench", "tool"),
        ("/tcp/twist", "tool"),
        ("/tcp/pose", "world"),
    ):
        msgs = topics[topic]
        assert len(msgs) == 3000  # 1 kHz for 3 s
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in msgs])
        assert np.all(np.diff(stamps) == 1_000_000)
        assert {m.header.frame_id for _, m in msgs} == {frame}
    wrench = np.array(
        [
            [m.wrench.force.x, m.wrench.force.y, m.wrench.force.z]
            for _, m in topics["/ft_sensor/wrench"]
        ]
    )
    np.testing.assert_allclose(wrench[:, 2], ep.columns["force.z"])
    state = topics["/controller/state"]
    assert len(state) == 3000 and {"mode", "stiffness_scale", "target_force"} <= set(state[0][1])
    np.testing.assert_array_equal([m["t_ns"] for _, m in state], [t for t, _ in state])
    np.testing.assert_array_equal(
        [m["target_force"] for _, m in state], ep.columns["target_force.z"]
    )
    (ev,) = [m for _, m in topics["/scenario/events"]]
    assert ev["kind"] == "dragging" and ev["start_ns"] == ep.events[0].start_ns
    # The pull is still on at the end of 3 s: no released_ns is written.
    assert ev == ep.events[0].to_json() and "released_ns" not in ev
    assert meta["scenario"] == "dragging" and meta["surface"] == "flat"
    assert json.loads(meta["seed"]) == 2
    assert "gain_law" in json.loads(meta["gains"])
    assert "mujoco" in json.loads(meta["versions"])


def test_released_ns_survives_mcap_ingest_and_canonical_parquet(tmp_path: Path) -> None:
    """The physical end of a disturbance goes through every stage that carries events; an event
    without it (friction_change) stays without it."""
    from pipeline.canonical import read_canonical, write_canonical
    from pipeline.episode import Event
    from pipeline.ingest import read_episode

    ep = run_episode("collision", 2, 3.5, event_start_s=1.6, event_stay_s=1.2, surface="flat")
    (event,) = ep.events
    assert event.released_ns == round((1.6 + 1.2) * 1000) * 1_000_000
    ep.events.append(Event("friction_change", 3_000_000_000, 3_500_000_000))
    assert ep.events[1].to_json() == {
        "kind": "friction_change",
        "start_ns": 3_000_000_000,
        "end_ns": 3_500_000_000,
    }
    path = write_episode_mcap(tmp_path / "collision.mcap", ep)
    recipe = Path(__file__).resolve().parents[2] / "datasets" / "sim.yaml"
    ingested = read_episode(path, recipe)
    assert ingested.events == ep.events
    again = read_canonical(write_canonical(tmp_path / "collision.parquet", ingested))
    assert again.events == ep.events
    # Files written before released_ns existed read as None.
    assert Event.from_json({"kind": "x", "start_ns": 1, "end_ns": 2}).released_ns is None


def test_collect_verb_writes_episodes_and_manifest(tmp_path: Path) -> None:
    out = tmp_path / "episodes"
    res = CliRunner().invoke(
        build_app(),
        [
            "collect",
            "--scenario",
            "flat",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--duration",
            "1.0",
            "--jobs",
            "2",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    files = sorted(e["file"] for e in manifest["episodes"])
    assert files == ["flat_s5.mcap", "flat_s6.mcap"]
    assert sorted(p.name for p in out.iterdir()) == [*files, "manifest.json"]
    for entry in manifest["episodes"]:
        data = (out / entry["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry["sha256"]
        assert entry["scenario"] == "flat" and entry["samples"] == 1000
    # A new collection replaces the folder as a whole (no stale episodes stay behind).
    res = CliRunner().invoke(
        build_app(),
        [
            "collect",
            "--scenario",
            "slope",
            "--episodes",
            "1",
            "--duration",
            "1.0",
            "--jobs",
            "1",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "slope_s0.mcap"]
    # The plot verb draws an episode from its MCAP.
    png = tmp_path / "plot.png"
    res = CliRunner().invoke(build_app(), ["plot", str(out / "slope_s0.mcap"), "--out", str(png)])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_collect_verb_reports_bad_input_on_one_line(tmp_path: Path) -> None:
    app = build_app()
    res = CliRunner().invoke(app, ["collect", "--scenario", "mop", "--out", str(tmp_path / "x")])
    assert res.exit_code == 1
    assert res.output.strip().splitlines()[-1].startswith("error: scenario 'mop' is unknown")
    res = CliRunner().invoke(app, ["collect", "--out", str(tmp_path / "x")])
    assert res.exit_code == 1 and "exactly one of --scenario" in res.output
    res = CliRunner().invoke(
        app, ["plot", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "p.png")]
    )
    assert res.exit_code == 1 and res.output.startswith("error: file not found: ")


def test_collect_refuses_to_replace_a_foreign_folder(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(SimError, match=r"has no manifest\.json; refusing to replace it"):
        collect([EpisodeJob("flat", 0, 1.0)], out)
    assert (out / "notes.txt").read_text() == "keep me"
