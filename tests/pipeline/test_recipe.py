"""Dataset recipes: shipped recipes parse; bad keys and values are errors naming file and key."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from pipeline.errors import RecipeError
from pipeline.recipe import ColumnStamp, load_recipe

ROOT = Path(__file__).resolve().parents[2]
REALDATA = ROOT.parent / "shared" / "realdata"

CHANNELS: dict[str, dict[str, Any]] = {
    "force": {
        "topic": "/ft_sensor/wrench",
        "fields": ["wrench.force.x", "wrench.force.y", "wrench.force.z"],
    },
    "lin_vel": {
        "topic": "/tcp/twist",
        "fields": ["twist.linear.x", "twist.linear.y", "twist.linear.z"],
    },
    "ang_vel": {
        "topic": "/tcp/twist",
        "fields": ["twist.angular.x", "twist.angular.y", "twist.angular.z"],
    },
}
MINIMAL: dict[str, Any] = {"sources": ["*.mcap"], "channels": CHANNELS}


def write(tmp_path: Path, data: object, name: str = "r.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_sim_recipe_parses_with_its_settings() -> None:
    r = load_recipe(ROOT / "datasets" / "sim.yaml")
    assert r.name == "sim"
    assert r.rate_hz == 100.0 and r.window.L == 20 and r.window.stride == 1
    assert r.channels["force"].topic == "/ft_sensor/wrench"
    assert r.channels["orientation"].kind == "quat_xyzw"
    assert r.events is not None and r.events.topic == "/scenario/events"
    assert r.velocity_source() == "twist"
    assert r.period_ns == 10_000_000
    assert r.extras["mode"].kind == "hold" and r.extras["stiffness_scale"].kind == "linear"


def test_kuka_recipe_derives_velocity_from_table_pose() -> None:
    r = load_recipe(ROOT / "datasets" / "kuka_iiwa.yaml")
    assert r.velocity_source() == "pose"
    stamp = r.channels["force"].stamp
    assert isinstance(stamp, ColumnStamp)
    assert stamp.reader_arg() == (
        "secs+nsecs:.CartesianWrench.header.stamp.secs,.CartesianWrench.header.stamp.nsecs"
    )
    if REALDATA.is_dir():
        (src,) = r.resolve_sources(ROOT)
        assert src == (REALDATA / "csv" / "kuka_iiwa_tag_multimodal.csv").resolve()


def test_unknown_top_level_key_names_key_and_file(tmp_path: Path) -> None:
    path = write(tmp_path, {**MINIMAL, "ratehz": 100})
    with pytest.raises(RecipeError) as err:
        load_recipe(path)
    assert str(err.value) == (
        f"{path}: recipe: unknown key 'ratehz' (allowed: anti_alias, channels, command, "
        "description, events, extras, format, name, quality, rate_hz, sources, split, stamp, "
        "table, typestore, velocity, window)"
    )


def test_unknown_nested_key_names_its_path(tmp_path: Path) -> None:
    data = {**MINIMAL, "quality": {"gap_tolerance": 0.1}}
    path = write(tmp_path, data)
    with pytest.raises(RecipeError, match=r"r\.yaml: quality: unknown key 'gap_tolerance'"):
        load_recipe(path)
    data = {**MINIMAL, "channels": {**CHANNELS, "force": {**CHANNELS["force"], "frme": "tool"}}}
    with pytest.raises(RecipeError, match=r"channels\.force: unknown key 'frme'"):
        load_recipe(write(tmp_path, data))


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"rate_hz": "fast"}, "rate_hz: must be a number, got 'fast'"),
        ({"rate_hz": -5}, "rate_hz: must be > 0, got -5"),
        ({"window": {"L": 1}}, "window.L: must be >= 2, got 1"),
        ({"split": {"train": 0.5, "val": 0.1, "test": 0.1}}, "split: train + val + test must be 1"),
        ({"stamp": "receive"}, "stamp: must be one of header, log, got 'receive'"),
        (
            {"velocity": {"savgol_window": 9}},
            "velocity.savgol_window: is no longer read (it counted samples); give "
            "velocity.savgol_window_s in seconds instead (9 samples at 100 Hz = 0.09)",
        ),
        (
            {"velocity": {"savgol_window_s": 0.02, "savgol_order": 3}},
            "velocity.savgol_window_s: 0.02 s is 3 samples at 100 Hz; order 3 needs at least 4 "
            "(give at least 0.04 s)",
        ),
        ({"format": "hdf5"}, "format: must be one of auto, mcap, ros1, ros2, csv, parquet"),
        ({"sources": []}, "sources: must be a non-empty list of paths or globs"),
        ({"extras": {"label": {"field": "x"}}}, "extras: unknown key 'label'"),
        ({"extras": {"mode": {"topic": "/s"}}}, "extras.mode: missing key 'field'"),
    ],
)
def test_bad_values_are_errors(tmp_path: Path, patch: dict[str, object], message: str) -> None:
    path = write(tmp_path, {**MINIMAL, **patch})
    with pytest.raises(RecipeError) as err:
        load_recipe(path)
    assert str(err.value).startswith(f"{path}: {message}")


def test_channel_checks(tmp_path: Path) -> None:
    no_force = {**MINIMAL, "channels": {k: v for k, v in CHANNELS.items() if k != "force"}}
    with pytest.raises(RecipeError, match="channels: missing channel 'force'"):
        load_recipe(write(tmp_path, no_force))
    no_velocity = {**MINIMAL, "channels": {"force": CHANNELS["force"]}}
    with pytest.raises(RecipeError, match="no twist mapped and no pose to derive velocity"):
        load_recipe(write(tmp_path, no_velocity))
    two_fields = {
        **MINIMAL,
        "channels": {**CHANNELS, "force": {"topic": "/w", "fields": ["a", "b"]}},
    }
    with pytest.raises(RecipeError, match=r"channels\.force\.fields: needs 3 fields, got 2"):
        load_recipe(write(tmp_path, two_fields))
    world_no_pose = {
        **MINIMAL,
        "channels": {**CHANNELS, "force": {**CHANNELS["force"], "frame": "world"}},
    }
    with pytest.raises(RecipeError, match="is world but no pose is mapped"):
        load_recipe(write(tmp_path, world_no_pose))
    table_no_stamp = {
        **MINIMAL,
        "channels": {**CHANNELS, "force": {"topic": "", "fields": ["fx", "fy", "fz"]}},
    }
    with pytest.raises(RecipeError, match=r"channels\.force\.stamp: a table channel"):
        load_recipe(write(tmp_path, table_no_stamp))


def test_missing_empty_and_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(RecipeError, match="recipe file not found"):
        load_recipe(tmp_path / "absent.yaml")
    (tmp_path / "empty.yaml").write_text("# nothing\n")
    with pytest.raises(RecipeError, match="recipe is empty"):
        load_recipe(tmp_path / "empty.yaml")
    (tmp_path / "bad.yaml").write_text("sources: [a\nchannels: {\n")
    with pytest.raises(RecipeError, match=r"bad\.yaml: not valid YAML at line"):
        load_recipe(tmp_path / "bad.yaml")


def test_hash_ignores_layout_but_not_settings(tmp_path: Path) -> None:
    named = {**MINIMAL, "name": "x"}
    a = load_recipe(write(tmp_path, named, "a.yaml"))
    text = "# a comment\n" + yaml.safe_dump(dict(reversed(list(named.items()))))
    (tmp_path / "b.yaml").write_text(text)
    b = load_recipe(tmp_path / "b.yaml")
    assert a.hash == b.hash
    c = load_recipe(write(tmp_path, {**named, "rate_hz": 50}, "c.yaml"))
    assert c.hash != a.hash and c.ingest_hash != a.ingest_hash
    d = load_recipe(write(tmp_path, {**named, "split": {"seed": 3}}, "d.yaml"))
    assert d.hash != a.hash and d.ingest_hash == a.ingest_hash  # split edits keep the cache
    assert a.with_rate(50).ingest_hash == c.ingest_hash


def test_sources_resolve_relative_to_recipe_then_repo_root(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    (repo / "datasets").mkdir(parents=True)
    (repo / "pyproject.toml").write_text("")
    (repo / "build" / "ep").mkdir(parents=True)
    for name in ("b.mcap", "a.mcap"):
        (repo / "build" / "ep" / name).write_bytes(b"x")
    (repo / "datasets" / "local.mcap").write_bytes(b"x")
    path = write(repo / "datasets", {**MINIMAL, "sources": ["build/ep/*.mcap", "local.mcap"]})
    found = load_recipe(path).resolve_sources()
    assert [p.name for p in found] == ["a.mcap", "b.mcap", "local.mcap"]
    path = write(repo / "datasets", {**MINIMAL, "sources": ["build/none/*.mcap"]})
    with pytest.raises(RecipeError) as err:
        load_recipe(path).resolve_sources()
    assert str(err.value) == (
        f"{path}: sources entry 'build/none/*.mcap' matches no file "
        f"(looked in {repo / 'datasets'} or {repo})"
    )
