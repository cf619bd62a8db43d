"""Stamp and value checks of a topic stream: errors for bad input, counts for recoverable fixes.

`StreamGuard` sees a topic's `FieldChunk`s one after the other (streaming, bounded memory) and
passes on clean pieces: non-finite values are errors, duplicate stamps are dropped (or errors),
stamps that go back are errors (or reordered within a bounded window), and gaps longer than the
tolerance start a new segment. Every recoverable fix is counted in `StreamCounts`, which ends up
in the dataset's info.json, so nothing is dropped silently.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import SchemaError
from pipeline.recipe import QualitySpec

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]
MAX_GAPS = 1000  # a stream with more gaps than this, and
GAP_SHARE = 10  # more than one gap per this many samples, is refused (see _check_gaps)


@dataclass
class StreamCounts:
    """What happened to one topic stream; plain numbers for the manifest."""

    samples_read: int = 0
    samples_kept: int = 0
    duplicates_dropped: int = 0
    reordered: int = 0
    gaps_split: int = 0
    longest_gap_s: float = 0.0
    first_ns: int | None = None
    last_ns: int | None = None
    rate_hz: float | None = None

    def to_json(self) -> dict[str, Any]:
        """The counts as a JSON-ready dict."""
        return asdict(self)


@dataclass(frozen=True)
class FieldStats:
    """Per-field minimum, maximum and standard deviation (k,) of a stream's kept samples."""

    lo: F64
    hi: F64
    std: F64

    def constant(self) -> NDArray[np.bool_]:
        """(k,) True where a field never changes."""
        return np.asarray(self.hi == self.lo)


@dataclass(frozen=True)
class Piece:
    """Clean consecutive samples; `new_segment` is True when a gap precedes them."""

    t_ns: I64
    values: F64
    new_segment: bool


class StreamGuard:
    """Validate one topic stream chunk by chunk.

    source, topic, fields: named in error messages. Memory is bounded by the chunk size plus the
    reorder window.
    """

    def __init__(self, source: str, topic: str, fields: tuple[str, ...], spec: QualitySpec) -> None:
        self.source = source
        self.topic = topic or "(table)"
        self.fields = fields
        self.spec = spec
        self.counts = StreamCounts()
        self._gap_ns = round(spec.gap_tolerance_s * 1e9)
        self._hold_ns = round(spec.reorder_window_s * 1e9) if spec.out_of_order == "reorder" else 0
        self._last_ns: int | None = None  # last stamp passed on
        self._held_t: I64 = np.empty(0, np.int64)
        self._held_v: F64 = np.empty((0, len(fields)), np.float64)
        self._span_ns = 0  # time covered inside segments, for the mean rate
        self._span_samples = 0
        k = len(fields)  # per-field statistics of the kept samples (Chan's parallel update)
        self._lo: F64 = np.full(k, np.inf)
        self._hi: F64 = np.full(k, -np.inf)
        self._mean: F64 = np.zeros(k)
        self._m2: F64 = np.zeros(k)

    def _where(self) -> str:
        return f"{self.source}: topic {self.topic}"

    def _check_finite(self, t: I64, v: F64) -> None:
        bad = ~np.isfinite(v)
        if bad.any():
            row, col = (int(i[0]) for i in np.nonzero(bad))
            raise SchemaError(
                f"{self._where()} field {self.fields[col]}: non-finite value "
                f"{v[row, col]} at t={int(t[row])} ns"
            )

    def push(self, t_ns: I64, values: F64) -> list[Piece]:
        """Check one chunk; return the clean pieces that can be passed on now."""
        t = np.asarray(t_ns, dtype=np.int64)
        v = np.asarray(values, dtype=np.float64).reshape(len(t), len(self.fields))
        self.counts.samples_read += len(t)
        if len(t) == 0:
            return []
        self._check_finite(t, v)
        if self._hold_ns == 0:
            return self._emit(t, v)
        t = np.concatenate([self._held_t, t])
        v = np.concatenate([self._held_v, v])
        order = np.argsort(t, kind="stable")
        moved = int(np.count_nonzero(order != np.arange(len(t))))
        if moved:
            self.counts.reordered += moved
            t, v = t[order], v[order]
        cut = int(np.searchsorted(t, int(t[-1]) - self._hold_ns, side="right"))
        self._held_t, self._held_v = t[cut:], v[cut:]
        return self._emit(t[:cut], v[:cut])

    def finish(self) -> list[Piece]:
        """Pass on what the reorder window still holds; fill in the stream's mean rate."""
        pieces = self._emit(self._held_t, self._held_v)
        self._held_t = np.empty(0, np.int64)
        self._held_v = np.empty((0, len(self.fields)), np.float64)
        if self._span_ns > 0:
            self.counts.rate_hz = self._span_samples / (self._span_ns / 1e9)
        return pieces

    def _emit(self, t: I64, v: F64) -> list[Piece]:
        if len(t) == 0:
            return []
        first = self._last_ns is None
        # dt[i]: time since the previous sample; the stream's very first sample gets 0.
        before_first = int(t[0]) if self._last_ns is None else self._last_ns
        dt: I64 = np.diff(np.concatenate([np.array([before_first], np.int64), t]))
        if (dt < 0).any():
            i = int(np.argmax(dt < 0))
            before = int(t[i - 1]) if i > 0 else self._last_ns
            how = (
                "by more than the reorder window"
                if self._hold_ns
                else "(set quality.out_of_order: reorder to sort them)"
            )
            raise SchemaError(f"{self._where()}: stamps go back {how}: {before} -> {int(t[i])} ns")
        dup = dt == 0
        if first:
            dup[0] = False
        if dup.any():
            if self.spec.duplicates == "error":
                i = int(np.argmax(dup))
                raise SchemaError(
                    f"{self._where()}: duplicate stamp {int(t[i])} ns "
                    "(set quality.duplicates: drop to drop them)"
                )
            self.counts.duplicates_dropped += int(np.count_nonzero(dup))
            keep = ~dup
            t, v, dt = t[keep], v[keep], dt[keep]
        gap = dt > self._gap_ns
        starts = np.flatnonzero(gap).tolist()
        bounds = sorted({0, *starts, len(t)})
        pieces: list[Piece] = []
        for a, b in itertools.pairwise(bounds):
            pieces.append(Piece(t[a:b], v[a:b], new_segment=bool(gap[a]) or (first and a == 0)))
        if starts:
            self.counts.gaps_split += len(starts)
            self.counts.longest_gap_s = max(self.counts.longest_gap_s, float(dt[gap].max()) / 1e9)
            self._check_gaps(dt)
        inner = ~gap
        if first:
            inner[0] = False
            self.counts.first_ns = int(t[0])
        self._span_ns += int(dt[inner].sum())
        self._span_samples += int(np.count_nonzero(inner))
        self._last_ns = int(t[-1])
        self.counts.last_ns = self._last_ns
        self._update_stats(v)
        self.counts.samples_kept += len(t)
        return pieces

    def _check_gaps(self, dt: I64) -> None:
        """Refuse a stream that is mostly gaps: its stamps' unit is wrong (ms read as s, say),
        and splitting it into one-sample segments would take hours and unbounded memory."""
        gaps, n = self.counts.gaps_split, self.counts.samples_read
        if gaps > MAX_GAPS and gaps * GAP_SHARE > n:
            step = float(np.median(dt)) / 1e9
            raise SchemaError(
                f"{self._where()}: {gaps} of the first {n} samples follow a gap longer than "
                f"quality.gap_tolerance_s ({self.spec.gap_tolerance_s:g} s; median step "
                f"{step:.4g} s): the stamps are not in the unit they are read in"
            )

    def _update_stats(self, v: F64) -> None:
        n_a, n_b = self.counts.samples_kept, len(v)
        if n_b == 0:
            return
        mean_b = v.mean(axis=0)
        delta = mean_b - self._mean
        n = n_a + n_b
        self._m2 += ((v - mean_b) ** 2).sum(axis=0) + delta**2 * (n_a * n_b / n)
        self._mean += delta * (n_b / n)
        self._lo = np.minimum(self._lo, v.min(axis=0))
        self._hi = np.maximum(self._hi, v.max(axis=0))

    def field_stats(self) -> FieldStats:
        """Min, max and std (k,) of each field over the samples kept so far."""
        n = max(self.counts.samples_kept, 1)
        std = np.where(self._hi == self._lo, 0.0, np.sqrt(self._m2 / n))  # no rounding residue
        return FieldStats(self._lo.copy(), self._hi.copy(), std)


def check_rate(
    source: str,
    topic: str,
    counts: StreamCounts,
    dataset_rate_hz: float,
    spec: QualitySpec,
    expected_hz: float | None = None,
) -> None:
    """Raise SchemaError when a stream's mean rate is far from the recipe's.

    A source may be faster than the dataset rate (it is decimated), but not slower by more than
    the rate tolerance; when the recipe gives the source's own rate, it must match within it.
    """
    rate = counts.rate_hz
    name = topic or "(table)"
    if rate is None:
        raise SchemaError(
            f"{source}: topic {name}: too few samples to measure a rate "
            f"({counts.samples_kept} kept, {counts.gaps_split} gaps split)"
        )
    tol = spec.rate_tolerance
    if expected_hz is not None and abs(rate - expected_hz) > tol * expected_hz:
        raise SchemaError(
            f"{source}: topic {name}: rate {rate:.1f} Hz is far from the "
            f"recipe's {expected_hz:g} Hz (tolerance {tol:.0%})"
        )
    if rate < (1.0 - tol) * dataset_rate_hz:
        raise SchemaError(
            f"{source}: topic {name}: rate {rate:.1f} Hz is far below the dataset "
            f"rate {dataset_rate_hz:g} Hz (tolerance {tol:.0%})"
        )


LOW_STD = 1e-4
"""A field whose std (SI units: N, N*m, m/s, rad/s, m) is below this is warned about."""


@dataclass(frozen=True)
class ChannelStats:
    """The statistics of one mapped channel: its topic, raw fields and their FieldStats."""

    channel: str
    topic: str
    fields: tuple[str, ...]
    stats: FieldStats


def check_constant(source: str, unit: list[ChannelStats], allowed: bool) -> None:
    """Raise SchemaError when every field of a required unit of channels (force; the velocity
    or the pose it comes from) is constant, unless the recipe allows it."""
    if allowed or not unit or not all(c.stats.constant().all() for c in unit):
        return
    fields = ", ".join(f for c in unit for f in c.fields)
    values = ", ".join(f"{v:g}" for c in unit for v in c.stats.lo)
    topics = ", ".join(dict.fromkeys(c.topic or "(table)" for c in unit))
    names = ", ".join(c.channel for c in unit)
    raise SchemaError(
        f"{source}: topic {topics} field {fields} (channel {names}) is constant "
        f"({values} in every sample): a dead, unplugged or unmapped sensor? "
        f"set quality.allow_constant: [{names}] to accept it"
    )


def low_variance(source: str, channel: ChannelStats) -> list[str]:
    """A warning per field of a channel with a very low std (below LOW_STD)."""
    c = channel
    return [
        f"{source}: topic {c.topic or '(table)'} field {f} (channel {c.channel}): "
        + ("constant" if c.stats.constant()[j] else "very low variance")
        + f" (std {c.stats.std[j]:.3g}, below {LOW_STD:g})"
        for j, f in enumerate(c.fields)
        if c.stats.std[j] < LOW_STD
    ]


def total_counts(per_topic: dict[str, StreamCounts]) -> dict[str, Any]:
    """Sum of the recoverable counts over topics (for the manifest's totals)."""
    keys = ("samples_read", "samples_kept", "duplicates_dropped", "reordered", "gaps_split")
    out: dict[str, Any] = {k: sum(getattr(c, k) for c in per_topic.values()) for k in keys}
    out["longest_gap_s"] = max((c.longest_gap_s for c in per_topic.values()), default=0.0)
    return out


__all__ = [
    "LOW_STD",
    "ChannelStats",
    "FieldStats",
    "Piece",
    "StreamCounts",
    "StreamGuard",
    "check_constant",
    "check_rate",
    "low_variance",
    "total_counts",
]
