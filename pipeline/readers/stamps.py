"""Stamp columns of tables as int64 nanoseconds: units, the inferred unit and its sanity check.

A table's `stamp` argument is a column name, `unit=<unit>[@<rate_hz>]:<column>` (a declared
unit; `index` counts samples at rate_hz), or `secs+nsecs:<secs col>,<nsecs col>`. Without a
unit, float columns are seconds and integer columns nanoseconds, unless the first stamp is a
date (2000-2100) in a coarser unit at a plausible rate (epoch milliseconds, say). A stamp
whose step would put the source above MAX_SOURCE_HZ (a millisecond or sample-index column taken
as nanoseconds) is an error asking for the unit: that rate would make the anti-alias filter and
the resample grid explode.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipeline.errors import ReaderError

SPLIT_PREFIX = "secs+nsecs:"
UNIT_NS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}
MAX_SOURCE_HZ = 100_000.0  # no force/torque sensor or robot log samples faster
MIN_SOURCE_HZ = 1.0  # an inferred unit must also give at least this rate
EPOCH_S = (946_684_800.0, 4_102_444_800.0)  # 2000-01-01 .. 2100-01-01 in Unix seconds
MAX_SECONDS = 1e11  # stamps beyond year 5138 are not seconds
_UNIT_ARG = re.compile(r"^unit=(s|ms|us|ns|index)(?:@([0-9.eE+-]+))?:(.+)$")
_I64_MAX = np.iinfo(np.int64).max
_WORDS = {"ns": "nanoseconds", "us": "microseconds", "ms": "milliseconds", "s": "seconds"}


@dataclass(frozen=True)
class StampColumns:
    """The column(s) of a table stamp and the unit of a single column (None: inferred)."""

    columns: tuple[str, ...]
    unit: str | None = None
    rate_hz: float | None = None

    @property
    def label(self) -> str:
        """The stamp as a user wrote it, for messages."""
        return "+".join(self.columns)


def parse_stamp_arg(stamp: str, file: str) -> StampColumns:
    """The stamp columns and unit of a table's `stamp` argument (not "header" or "log")."""
    if stamp.startswith(SPLIT_PREFIX):
        parts = tuple(p.strip() for p in stamp[len(SPLIT_PREFIX) :].split(","))
        if len(parts) != 2 or not all(parts):
            raise ReaderError(
                f"malformed stamp {stamp!r} for {file} "
                f"(expected '{SPLIT_PREFIX}<secs col>,<nsecs col>')"
            )
        return StampColumns(parts)
    match = _UNIT_ARG.match(stamp)
    if match is None:
        return StampColumns((stamp,))
    unit, rate, column = match.groups()
    if (unit == "index") != (rate is not None):
        raise ReaderError(f"malformed stamp {stamp!r} for {file} (unit index needs a rate)")
    return StampColumns((column,), unit, None if rate is None else float(rate))


def _unit_hint(column: str) -> str:
    return (
        f"give the unit (stamp: {{column: {column}, unit: ms}}; one of s, ms, us, ns, "
        "or index with rate_hz)"
    )


def infer_int_unit(raw: npt.NDArray[np.int64], column: str, file: str) -> str:
    """The unit of an integer stamp column without one, from its first stamps (see module)."""
    steps = np.diff(raw)
    steps = steps[steps > 0]
    if len(steps) == 0:
        return "ns"  # nothing to measure; the stream checks find what is wrong
    step = float(np.median(steps))
    first = abs(float(raw[0]))
    for unit, scale in UNIT_NS.items():
        hz = 1e9 / (step * scale)
        if EPOCH_S[0] <= first * scale / 1e9 <= EPOCH_S[1] and MIN_SOURCE_HZ <= hz <= MAX_SOURCE_HZ:
            return unit
    if 1e9 / step <= MAX_SOURCE_HZ:
        return "ns"
    raise ReaderError(
        f"stamp column {column} of {file}: integer stamps {step:g} apart would be "
        f"{1e9 / step:.3g} Hz as nanoseconds, not a sensor rate; {_unit_hint(column)}"
    )


def to_ns(
    values: npt.NDArray[np.int64] | npt.NDArray[np.float64],
    unit: str,
    rate_hz: float | None,
    column: str,
    file: str,
) -> npt.NDArray[np.int64]:
    """Stamps (n,) int64 ns of a column's integer or float values (n,) in `unit`."""
    if unit == "index":
        assert rate_hz is not None
        return np.round(values.astype(np.float64) * (1e9 / rate_hz)).astype(np.int64)
    scale = UNIT_NS[unit]
    if np.issubdtype(values.dtype, np.integer):
        ints = values.astype(np.int64)
        if scale > 1 and len(ints) and int(np.abs(ints).max()) > _I64_MAX // scale:
            raise ReaderError(
                f"stamp column {column} of {file} holds {int(np.abs(ints).max())} {unit}: "
                f"beyond year 2262 in nanoseconds; {_unit_hint(column)}"
            )
        return ints * scale
    if not np.all(np.isfinite(values)):
        raise ReaderError(f"stamp column {column} of {file} has empty or NaN values")
    seconds = values * (scale / 1e9)
    if np.any(np.abs(seconds) > MAX_SECONDS):
        raise ReaderError(
            f"stamp column {column} of {file} holds floats like {float(values.max()):.4g}: "
            f"not {_WORDS[unit]} (store nanoseconds as integers, or {_unit_hint(column)})"
        )
    return np.round(values * float(scale)).astype(np.int64)


__all__ = [
    "MAX_SOURCE_HZ",
    "SPLIT_PREFIX",
    "UNIT_NS",
    "StampColumns",
    "infer_int_unit",
    "parse_stamp_arg",
    "to_ns",
]
