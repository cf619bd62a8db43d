"""Ingest: every log format gives the same canonical episode; resampling, frames, validation."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml

from pipeline.canonical import CANONICAL_KEY, is_canonical, read_canonical, write_canonical
from pipeline.episode import EpisodeLog, Event
from pipeline.errors import PipelineError, ReaderError, RecipeError, SchemaError
from pipeline.frames import quat_from_euler_xyz, quat_to_matrix
from pipeline.ingest import ingest_file, ingest_to_canonical, read_episode
from pipeline.recipe import Recipe, load_recipe
from pipeline.schema import FORCE_NAMES, VELOCITY_NAMES
from tests.synthetic import writers
from tests.synthetic.generator import Anomaly, make_episode, true_force

ROOT = Path(__file__).resolve().parents[2]
T0 = 1_700_000_000_000_000_000
MS = 1_000_000


@pytest.fixture(scope="module")
def episode() -> EpisodeLog:
    """3 s at 1 kHz with a force step; tool yawed by 90 degrees so world != tool."""
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    return make_episode(
        7, 3.0, anomalies=[Anomaly("force_step", 1.2, 0.8)], pose_start=(0.5, 0.0, 0.1, c, 0, 0, s)
    )


@pytest.fixture(scope="module")
def sim_recipe() -> Recipe:
    """sim.yaml for any format; without the controller-state extras (JSON in MCAP only)."""
    recipe = load_recipe(ROOT / "datasets" / "sim.yaml")
    return dataclasses.replace(recipe, format="auto", extras={})


def table_recipe(folder: Path, **patch: Any) -> Recipe:
    """A recipe for flat tables (t_ns, force.*, lin_vel.*, ang_vel.*, label)."""

    def ch(prefix: str) -> dict[str, Any]:
        return {
            "topic": "",
            "fields": [f"{prefix}.{a}" for a in "xyz"],
            "stamp": {"column": "t_ns"},
        }

    data: dict[str, Any] = {
        "name": "table",
        "sources": ["*.csv"],
        "rate_hz": 100,
        "channels": {"force": ch("force"), "lin_vel": ch("lin_vel"), "ang_vel": ch("ang_vel")},
        "events": {"label_column": "label"},
        **patch,
    }
    path = folder / f"recipe-{abs(hash(json.dumps(data, sort_keys=True)))}.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_recipe(path)


def write_table(path: Path, t_ns: np.ndarray, columns: dict[str, np.ndarray]) -> Path:
    frame = pd.DataFrame({"t_ns": t_ns, **columns})
    frame.to_csv(path, index=False, float_format="%.17g")
    return path


def smooth_table(
    n: int = 2000, rate_hz: float = 1000.0
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """n samples of slow sines on every channel, stamps at rate_hz."""
    t = T0 + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    ts = (t - T0) / 1e9
    cols = {
        name: np.sin(2 * np.pi * 0.5 * ts + j)
        for j, name in enumerate(FORCE_NAMES + VELOCITY_NAMES)
    }
    cols["label"] = np.zeros(n)
    return t, cols


# ---- every format, one canonical episode -----------------------------------------------------


FORMATS = {
    "mcap_ros2": lambda d, ep: writers.write_mcap_ros2(d / "ep.mcap", ep),
    "mcap_ros1": lambda d, ep: writers.write_mcap_ros1(d / "ep.mcap", ep),
    "mcap_json": lambda d, ep: writers.write_mcap_json(d / "ep.mcap", ep),
    "ros1_lz4": lambda d, ep: writers.write_rosbag1(d / "ep.bag", ep, compression="lz4"),
    "ros2_sqlite3": lambda d, ep: writers.write_rosbag2(d / "ep_bag", ep),
    "ros2_mcap": lambda d, ep: writers.write_rosbag2(d / "ep_bag", ep, storage="mcap"),
}


@pytest.fixture(scope="module")
def reference(
    episode: EpisodeLog, sim_recipe: Recipe, tmp_path_factory: pytest.TempPathFactory
) -> EpisodeLog:
    path = writers.write_mcap_ros2(tmp_path_factory.mktemp("ref") / "ep.mcap", episode)
    (seg,) = ingest_file(path, sim_recipe).segments
    return seg


def assert_same_episode(a: EpisodeLog, b: EpisodeLog, tol: float = 1e-9) -> None:
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    assert set(a.columns) == set(b.columns)
    for name in a.columns:
        np.testing.assert_allclose(a.columns[name], b.columns[name], atol=tol, err_msg=name)


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_message_formats_give_the_same_canonical_episode(
    fmt: str, episode: EpisodeLog, sim_recipe: Recipe, reference: EpisodeLog, tmp_path: Path
) -> None:
    path = FORMATS[fmt](tmp_path, episode)
    result = ingest_file(path, sim_recipe)
    (seg,) = result.segments
    assert_same_episode(seg, reference)
    assert seg.events == episode.events
    np.testing.assert_array_equal(seg.labels(), reference.labels())
    assert result.quality["totals"]["duplicates_dropped"] == 0


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_tables_give_the_same_canonical_episode(
    suffix: str, episode: EpisodeLog, reference: EpisodeLog, tmp_path: Path
) -> None:
    write = writers.write_csv if suffix == ".csv" else writers.write_parquet
    path = write(tmp_path / f"ep{suffix}", episode)
    recipe = table_recipe(tmp_path, sources=[f"*{suffix}"])
    (seg,) = ingest_file(path, recipe).segments
    ref_cols = {k: v for k, v in reference.columns.items() if k in seg.columns}
    assert_same_episode(seg, dataclasses.replace(reference, columns=ref_cols))
    (ev,) = episode.events  # label runs become "abnormal" events with the same bounds
    assert seg.events == [Event("abnormal", ev.start_ns, ev.end_ns)]
    np.testing.assert_array_equal(seg.labels(), reference.labels())


def test_canonical_episode_matches_the_source_signals(
    episode: EpisodeLog, reference: EpisodeLog
) -> None:
    t0 = int(episode.t_ns[0])
    # grid at 100 Hz over the whole 1 kHz episode, absolute multiples of 10 ms
    assert reference.t_ns[0] == t0 and reference.t_ns[-1] == int(episode.t_ns[-1]) - 9 * MS
    assert np.all(np.diff(reference.t_ns) == 10 * MS)
    assert reference.metadata["scenario"] == "synthetic" and reference.metadata["seed"] == 7
    rel = (reference.t_ns - t0).astype(float)
    src = (episode.t_ns - t0).astype(float)
    for name in (*VELOCITY_NAMES, "pos.x", "quat.w", "quat.z"):  # smooth: within 1 % of std
        truth = np.interp(rel, src, episode.columns[name])
        err = np.abs(reference.columns[name] - truth)[5:-5].max()
        assert err < 0.01 * np.std(episode.columns[name]), name


def test_anti_aliasing_removes_sensor_noise_before_decimation(
    episode: EpisodeLog, sim_recipe: Recipe, reference: EpisodeLog, tmp_path: Path
) -> None:
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)
    plain = dataclasses.replace(
        sim_recipe, anti_alias=dataclasses.replace(sim_recipe.anti_alias, min_ratio=1e6)
    )  # interpolation only
    (raw,) = ingest_file(path, plain).segments
    t0 = int(episode.t_ns[0])
    vel = np.stack(
        [
            np.interp(
                (reference.t_ns - t0).astype(float),
                (episode.t_ns - t0).astype(float),
                episode.columns[n],
            )
            for n in VELOCITY_NAMES
        ],
        axis=1,
    )
    normal = reference.labels() == 0
    truth = true_force(vel)[:, 0]  # force.x has no injected anomaly; noise std 0.2 N
    rms_filtered = np.sqrt(np.mean((reference.columns["force.x"] - truth)[normal][5:-5] ** 2))
    rms_plain = np.sqrt(np.mean((raw.columns["force.x"] - truth)[normal][5:-5] ** 2))
    assert rms_plain > 0.15  # white noise aliased into the 0-50 Hz band
    assert rms_filtered < 0.6 * rms_plain


def test_decimation_filter_keeps_the_band_and_removes_an_alias(tmp_path: Path) -> None:
    n = 4000
    t = T0 + np.arange(n, dtype=np.int64) * MS
    ts = np.arange(n) / 1000.0
    slow = np.sin(2 * np.pi * 2.0 * ts)
    cols = {name: slow.copy() for name in FORCE_NAMES + VELOCITY_NAMES}
    cols["force.y"] = slow + np.sin(2 * np.pi * 130.0 * ts)  # aliases to 30 Hz at 100 Hz
    cols["label"] = np.zeros(n)
    path = write_table(tmp_path / "tone.csv", t, cols)
    (seg,) = ingest_file(path, table_recipe(tmp_path)).segments
    ref = np.sin(2 * np.pi * 2.0 * (seg.t_ns - T0) / 1e9)
    inner = slice(20, -20)
    assert np.abs(seg.columns["force.x"] - ref)[inner].max() < 2e-3  # pass band kept
    assert np.abs(seg.columns["force.y"] - ref)[inner].max() < 2e-3  # 130 Hz: > 50 dB down


def test_streaming_chunk_size_does_not_change_the_result(
    episode: EpisodeLog, sim_recipe: Recipe, reference: EpisodeLog, tmp_path: Path
) -> None:
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)
    (seg,) = ingest_file(path, sim_recipe, chunk_size=97).segments
    assert_same_episode(seg, reference, tol=1e-12)


def test_log_time_stamps_give_the_same_episode_when_they_equal_the_headers(
    episode: EpisodeLog, sim_recipe: Recipe, reference: EpisodeLog, tmp_path: Path
) -> None:
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)  # log_time = header stamp
    (seg,) = ingest_file(path, dataclasses.replace(sim_recipe, stamp="log")).segments
    assert_same_episode(seg, reference, tol=0.0)
    with pytest.raises(RecipeError, match=r"channels\.force\.stamp: a table channel"):
        table_recipe(tmp_path, channels={"force": {"fields": list(FORCE_NAMES), "stamp": "log"}})


def test_controller_state_extras_are_resampled_mode_held(
    episode: EpisodeLog, tmp_path: Path
) -> None:
    mode = np.zeros(len(episode))
    mode[1234:2100] = 1.0  # adaptive for a while
    stiffness = np.linspace(1.0, 0.2, len(episode))
    cols = {**episode.columns, "mode": mode, "stiffness_scale": stiffness}
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", dataclasses.replace(episode, columns=cols))
    (seg,) = ingest_file(path, load_recipe(ROOT / "datasets" / "sim.yaml")).segments
    t0 = int(episode.t_ns[0])
    expected_mode = ((seg.t_ns >= t0 + 1234 * MS) & (seg.t_ns < t0 + 2100 * MS)).astype(float)
    np.testing.assert_array_equal(seg.columns["mode"], expected_mode)  # codes, never blends
    truth = np.interp(seg.t_ns - t0, episode.t_ns - t0, stiffness)
    np.testing.assert_allclose(seg.columns["stiffness_scale"], truth, atol=1e-6)
    np.testing.assert_allclose(seg.columns["target_force.z"], 10.0)


def test_rate_override_gives_another_grid(
    episode: EpisodeLog, sim_recipe: Recipe, tmp_path: Path
) -> None:
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)
    seg = read_episode(path, sim_recipe, rate_hz=50.0)
    assert np.all(np.diff(seg.t_ns) == 20 * MS) and seg.metadata["rate_hz"] == 50.0
    assert seg.events == episode.events


# ---- frames ----------------------------------------------------------------------------------


def test_velocity_from_pose_matches_the_twist(
    episode: EpisodeLog, sim_recipe: Recipe, reference: EpisodeLog, tmp_path: Path
) -> None:
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)
    channels = {k: v for k, v in sim_recipe.channels.items() if k not in ("lin_vel", "ang_vel")}
    recipe = dataclasses.replace(
        sim_recipe,
        channels=channels,
        velocity=dataclasses.replace(sim_recipe.velocity, source="pose"),
    )
    (seg,) = ingest_file(path, recipe).segments
    for name in VELOCITY_NAMES:
        err = np.abs(seg.columns[name] - reference.columns[name])[5:-5]
        assert err.max() < 0.02 * np.ptp(reference.columns[name]), name


def test_world_twist_and_force_are_rotated_into_the_tool_frame(
    episode: EpisodeLog, sim_recipe: Recipe, reference: EpisodeLog, tmp_path: Path
) -> None:
    q = episode.stack(["quat.w", "quat.x", "quat.y", "quat.z"])
    R = quat_to_matrix(q)
    world = dict(episode.columns)
    for names in (
        ("lin_vel.x", "lin_vel.y", "lin_vel.z"),
        ("ang_vel.x", "ang_vel.y", "ang_vel.z"),
        FORCE_NAMES,
    ):
        v = np.einsum("nij,nj->ni", R, episode.stack(list(names)))
        for j, name in enumerate(names):
            world[name] = v[:, j]
    path = writers.write_mcap_ros2(
        tmp_path / "world.mcap", dataclasses.replace(episode, columns=world)
    )
    channels = {
        k: (dataclasses.replace(v, frame="world") if k in ("lin_vel", "ang_vel", "force") else v)
        for k, v in sim_recipe.channels.items()
    }
    (seg,) = ingest_file(path, dataclasses.replace(sim_recipe, channels=channels)).segments
    for name in (*VELOCITY_NAMES, *FORCE_NAMES):
        scale = np.ptp(reference.columns[name])
        assert np.abs(seg.columns[name] - reference.columns[name]).max() < 1e-3 * scale, name
    assert np.abs(world["lin_vel.x"] - episode.columns["lin_vel.x"]).max() > 0.01  # rotated


def test_euler_wrap_and_quaternion_sign_flips_give_a_smooth_angular_velocity(
    tmp_path: Path,
) -> None:
    n, omega = 3000, 1.5  # 3 s at 1 kHz, yaw rate 1.5 rad/s through +-pi
    t = T0 + np.arange(n, dtype=np.int64) * MS
    yaw = np.pi - 1.0 + omega * np.arange(n) / 1000.0
    wrapped = (yaw + np.pi) % (2 * np.pi) - np.pi
    rpy = np.stack([np.zeros(n), np.zeros(n), wrapped], axis=1)
    q = quat_from_euler_xyz(rpy)
    q[::7] *= -1.0  # q and -q are the same rotation
    cols: dict[str, np.ndarray] = {f: np.full(n, 1.0) for f in FORCE_NAMES}
    cols.update(
        {
            "pos.x": np.zeros(n),
            "pos.y": np.zeros(n),
            "pos.z": np.zeros(n),
            "roll": rpy[:, 0],
            "pitch": rpy[:, 1],
            "yaw": rpy[:, 2],
            "qw": q[:, 0],
            "qx": q[:, 1],
            "qy": q[:, 2],
            "qz": q[:, 3],
            "label": np.zeros(n),
        }
    )
    path = write_table(tmp_path / "spin.csv", t, cols)
    stamp = {"column": "t_ns"}
    base = {
        "force": {"topic": "", "fields": list(FORCE_NAMES), "stamp": stamp},
        "position": {"topic": "", "fields": ["pos.x", "pos.y", "pos.z"], "stamp": stamp},
    }
    for orientation in (
        {"kind": "euler_xyz", "fields": ["roll", "pitch", "yaw"]},
        {"kind": "quat_wxyz", "fields": ["qw", "qx", "qy", "qz"]},
    ):
        recipe = table_recipe(
            tmp_path,
            channels={**base, "orientation": {"topic": "", "stamp": stamp, **orientation}},
            quality={"allow_constant": ["force"]},  # a constant force: only the pose matters
        )
        (seg,) = ingest_file(path, recipe).segments
        np.testing.assert_allclose(seg.columns["ang_vel.z"], omega, atol=1e-3)
        np.testing.assert_allclose(seg.columns["ang_vel.x"], 0.0, atol=1e-9)
        np.testing.assert_allclose(seg.columns["lin_vel.x"], 0.0, atol=1e-9)


# ---- validation ------------------------------------------------------------------------------


def test_non_finite_values_are_errors_naming_file_topic_and_field(tmp_path: Path) -> None:
    t, cols = smooth_table()
    for bad, text in ((np.nan, "nan"), (np.inf, "inf")):
        cols_bad = {k: v.copy() for k, v in cols.items()}
        cols_bad["lin_vel.y"][1234] = bad
        path = write_table(tmp_path / "bad.csv", t, cols_bad)
        with pytest.raises(SchemaError) as err:
            ingest_file(path, table_recipe(tmp_path))
        assert str(err.value) == (
            f"{path}: topic (table) field lin_vel.y: non-finite value {text} at t={int(t[1234])} ns"
        )


def test_a_non_finite_label_is_an_error_naming_file_and_column(tmp_path: Path) -> None:
    t, cols = smooth_table(1000)
    cols["label"][500] = np.nan
    path = write_table(tmp_path / "nan_label.csv", t, cols)
    with pytest.raises(SchemaError) as err:
        ingest_file(path, table_recipe(tmp_path))
    assert str(err.value) == f"{path}: column label: non-finite label nan at t={t[500]} ns"


def test_an_event_ending_before_it_starts_is_an_error(
    episode: EpisodeLog, sim_recipe: Recipe, tmp_path: Path
) -> None:
    (ev,) = episode.events
    bad = dataclasses.replace(episode, events=[Event(ev.kind, ev.end_ns, ev.start_ns)])
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", bad)
    with pytest.raises(SchemaError) as err:
        ingest_file(path, sim_recipe)
    assert str(err.value) == (
        f"{path}: topic /scenario/events message 0: end_ns {ev.start_ns} is before "
        f"start_ns {ev.end_ns}"
    )


def test_duplicate_stamps_are_dropped_and_counted_or_errors(tmp_path: Path) -> None:
    t, cols = smooth_table()
    t_dup = t.copy()
    t_dup[501] = t_dup[500]
    path = write_table(tmp_path / "dup.csv", t_dup, cols)
    result = ingest_file(path, table_recipe(tmp_path))
    assert result.quality["totals"]["duplicates_dropped"] == 1
    assert len(result.segments) == 1
    strict = table_recipe(tmp_path, quality={"duplicates": "error"})
    with pytest.raises(SchemaError) as err:
        ingest_file(path, strict)
    assert str(err.value) == (
        f"{path}: topic (table): duplicate stamp {int(t[500])} ns "
        "(set quality.duplicates: drop to drop them)"
    )


def test_stamps_going_back_are_errors_or_reordered_and_counted(tmp_path: Path) -> None:
    t, cols = smooth_table()
    clean = ingest_file(write_table(tmp_path / "clean.csv", t, cols), table_recipe(tmp_path))
    swapped = t.copy()
    swapped[[700, 701]] = swapped[[701, 700]]
    order = np.arange(len(t))
    order[[700, 701]] = order[[701, 700]]
    path = write_table(tmp_path / "swap.csv", swapped, {k: v[order] for k, v in cols.items()})
    with pytest.raises(SchemaError) as err:
        ingest_file(path, table_recipe(tmp_path))
    assert str(err.value) == (
        f"{path}: topic (table): stamps go back (set quality.out_of_order: "
        f"reorder to sort them): {int(t[701])} -> {int(t[700])} ns"
    )
    result = ingest_file(path, table_recipe(tmp_path, quality={"out_of_order": "reorder"}))
    assert result.quality["totals"]["reordered"] == 2
    assert_same_episode(result.segments[0], clean.segments[0], tol=1e-12)


def test_a_gap_longer_than_the_tolerance_splits_the_episode(tmp_path: Path) -> None:
    t, cols = smooth_table(3000)
    keep = (np.arange(3000) < 1200) | (np.arange(3000) >= 1400)  # 200 ms hole
    path = write_table(tmp_path / "gap.csv", t[keep], {k: v[keep] for k, v in cols.items()})
    recipe = table_recipe(tmp_path)
    result = ingest_file(path, recipe)
    assert result.quality["totals"]["gaps_split"] == 1
    assert result.quality["totals"]["longest_gap_s"] == pytest.approx(0.201)
    first, second = result.segments
    assert first.t_ns[-1] <= t[1199] and second.t_ns[0] >= t[1400]
    assert [s.metadata["name"] for s in result.segments] == ["gap#0", "gap#1"]
    with pytest.raises(
        PipelineError,
        match=r"gaps split the episode into 2 segments "
        r"\(longest gap 0\.201 s > tolerance 0\.05 s\)",
    ):
        read_episode(path, recipe)
    loose = table_recipe(tmp_path, quality={"gap_tolerance_s": 0.5})
    assert len(ingest_file(path, loose).segments) == 1


def test_a_gap_shorter_than_the_grid_period_still_splits(tmp_path: Path) -> None:
    t, cols = smooth_table(3000)
    # Last sample 1.201 s (grid index 120), next 1.209 s (grid index 121): an 8 ms hole.
    keep = (np.arange(3000) <= 1201) | (np.arange(3000) >= 1209)
    path = write_table(tmp_path / "gap.csv", t[keep], {k: v[keep] for k, v in cols.items()})
    result = ingest_file(path, table_recipe(tmp_path, quality={"gap_tolerance_s": 0.005}))
    assert result.quality["totals"]["gaps_split"] == 1
    first, second = result.segments
    assert first.t_ns[-1] <= t[1201] and second.t_ns[0] >= t[1209]
    assert second.t_ns[0] - first.t_ns[-1] >= 2 * 10 * MS  # never one run across the gap


def test_short_pieces_are_dropped_and_counted(tmp_path: Path) -> None:
    t, cols = smooth_table(3000)
    keep = (np.arange(3000) < 300) | (np.arange(3000) >= 500)  # 0.3 s piece, then 2.5 s
    cols["label"][100:150] = 1.0  # an event inside the short piece: counted, not lost silently
    cols["label"][1000:1100] = 1.0  # and one inside the kept segment
    path = write_table(tmp_path / "short.csv", t[keep], {k: v[keep] for k, v in cols.items()})
    result = ingest_file(path, table_recipe(tmp_path))
    assert len(result.segments) == 1
    assert result.quality["short_segments_dropped"] == 1
    assert result.quality["short_segment_samples_dropped"] == 30
    assert result.quality["events"] == 2 and result.quality["events_outside_segments"] == 1
    assert [e.kind for e in result.segments[0].events] == ["abnormal"]
    (topic,) = result.quality["topics"].values()
    assert topic["grid_samples"] == 30 + len(result.segments[0])
    t2, cols2 = smooth_table(300)
    tiny = write_table(tmp_path / "tiny.csv", t2, cols2)
    with pytest.raises(SchemaError) as err:
        ingest_file(tiny, table_recipe(tmp_path))
    assert str(err.value) == f"{tiny}: no segment of at least 50 samples at 100 Hz (longest 30)"


def test_rates_far_from_the_recipe_are_errors(tmp_path: Path) -> None:
    t, cols = smooth_table(200, rate_hz=50.0)
    path = write_table(tmp_path / "slow.csv", t, cols)
    with pytest.raises(SchemaError) as err:
        ingest_file(path, table_recipe(tmp_path))
    assert str(err.value) == (
        f"{path}: topic (table): rate 50.0 Hz is far below the dataset rate 100 Hz (tolerance 25%)"
    )
    t, cols = smooth_table()
    path = write_table(tmp_path / "fast.csv", t, cols)
    recipe = table_recipe(tmp_path)
    channels = {k: dataclasses.replace(v, rate_hz=500.0) for k, v in recipe.channels.items()}
    with pytest.raises(SchemaError) as err:
        ingest_file(path, dataclasses.replace(recipe, channels=channels))
    assert str(err.value) == (
        f"{path}: topic (table): rate 1000.0 Hz is far from the recipe's 500 Hz (tolerance 25%)"
    )


def test_missing_topic_field_empty_and_truncated_files(
    episode: EpisodeLog, sim_recipe: Recipe, tmp_path: Path
) -> None:
    path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)
    channels = dict(sim_recipe.channels)
    channels["force"] = dataclasses.replace(channels["force"], topic="/ft_sensor/wrnch")
    with pytest.raises(ReaderError, match=r"topic /ft_sensor/wrnch not found in ep\.mcap"):
        ingest_file(path, dataclasses.replace(sim_recipe, channels=channels))
    channels["force"] = dataclasses.replace(
        sim_recipe.channels["force"], fields=("wrench.force.x", "wrench.force.y", "wrench.forc.z")
    )
    with pytest.raises(ReaderError, match=r"field wrench\.forc\.z not found"):
        ingest_file(path, dataclasses.replace(sim_recipe, channels=channels))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ReaderError, match=r"empty file \(0 bytes\)"):
        ingest_file(empty, sim_recipe)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ReaderError, match="truncated or damaged file"):
        ingest_file(cut, sim_recipe)
    with pytest.raises(ReaderError) as err:
        ingest_file(tmp_path / "absent.mcap", sim_recipe)
    assert str(err.value) == f"{tmp_path / 'absent.mcap'}: file not found"
    csv = writers.write_csv(tmp_path / "ep.csv", episode)
    with pytest.raises(ReaderError) as err:
        ingest_file(csv, dataclasses.replace(sim_recipe, format="mcap"))
    assert str(err.value) == f"{csv}: recipe sim.yaml expects format mcap, the file looks like csv"


# ---- canonical Parquet -----------------------------------------------------------------------


def test_canonical_parquet_round_trip_with_schema_metadata(
    reference: EpisodeLog, tmp_path: Path
) -> None:
    import pyarrow.parquet as pq  # type: ignore[import-untyped]

    path = write_canonical(tmp_path / "ep.parquet", reference)
    back = read_canonical(path)
    assert_same_episode(back, reference, tol=0.0)
    assert back.events == reference.events and back.metadata == reference.metadata
    meta = json.loads(pq.read_schema(path).metadata[CANONICAL_KEY])
    assert meta["sha256"] == reference.metadata["sha256"] and len(meta["sha256"]) == 64
    assert meta["source"].endswith("ep.mcap") and meta["rate_hz"] == 100.0
    assert meta["frames"]["force.x"] == "tool" and meta["frames"]["pos.x"] == "world"
    assert meta["units"]["lin_vel.x"] == "m/s" and meta["recipe_hash"]
    assert is_canonical(path)
    assert read_episode(path, "unused.yaml").events == reference.events
    table = pq.read_table(path)
    assert table.column("label").to_pylist() == reference.labels().tolist()
    assert [n for n in tmp_path.iterdir() if n.name.startswith(".")] == []  # no temp left


def test_a_source_parquet_is_not_canonical(episode: EpisodeLog, tmp_path: Path) -> None:
    path = writers.write_parquet(tmp_path / "src.parquet", episode)
    assert not is_canonical(path)
    with pytest.raises(SchemaError, match="not a canonical episode"):
        read_canonical(path)


def test_numpy_filter_design_and_savgol_match_scipy() -> None:
    from scipy.signal import firwin, kaiserord, savgol_filter

    from pipeline.align import design_anti_alias
    from pipeline.frames import savgol_derivative
    from pipeline.recipe import AntiAliasSpec

    spec = AntiAliasSpec()
    for source_hz in (1000.0, 500.0, 125.0):
        taps = design_anti_alias(source_hz, 100.0, dataclasses.replace(spec, min_ratio=1.1))
        assert taps is not None
        numtaps, beta = kaiserord(spec.attenuation_db, spec.transition * 50.0 / (source_hz / 2))
        ref = firwin(numtaps | 1, spec.cutoff * 50.0, window=("kaiser", beta), fs=source_hz)
        np.testing.assert_allclose(taps, ref, atol=1e-15)
    assert design_anti_alias(120.0, 100.0, spec) is None  # not fast enough to need a filter
    x = np.cumsum(np.random.default_rng(0).normal(size=(300, 4)), axis=0)
    for window, order in ((9, 2), (11, 3), (5, 1)):
        ref = savgol_filter(x, window, order, deriv=1, delta=0.01, axis=0, mode="interp")
        np.testing.assert_allclose(savgol_derivative(x, window, order, 0.01), ref, atol=1e-9)


REALDATA = ROOT.parent / "shared" / "realdata"


@pytest.mark.realdata
@pytest.mark.skipif(not REALDATA.is_dir(), reason=f"{REALDATA} is absent")
def test_real_bags_give_clear_errors(sim_recipe: Recipe) -> None:
    ch = sim_recipe.channels
    recipe = dataclasses.replace(
        sim_recipe,
        events=None,
        channels={
            "force": dataclasses.replace(ch["force"], topic="/test/geometry_msgs/wrench_stamped"),
            "lin_vel": dataclasses.replace(
                ch["lin_vel"], topic="/test/geometry_msgs/twist_stamped"
            ),
            "ang_vel": dataclasses.replace(
                ch["ang_vel"], topic="/test/geometry_msgs/twist_stamped"
            ),
        },
    )
    for bag in ("test_bag_mcap", "test_bag_sqlite3"):  # 2 messages per topic, far apart
        path = REALDATA / "ros2" / bag
        with pytest.raises(SchemaError) as err:
            ingest_file(path, recipe)
        assert str(err.value) == (
            f"{path}: topic /test/geometry_msgs/wrench_stamped: too few "
            "samples to measure a rate (2 kept, 1 gaps split)"
        )
    with pytest.raises(ReaderError) as no_messages:
        ingest_file(REALDATA / "ros1" / "no-messages.bag", recipe)
    assert str(no_messages.value) == (
        f"{REALDATA / 'ros1' / 'no-messages.bag'}: topic /test/geometry_msgs/wrench_stamped "
        "not found in no-messages.bag (have: no topics)"
    )
    with pytest.raises(ReaderError, match=r"empty file \(0 bytes\): .*empty-file\.bag"):
        ingest_file(REALDATA / "ros1" / "empty-file.bag", recipe)


# ---- streamed ingest (spilled streams, segments written in blocks) ---------------------------


def _pose_recipe(recipe: Recipe) -> Recipe:
    channels = {k: v for k, v in recipe.channels.items() if k not in ("lin_vel", "ang_vel")}
    velocity = dataclasses.replace(recipe.velocity, source="pose")
    return dataclasses.replace(recipe, channels=channels, velocity=velocity)


def _world_recipe(recipe: Recipe) -> Recipe:
    channels = {
        k: (dataclasses.replace(v, frame="world") if k in ("lin_vel", "ang_vel", "force") else v)
        for k, v in recipe.channels.items()
    }
    return dataclasses.replace(recipe, channels=channels)


@pytest.mark.parametrize("case", ["twist", "pose_velocity", "world_frame", "gap_table"])
def test_streamed_ingest_writes_the_same_canonical_episodes(
    case: str, episode: EpisodeLog, sim_recipe: Recipe, tmp_path: Path
) -> None:
    if case == "gap_table":
        t, cols = smooth_table(3000)
        cols["label"][1500:1700] = 1.0
        keep = (np.arange(3000) < 1200) | (np.arange(3000) >= 1400)  # 200 ms hole: 2 segments
        path = write_table(tmp_path / "gap.csv", t[keep], {k: v[keep] for k, v in cols.items()})
        recipe = table_recipe(tmp_path)
    else:
        path = writers.write_mcap_ros2(tmp_path / "ep.mcap", episode)
        patch = {"twist": lambda r: r, "pose_velocity": _pose_recipe, "world_frame": _world_recipe}
        recipe = patch[case](sim_recipe)
    whole = ingest_file(path, recipe)
    out = tmp_path / "out"
    streamed = ingest_to_canonical(path, recipe, out, block_rows=37)  # blocks cut everywhere
    assert streamed.segments == [] and streamed.quality == whole.quality
    assert sorted(p.name for p in out.iterdir()) == [p.name for p in streamed.files]  # no spill
    assert len(streamed.files) == len(whole.segments) == (2 if case == "gap_table" else 1)
    for file, seg in zip(streamed.files, whole.segments, strict=True):
        back = read_canonical(file)
        np.testing.assert_array_equal(back.t_ns, seg.t_ns)
        assert set(back.columns) == set(seg.columns)
        for name in seg.columns:  # within rounding of the block-wise Savitzky-Golay sums
            np.testing.assert_allclose(back.columns[name], seg.columns[name], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(back.labels(), seg.labels())
        assert back.events == seg.events and back.metadata == seg.metadata
    assert any(len(s.events) for s in whole.segments) or case == "gap_table"


def test_streamed_ingest_memory_does_not_grow_with_the_stream(tmp_path: Path) -> None:
    import tracemalloc

    recipe = table_recipe(tmp_path).with_rate(1000.0)  # no decimation: a long grid stream
    peaks: dict[tuple[str, int], int] = {}
    grid: dict[int, int] = {}
    for n in (10_000, 40_000):
        path = write_table(tmp_path / f"t{n}.csv", *smooth_table(n))
        ingest_to_canonical(path, recipe, tmp_path / f"warm{n}", block_rows=1000)  # imports
        for how in ("whole", "streamed"):
            tracemalloc.start()
            if how == "whole":
                result = ingest_file(path, recipe, chunk_size=2000)
            else:
                out = tmp_path / f"out{n}"
                result = ingest_to_canonical(path, recipe, out, chunk_size=2000, block_rows=1000)
            peaks[how, n] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        grid[n] = int(result.quality["grid_samples"])
    assert grid[40_000] - grid[10_000] > 29_000
    more_stream = (grid[40_000] - grid[10_000]) * 9 * 8  # bytes of float64 channels, 9 columns
    assert peaks["whole", 40_000] - peaks["whole", 10_000] > more_stream  # held: it can fail
    assert peaks["streamed", 40_000] - peaks["streamed", 10_000] < 0.1 * more_stream


def test_a_spilled_grid_store_keeps_runs_and_reads_ranges_back(tmp_path: Path) -> None:
    from pipeline.align import GridStore, intersect_runs

    rng = np.random.default_rng(0)
    spilled, kept = GridStore(3, tmp_path / "s.f64"), GridStore(3)
    rows = rng.normal(size=(40, 3))
    for store in (spilled, kept):
        store.append(np.arange(100, 120), rows[:20])
        store.append(np.arange(122, 142), rows[20:])  # a hole at 120, 121: a second run
        store.close()
    assert spilled.runs == [[100, 20, 0], [122, 20, 20]]
    assert (tmp_path / "s.f64").stat().st_size == 40 * 3 * 8
    np.testing.assert_array_equal(spilled.take(125, 10), rows[23:33])
    np.testing.assert_array_equal(kept.take(125, 10), rows[23:33])
    with pytest.raises(ValueError, match="not one run"):
        spilled.take(115, 10)
    other = GridStore(1)
    other.append(np.arange(110, 130), np.zeros((20, 1)))
    assert intersect_runs([spilled, other]) == [(110, 120), (122, 130)]
