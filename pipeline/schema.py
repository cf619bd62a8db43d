"""Channel names, units and frames, and the canonical episode table (DESIGN.md "Conventions").

The canonical episode table has one row per sample at a uniform rate: an int64 column `t_ns`
(nanoseconds, strictly increasing) and float64 columns named by `CHANNELS`. Force and velocity
that feed the model are in the `tool` frame; pose is in the `world` frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Any

import numpy as np

from pipeline.errors import SchemaError


class Frame(StrEnum):
    """Named frames; a signal's frame is never implied."""

    TOOL = "tool"
    WORLD = "world"
    NONE = "none"


class Mode(IntEnum):
    """Controller mode codes stored in the `mode` channel."""

    NORMAL = 0
    ADAPTIVE = 1
    RECOVERY = 2


@dataclass(frozen=True)
class Channel:
    """One scalar channel of the canonical table: name, SI unit, frame, whether required."""

    name: str
    unit: str
    frame: Frame
    required: bool = False
    integer: bool = False
    description: str = ""
    nan_allowed: bool = False  # NaN means "not available" (e.g. no detector ran)


def _vec(prefix: str, unit: str, frame: Frame, required: bool, what: str) -> tuple[Channel, ...]:
    return tuple(
        Channel(f"{prefix}.{ax}", unit, frame, required, description=f"{what} {ax}")
        for ax in ("x", "y", "z")
    )


FORCE = _vec("force", "N", Frame.TOOL, True, "contact force on the tool,")
TORQUE = _vec("torque", "N*m", Frame.TOOL, False, "contact torque on the tool,")
LIN_VEL = _vec("lin_vel", "m/s", Frame.TOOL, True, "tool linear velocity,")
ANG_VEL = _vec("ang_vel", "rad/s", Frame.TOOL, True, "tool angular velocity,")
POS = _vec("pos", "m", Frame.WORLD, False, "tool position,")
QUAT = tuple(
    Channel(f"quat.{c}", "1", Frame.WORLD, False, description=f"tool orientation {c}")
    for c in ("w", "x", "y", "z")
)
EXTRA = (
    Channel("target_force.z", "N", Frame.TOOL, description="controller's target normal force"),
    Channel(
        "height_over_path",
        "m",
        Frame.WORLD,
        description="tool height above the controller's reference path (pos.z - reference z)",
    ),
    Channel("stiffness_scale", "1", Frame.NONE, description="K_c / K_c,max of the controller"),
    Channel("mode", "1", Frame.NONE, integer=True, description="controller Mode code"),
    Channel(
        "abnormal_score",
        "1",
        Frame.NONE,
        nan_allowed=True,
        description="detector's integrated score; NaN when no detector ran",
    ),
    Channel("label", "1", Frame.NONE, integer=True, description="0 normal, 1 abnormal"),
)

CHANNELS: tuple[Channel, ...] = FORCE + TORQUE + LIN_VEL + ANG_VEL + POS + QUAT + EXTRA
CHANNELS_BY_NAME: Mapping[str, Channel] = {c.name: c for c in CHANNELS}

FORCE_NAMES: tuple[str, ...] = tuple(c.name for c in FORCE)
TORQUE_NAMES: tuple[str, ...] = tuple(c.name for c in TORQUE)
VELOCITY_NAMES: tuple[str, ...] = tuple(c.name for c in LIN_VEL + ANG_VEL)
WRENCH_NAMES: tuple[str, ...] = FORCE_NAMES + TORQUE_NAMES
REQUIRED_NAMES: tuple[str, ...] = tuple(c.name for c in CHANNELS if c.required)

TIME_COLUMN = "t_ns"
EVENT_COLUMN = "event"  # string column: event kind name or "" (normal)

# Event kinds of the simulator's scenarios; "normal" events (friction change) keep label 0.
ABNORMAL_EVENT_KINDS: frozenset[str] = frozenset(
    {"collision", "blocking", "dragging", "contact_loss", "force_step", "spike", "drift"}
)
NORMAL_EVENT_KINDS: frozenset[str] = frozenset({"friction_change"})


def is_abnormal_event(kind: str) -> bool:
    """Whether samples inside an event of this kind are labelled abnormal."""
    return kind not in NORMAL_EVENT_KINDS and kind != ""


def validate_columns(
    columns: Mapping[str, Any], source: str, required: tuple[str, ...] = REQUIRED_NAMES
) -> int:
    """Check a canonical episode table given as column name -> 1-D array; return its length.

    Raises SchemaError naming `source`, the offending column and the reason: missing column,
    unknown column, wrong length, non-finite value, non-integer time, or stamps that are not
    strictly increasing.
    """
    if TIME_COLUMN not in columns:
        raise SchemaError(f"{source}: column {TIME_COLUMN!r} is missing")
    t = np.asarray(columns[TIME_COLUMN])
    if t.ndim != 1:
        raise SchemaError(f"{source}: column {TIME_COLUMN!r} must be 1-D, has shape {t.shape}")
    if t.dtype.kind not in "iu":
        raise SchemaError(
            f"{source}: column {TIME_COLUMN!r} must be int64 nanoseconds, has dtype {t.dtype}"
        )
    n = int(t.shape[0])
    if n == 0:
        raise SchemaError(f"{source}: episode has no samples")
    dt = np.diff(t)
    if n > 1 and not np.all(dt > 0):
        i = int(np.argmax(dt <= 0))
        what = "duplicate" if dt[i] == 0 else "decreasing"
        raise SchemaError(
            f"{source}: column {TIME_COLUMN!r} has a {what} stamp at row {i + 1} "
            f"({int(t[i])} -> {int(t[i + 1])} ns)"
        )
    for name in required:
        if name not in columns:
            have = ", ".join(sorted(k for k in columns if k != TIME_COLUMN)) or "none"
            raise SchemaError(f"{source}: required column {name!r} is missing (have: {have})")
    for name, values in columns.items():
        if name in (TIME_COLUMN, EVENT_COLUMN):
            if name == EVENT_COLUMN and len(values) != n:
                raise SchemaError(f"{source}: column {name!r} has {len(values)} rows, expected {n}")
            continue
        if name not in CHANNELS_BY_NAME:
            raise SchemaError(f"{source}: column {name!r} is not a known channel")
        arr = np.asarray(values)
        if arr.shape != (n,):
            raise SchemaError(f"{source}: column {name!r} has shape {arr.shape}, expected ({n},)")
        if arr.dtype.kind not in "fiub":
            raise SchemaError(f"{source}: column {name!r} must be numeric, has dtype {arr.dtype}")
        as_float = arr.astype(np.float64)
        bad = ~np.isfinite(as_float)
        if CHANNELS_BY_NAME[name].nan_allowed:
            bad &= ~np.isnan(as_float)
        if bad.any():
            i = int(np.argmax(bad))
            raise SchemaError(
                f"{source}: column {name!r} has a non-finite value ({arr[i]}) at row {i}"
            )
    return n
