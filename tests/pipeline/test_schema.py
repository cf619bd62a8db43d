"""The canonical episode schema: channel definitions and validation messages."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.episode import EpisodeLog, Event
from pipeline.errors import SchemaError
from pipeline.schema import (
    CHANNELS_BY_NAME,
    FORCE_NAMES,
    REQUIRED_NAMES,
    VELOCITY_NAMES,
    Frame,
    validate_columns,
)


def _cols(n: int = 5) -> dict[str, np.ndarray]:
    cols: dict[str, np.ndarray] = {"t_ns": np.arange(n, dtype=np.int64) * 1_000_000}
    for name in REQUIRED_NAMES:
        cols[name] = np.zeros(n)
    return cols


def test_channel_definitions() -> None:
    assert FORCE_NAMES == ("force.x", "force.y", "force.z")
    assert VELOCITY_NAMES[:3] == ("lin_vel.x", "lin_vel.y", "lin_vel.z")
    assert CHANNELS_BY_NAME["force.x"].unit == "N"
    assert CHANNELS_BY_NAME["ang_vel.z"].unit == "rad/s"
    assert CHANNELS_BY_NAME["lin_vel.x"].frame is Frame.TOOL
    assert CHANNELS_BY_NAME["pos.x"].frame is Frame.WORLD
    with pytest.raises(dataclasses.FrozenInstanceError):
        CHANNELS_BY_NAME["force.x"].unit = "kN"  # type: ignore[misc]


def test_valid_table_passes() -> None:
    assert validate_columns(_cols(), "ep.parquet") == 5
    cols = _cols()
    cols["abnormal_score"] = np.full(5, np.nan)  # no detector ran: NaN is allowed here only
    assert validate_columns(cols, "ep.parquet") == 5
    cols["abnormal_score"][0] = np.inf
    with pytest.raises(SchemaError, match="'abnormal_score' has a non-finite value"):
        validate_columns(cols, "ep.parquet")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c.pop("force.z"), "ep.parquet: required column 'force.z' is missing"),
        (lambda c: c.__setitem__("bogus", np.zeros(5)), "column 'bogus' is not a known channel"),
        (
            lambda c: c["force.x"].__setitem__(2, np.nan),
            "column 'force.x' has a non-finite value (nan) at row 2",
        ),
        (
            lambda c: c.__setitem__("t_ns", np.array([0, 1, 1, 2, 3], dtype=np.int64)),
            "column 't_ns' has a duplicate stamp at row 2 (1 -> 1 ns)",
        ),
        (
            lambda c: c.__setitem__("t_ns", np.array([0, 2, 1, 3, 4], dtype=np.int64)),
            "column 't_ns' has a decreasing stamp at row 2",
        ),
        (lambda c: c.__setitem__("t_ns", np.arange(5) * 1.0), "must be int64 nanoseconds"),
        (lambda c: c.__setitem__("lin_vel.x", np.zeros(4)), "has shape (4,), expected (5,)"),
    ],
)
def test_validation_names_column_and_reason(edit: object, message: str) -> None:
    cols = _cols()
    edit(cols)  # type: ignore[operator]
    with pytest.raises(SchemaError) as info:
        validate_columns(cols, "ep.parquet")
    assert message in str(info.value)
    assert str(info.value).startswith("ep.parquet: ")


def test_episode_labels_from_events() -> None:
    cols = _cols(10)
    t = cols.pop("t_ns")
    ep = EpisodeLog(
        t,
        cols,
        [Event("collision", 2_000_000, 5_000_000), Event("friction_change", 6_000_000, 9_000_000)],
    )
    ep.validate()
    np.testing.assert_array_equal(ep.labels(), [0, 0, 1, 1, 1, 0, 0, 0, 0, 0])
    names = ep.event_names()
    assert names[2] == "collision" and names[6] == "friction_change" and names[0] == ""
    assert Event.from_json(ep.events[0].to_json()) == ep.events[0]
