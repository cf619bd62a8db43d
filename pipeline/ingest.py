"""Ingest: one source log + a recipe -> canonical episodes (uniform grid, tool frame, events).

Each topic the recipe maps is streamed chunk by chunk through `StreamGuard` (validation and
counts), orientation normalisation (quaternion sign continuity, Euler angles to quaternions) and
`StreamResampler` (anti-alias FIR + interpolation onto the grid k * period). Only the decimated
streams are kept: in memory (`ingest_file`) or spilled to files (`ingest_to_canonical`, what the
dataset build uses, so its memory does not grow with the file). The streams meet on their
common grid indices; runs of consecutive indices are the episode's segments (a gap in any topic
splits it). Per segment, signals in the world frame are rotated into the tool frame with the
pose, and the velocity is differentiated from the pose when no twist is mapped;
`ingest_to_canonical` does this block by block and writes each segment as Parquet row groups.

Canonical episodes are stored as Parquet (DESIGN.md contract 2) by `pipeline.canonical`
(re-exported here).
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forcewatch.base.files import sha256_file
from pipeline.align import (
    GridStore,
    StreamResampler,
    design_anti_alias,
    intersect_runs,
)
from pipeline.canonical import (
    CanonicalWriter,
    is_canonical,
    read_canonical,
    write_canonical,
)
from pipeline.episode import EpisodeLog, Event
from pipeline.episode_files import episode_sha256, open_companions, source_sha256
from pipeline.errors import PipelineError, ReaderError, SchemaError
from pipeline.frames import (
    quat_continuous,
    quat_from_euler_xyz,
    quat_from_xyzw,
    quat_normalize,
    velocity_from_pose,
    world_to_tool,
)
from pipeline.quality import (
    ChannelStats,
    FieldStats,
    Piece,
    StreamCounts,
    StreamGuard,
    check_constant,
    check_rate,
    low_variance,
    total_counts,
)
from pipeline.readers import DEFAULT_CHUNK_SIZE, LogReader, open_log
from pipeline.readers.guards import topic_not_found
from pipeline.readers.stamps import MAX_SOURCE_HZ, parse_stamp_arg
from pipeline.recipe import VECTOR_CHANNELS, ChannelSpec, ColumnStamp, Recipe, load_recipe

INGEST_VERSION = "3"  # bump when the output of ingest changes for the same inputs
QUAT_NAMES = ("quat.w", "quat.x", "quat.y", "quat.z")
BLOCK_ROWS = 8192  # grid samples per block (row group) of `ingest_to_canonical`: ~1.5 MB
RATE_PROBE_SAMPLES = 256  # samples seen before the source rate is estimated for the filter
KIND_WIDTHS = {"vector": 3, "linear": 1, "hold": 1}  # orientation kinds: 4 (quaternion)
SUFFIX_FORMATS = {
    ".mcap": "mcap",
    ".bag": "ros1",
    ".db3": "ros2",
    ".csv": "csv",
    ".tsv": "csv",
    ".txt": "csv",
    ".dat": "csv",
    ".parquet": "parquet",
    ".pq": "parquet",
}

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]


@dataclass
class IngestResult:
    """The canonical segments of one source file and what happened on the way."""

    source: Path
    sha256: str
    segments: list[EpisodeLog]
    quality: dict[str, Any] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)  # canonical Parquet, `ingest_to_canonical`


# ---- topic streams --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Group:
    """Channels read together: one topic with one stamp source (one `read_fields` pass)."""

    topic: str
    stamp: str
    channels: tuple[str, ...]
    fields: tuple[str, ...]
    kinds: tuple[str, ...]
    expected_hz: float | None
    file: str | None = None  # the channels' `file` (another file of the episode), if any

    @property
    def label(self) -> str:
        where = f"{self.file}:" if self.file is not None else ""
        return f"{where}{self.topic or '(table)'}[{','.join(self.channels)}]"

    @property
    def hold(self) -> bool:
        """Whether the group is resampled by zero-order hold (integer codes)."""
        return "hold" in self.kinds

    def widths(self) -> list[int]:
        """Columns per channel after orientation normalisation (quaternions are 4 wide)."""
        return [KIND_WIDTHS.get(kind, 4) for kind in self.kinds]


def _stamp_arg(spec: ChannelSpec, recipe: Recipe) -> str:
    if isinstance(spec.stamp, ColumnStamp):
        return spec.stamp.reader_arg()
    return spec.stamp or recipe.stamp


def _groups(recipe: Recipe) -> list[_Group]:
    by_key: dict[tuple[str, str, bool, str | None], list[tuple[str, ChannelSpec]]] = {}
    for name, spec in [*recipe.channels.items(), *recipe.extras.items()]:
        key = (spec.topic, _stamp_arg(spec, recipe), spec.kind == "hold", spec.file)
        by_key.setdefault(key, []).append((name, spec))
    groups = []
    for (topic, stamp, _, file), members in by_key.items():
        rates = [s.rate_hz for _, s in members if s.rate_hz is not None]
        groups.append(
            _Group(
                topic=topic,
                stamp=stamp,
                channels=tuple(n for n, _ in members),
                fields=tuple(f for _, s in members for f in s.fields),
                kinds=tuple(s.kind for _, s in members),
                expected_hz=rates[0] if rates else None,
                file=file,
            )
        )
    return groups


class _Orientation:
    """Turns a group's raw columns into canonical ones: sign-continuous quaternions (w, x, y, z)."""

    def __init__(self, group: _Group) -> None:
        self.group = group
        self.previous: F64 | None = None

    def __call__(self, values: F64) -> F64:
        parts: list[F64] = []
        col = 0
        for kind in self.group.kinds:
            if kind in KIND_WIDTHS:
                w = KIND_WIDTHS[kind]
                parts.append(values[:, col : col + w])
                col += w
                continue
            if kind == "euler_xyz":
                q = quat_from_euler_xyz(values[:, col : col + 3])
                col += 3
            else:
                raw = values[:, col : col + 4]
                q = quat_from_xyzw(raw) if kind == "quat_xyzw" else raw
                col += 4
            q = quat_continuous(q, self.previous)
            if len(q):
                self.previous = q[-1].copy()
            parts.append(q)
        return np.concatenate(parts, axis=1) if parts else values


def _stamp_label(group: _Group) -> str:
    """The stamp of a group as the recipe names it (a table's column, or header/log/a path)."""
    if group.topic == "" and group.stamp not in ("header", "log"):
        return parse_stamp_arg(group.stamp, "").label
    return group.stamp


def _median_rate(pieces: list[Piece]) -> float | None:
    diffs = [np.diff(p.t_ns) for p in pieces if len(p.t_ns) > 1]
    if not diffs:
        return None
    dt = float(np.median(np.concatenate(diffs)))
    return 1e9 / dt if dt > 0 else None


def _stream_group(
    reader: LogReader,
    source: str,
    group: _Group,
    recipe: Recipe,
    chunk_size: int,
    spill: Path | None,
) -> tuple[GridStore, StreamCounts, float | None, FieldStats]:
    """Read, validate and resample one group: grid store (M, width), counts, source rate and
    the statistics of its raw fields.

    spill: file the resampled values go to (None: kept in memory).
    """
    guard = StreamGuard(source, group.topic, group.fields, recipe.quality)
    orient = _Orientation(group)
    width = sum(group.widths())
    probe: list[Piece] = []
    probed = 0
    resampler: StreamResampler | None = None
    source_hz: float | None = None

    def feed(pieces: list[Piece]) -> None:
        assert resampler is not None
        for p in pieces:
            if p.new_segment:
                resampler.start_segment()
            resampler.push(p.t_ns, p.values)

    def start() -> StreamResampler:
        nonlocal source_hz
        source_hz = _median_rate(probe)
        if source_hz is not None and source_hz > MAX_SOURCE_HZ:
            raise SchemaError(
                f"{source}: topic {group.topic or '(table)'} stamp {_stamp_label(group)}: "
                f"samples {1e9 / source_hz:.4g} ns apart ({source_hz:.4g} Hz), faster than "
                f"any sensor ({MAX_SOURCE_HZ:g} Hz): the stamps are not in the unit they are "
                "read in; give the unit (stamp: {column: ..., unit: ...}: s, ms, us, ns, "
                "or index with rate_hz)"
            )
        spec = recipe.anti_alias
        # mean: period means when the source is min_ratio x faster, like the Kaiser filter
        mean = (
            spec.method == "mean"
            and source_hz is not None
            and source_hz >= spec.min_ratio * recipe.rate_hz
        )
        taps = (
            None
            if source_hz is None or spec.method == "mean"
            else design_anti_alias(source_hz, recipe.rate_hz, spec)
        )
        store = GridStore(width, spill)
        label = f"{source}: topic {group.topic or '(table)'} stamp {_stamp_label(group)}"
        return StreamResampler(
            recipe.period_ns, width, taps, hold=group.hold, mean=mean, store=store, label=label
        )

    def take(pieces: list[Piece]) -> None:
        nonlocal resampler, probed
        clean = [Piece(p.t_ns, orient(p.values), p.new_segment) for p in pieces]
        if resampler is not None:
            feed(clean)
            return
        probe.extend(clean)
        probed += sum(len(p.t_ns) for p in clean)
        if probed >= RATE_PROBE_SAMPLES:
            resampler = start()
            feed(probe)
            probe.clear()

    chunks = reader.read_fields(
        group.topic, list(group.fields), stamp=group.stamp, chunk_size=chunk_size
    )
    for chunk in chunks:
        take(guard.push(chunk.t_ns, chunk.values))
    take(guard.finish())
    if resampler is None:
        resampler = start()
        feed(probe)
    return resampler.finish(), guard.counts, source_hz, guard.field_stats()


# ---- events and metadata --------------------------------------------------------------------


def _events_from_topic(reader: LogReader, path: Path, topic: str) -> tuple[list[Event], bool]:
    if topic not in reader.topics():
        return [], False
    events = []
    for i, (_, obj) in enumerate(reader.read_json(topic)):
        try:
            start: Any = obj["start_ns"]
            end: Any = obj["end_ns"]
            released: Any = obj.get("released_ns")
            event = Event(
                str(obj["kind"]),
                int(start),
                int(end),
                None if released is None else int(released),
            )
        except KeyError as exc:
            raise SchemaError(
                f"{path}: topic {topic} message {i}: field {exc.args[0]} is "
                "missing (need kind, start_ns, end_ns)"
            ) from None
        except (TypeError, ValueError):
            raise SchemaError(
                f"{path}: topic {topic} message {i}: start_ns/end_ns/released_ns are not integers"
            ) from None
        if event.end_ns < event.start_ns:  # it would label no sample
            raise SchemaError(
                f"{path}: topic {topic} message {i}: end_ns {event.end_ns} is before "
                f"start_ns {event.start_ns}"
            )
        events.append(event)
    return events, True


def _events_from_labels(
    reader: LogReader, path: Path, column: str, stamp: str, chunk_size: int
) -> list[Event]:
    ts, labels = [], []
    for chunk in reader.read_fields("", [column], stamp=stamp, chunk_size=chunk_size):
        bad = ~np.isfinite(chunk.values[:, 0])
        if bad.any():  # a NaN label would otherwise read as "normal"
            i = int(np.argmax(bad))
            raise SchemaError(
                f"{path}: column {column}: non-finite label {chunk.values[i, 0]} "
                f"at t={int(chunk.t_ns[i])} ns"
            )
        ts.append(chunk.t_ns)
        labels.append(chunk.values[:, 0] >= 0.5)
    if not ts:
        return []
    t = np.concatenate(ts)
    on = np.concatenate(labels).astype(np.int8)
    edges = np.diff(np.concatenate([[0], on, [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [
        Event("abnormal", int(t[a]), int(t[b]) if b < len(t) else int(t[-1]) + 1)
        for a, b in zip(starts, stops, strict=True)
    ]


def _source_metadata(reader: LogReader) -> dict[str, Any]:
    record = reader.metadata().get("episode", {})
    out: dict[str, Any] = {}
    for key, text in record.items():
        try:
            out[key] = json.loads(text)
        except ValueError:
            out[key] = text
    return out


def required_units(recipe: Recipe) -> list[tuple[str, ...]]:
    """Channels the model needs to vary, by unit: force, and the velocity (or the pose it is
    derived from). A unit is constant when every field of every channel in it is."""
    if recipe.velocity_source() == "twist":
        return [("force",), ("lin_vel", "ang_vel")]
    return [("force",), ("position", "orientation")]


def _check_variance(
    source: str,
    recipe: Recipe,
    groups: list[_Group],
    stats: dict[str, FieldStats],
    name_of: Callable[[_Group], Path],
) -> list[str]:
    """Refuse a constant required unit (see `check_constant`); warnings for low variance."""
    channels: dict[str, ChannelStats] = {}
    files: dict[str, str] = {}
    for group in groups:
        col = 0
        for name in group.channels:
            spec = recipe.channels.get(name) or recipe.extras[name]
            part = slice(col, col + len(spec.fields))
            col += len(spec.fields)
            s = stats[group.label]
            sub = FieldStats(s.lo[part], s.hi[part], s.std[part])
            if name in recipe.channels:  # extras (a mode code) may well be constant
                channels[name] = ChannelStats(name, group.topic, spec.fields, sub)
                files[name] = str(name_of(group))
    for unit in required_units(recipe):
        allowed = any(name in recipe.quality.allow_constant for name in unit)
        where = ", ".join(dict.fromkeys(files[n] for n in unit if n in files)) or source
        check_constant(where, [channels[n] for n in unit if n in channels], allowed)
    warnings: list[str] = []
    for name, channel in channels.items():
        if name != "orientation":  # a fixed tool orientation is common
            warnings += low_variance(files[name], channel)
    return warnings


def _check_mapped(reader: LogReader, src: Path, group: _Group) -> None:
    """Refuse a topic or table column the recipe maps but the file lacks, before reading any.

    Without this, a rate error on an earlier channel would hide a typo in a later one.
    """
    topics = reader.topics()
    if "" in topics or group.topic not in topics:
        # tables check topic and columns when asked, before reading rows; the readers' own
        # error for an absent topic (a service-event topic, say) comes with the first chunk
        chunks = reader.read_fields(group.topic, list(group.fields), stamp=group.stamp)
        if group.topic not in topics:
            next(iter(chunks), None)
            raise topic_not_found(group.topic, src.name, list(topics))


def _check_format(path: Path, recipe: Recipe) -> None:
    if recipe.format == "auto":
        return
    found = "ros2" if path.is_dir() else SUFFIX_FORMATS.get(path.suffix.lower(), "unknown")
    if found != recipe.format:
        raise ReaderError(
            f"{path}: recipe {recipe.path.name} expects format {recipe.format}, "
            f"the file looks like {found}"
        )


# ---- assembling segments --------------------------------------------------------------------


def _segment_columns(recipe: Recipe, blocks: dict[str, F64]) -> dict[str, F64]:
    """Canonical tool-frame columns of one segment from its per-channel blocks (n, 3|4)."""
    q: F64 | None = None
    if "orientation" in blocks:
        q = quat_normalize(quat_continuous(blocks["orientation"]))
    out: dict[str, F64] = {}
    for name, names in VECTOR_CHANNELS.items():
        if name not in blocks:
            continue
        v = blocks[name]
        if recipe.channels[name].frame == "world" and name != "position":
            assert q is not None
            v = world_to_tool(v, q)
        for j, col in enumerate(names):
            out[col] = v[:, j]  # a view into the resampled stream: no second copy in memory
    if q is not None:
        for j, col in enumerate(QUAT_NAMES):
            out[col] = np.ascontiguousarray(q[:, j])
    for name in recipe.extras:
        out[name] = blocks[name][:, 0]
    if recipe.velocity_source() == "pose":
        assert q is not None
        lin, ang = velocity_from_pose(
            blocks["position"],
            q,
            1.0 / recipe.rate_hz,
            recipe.savgol_window,
            recipe.velocity.savgol_order,
        )
        for j, ax in enumerate("xyz"):
            out[f"lin_vel.{ax}"] = np.ascontiguousarray(lin[:, j])
            out[f"ang_vel.{ax}"] = np.ascontiguousarray(ang[:, j])
    return out


def min_segment_samples(recipe: Recipe) -> int:
    """Shortest segment kept: min_segment_s, one window, and the Savitzky-Golay window."""
    n = max(math.ceil(recipe.quality.min_segment_s * recipe.rate_hz), recipe.window.L)
    if recipe.velocity_source() == "pose":
        n = max(n, recipe.savgol_window)
    return n


@dataclass
class _Plan:
    """What ingest knows once every topic is streamed: stores, kept runs, events, counts."""

    src: Path
    digest: str
    recipe: Recipe
    streams: dict[str, tuple[_Group, GridStore]]
    kept: list[tuple[int, int]]  # [first, stop) grid indices of the segments kept
    events: list[Event]
    meta: dict[str, Any]
    quality: dict[str, Any]

    def segment_head(self, i: int) -> tuple[list[Event], dict[str, Any]]:
        """Events overlapping segment i and its episode metadata."""
        P = self.recipe.period_ns
        a, b = self.kept[i]
        events = [e for e in self.events if e.end_ns > a * P and e.start_ns < b * P]
        name = self.src.stem if len(self.kept) == 1 else f"{self.src.stem}#{i}"
        meta = {
            **self.meta,
            "name": name,
            "source": str(self.src),
            "sha256": self.digest,
            "segment": i,
            "segments": len(self.kept),
            "rate_hz": self.recipe.rate_hz,
            "recipe_hash": self.recipe.ingest_hash,
        }
        return events, meta

    def blocks(self, i: int, block_rows: int | None) -> Iterator[EpisodeLog]:
        """Segment i as consecutive EpisodeLog blocks of block_rows samples (None: one block).

        With a pose-derived velocity each block is computed with `savgol_window` samples of
        context on both sides (the Savitzky-Golay derivative is not pointwise) and the
        quaternion signs continue the previous block's, so blocks join into the whole segment.
        """
        recipe, P = self.recipe, self.recipe.period_ns
        a, b = self.kept[i]
        events, meta = self.segment_head(i)
        step = b - a if block_rows is None else max(1, block_rows)
        ctx = recipe.savgol_window if recipe.velocity_source() == "pose" else 0
        carry: F64 | None = None  # last quaternion of the previous block
        for k0 in range(a, b, step):
            k1 = min(b, k0 + step)
            e0, e1 = max(a, k0 - ctx), min(b, k1 + ctx)
            blocks: dict[str, F64] = {}
            for group, store in self.streams.values():
                values = store.take(e0, e1 - e0)
                col = 0
                for name, w in zip(group.channels, group.widths(), strict=True):
                    blocks[name] = values[:, col : col + w]
                    col += w
            columns = _segment_columns(recipe, blocks)
            if ctx or k1 - k0 != e1 - e0:
                columns = {n: c[k0 - e0 : k1 - e0] for n, c in columns.items()}
            if "quat.w" in columns:
                if carry is not None:
                    first = np.array([columns[n][0] for n in QUAT_NAMES])
                    if float(first @ carry) < 0:  # continue the sign of the previous block
                        columns.update({n: -columns[n] for n in QUAT_NAMES})
                carry = np.array([columns[n][-1] for n in QUAT_NAMES])
            t_ns = (np.arange(k0, k1, dtype=np.int64) * P).astype(np.int64)
            block = EpisodeLog(t_ns=t_ns, columns=columns, events=events, metadata=meta)
            block.validate(f"{self.src} segment {i}")
            yield block


@contextmanager
def _naming(src: Path) -> Iterator[None]:
    """Prefix a reader's error with the source's path when it names the file by name only
    (`column q not found in force.csv`), so that the one error line says which file it was."""
    try:
        yield
    except ReaderError as exc:
        if str(src) in str(exc):
            raise
        raise ReaderError(f"{src}: {exc}") from None


def _plan(
    path: str | Path,
    recipe: Recipe,
    *,
    rate_hz: float | None,
    chunk_size: int,
    sha256: str | None,
    spill_dir: Path | None,
) -> _Plan:
    """Stream every topic of one source into grid stores and work out the segments."""
    with _naming(Path(path)):
        return _plan_named(path, recipe, rate_hz, chunk_size, sha256, spill_dir)


def _plan_named(
    path: str | Path,
    recipe: Recipe,
    rate_hz: float | None,
    chunk_size: int,
    sha256: str | None,
    spill_dir: Path | None,
) -> _Plan:
    if rate_hz is not None:
        recipe = recipe.with_rate(rate_hz)
    src = Path(path)
    if not src.exists():
        raise ReaderError(f"{src}: file not found")
    _check_format(src, recipe)
    digest = sha256 or episode_sha256(src, recipe)
    reader = open_log(src, typestore=recipe.typestore, table=recipe.layout)
    readers = open_companions(src, recipe)
    streams: dict[str, tuple[_Group, GridStore]] = {}
    per_topic: dict[str, StreamCounts] = {}
    source_rates: dict[str, float | None] = {}
    field_stats: dict[str, FieldStats] = {}
    groups = _groups(recipe)

    def reader_of(group: _Group) -> LogReader:
        return reader if group.file is None else readers[group.file][1]

    def name_of(group: _Group) -> Path:
        return src if group.file is None else readers[group.file][0]

    for group in groups:
        _check_mapped(reader_of(group), name_of(group), group)
    for j, group in enumerate(groups):
        spill = None if spill_dir is None else spill_dir / f"stream{j:02d}.f64"
        store, counts, source_hz, stats = _stream_group(
            reader_of(group), str(name_of(group)), group, recipe, chunk_size, spill
        )
        streams[group.label] = (group, store)
        per_topic[group.label] = counts
        source_rates[group.label] = source_hz
        field_stats[group.label] = stats
    for group, _ in streams.values():  # after every topic is read: a typo comes out first
        counts = per_topic[group.label]
        where = str(name_of(group))
        check_rate(where, group.topic, counts, recipe.rate_hz, recipe.quality, group.expected_hz)
    warnings = _check_variance(
        str(src), recipe, [g for g, _ in streams.values()], field_stats, name_of
    )
    units: dict[str, str] = getattr(reader, "stamp_units", {})  # tables: unit of each column
    stamp_units = {
        group.label: {"stamp_unit": units[col]}
        for group, _ in streams.values()
        if group.topic == ""
        and group.stamp not in ("header", "log")
        and (col := parse_stamp_arg(group.stamp, "").columns[0]) in units
    }
    runs = intersect_runs([store for _, store in streams.values()])
    if not runs:
        spans = ", ".join(f"{lbl} {c.first_ns}..{c.last_ns} ns" for lbl, c in per_topic.items())
        raise SchemaError(f"{src}: the topics do not overlap in time ({spans})")

    events: list[Event] = []
    events_found = True
    if recipe.events is not None and recipe.events.topic is not None:
        events, events_found = _events_from_topic(reader, src, recipe.events.topic)
    elif recipe.events is not None and recipe.events.label_column is not None:
        force = recipe.channels["force"]
        stamp = _stamp_arg(force, recipe)
        label_reader = reader if force.file is None else readers[force.file][1]
        events = _events_from_labels(
            label_reader, src, recipe.events.label_column, stamp, chunk_size
        )
    meta = _source_metadata(reader)

    min_len = min_segment_samples(recipe)
    kept = [(a, b) for a, b in runs if b - a >= min_len]
    short = [(a, b) for a, b in runs if b - a < min_len]
    if not kept:
        raise SchemaError(
            f"{src}: no segment of at least {min_len} samples at "
            f"{recipe.rate_hz:g} Hz (longest {max(b - a for a, b in runs)})"
        )
    P = recipe.period_ns
    kept_spans = [(a * P, b * P) for a, b in kept]
    outside = [e for e in events if not any(e.end_ns > a and e.start_ns < b for a, b in kept_spans)]
    quality = {
        "topics": {
            lbl: {
                **c.to_json(),
                "source_rate_hz": source_rates[lbl],
                # resampled samples of this topic; those outside the common grid are left out
                "grid_samples": streams[lbl][1].rows,
                **stamp_units.get(lbl, {}),
            }
            for lbl, c in per_topic.items()
        },
        "totals": total_counts(per_topic),
        "segments": len(kept),
        "short_segments_dropped": len(short),
        "short_segment_samples_dropped": int(sum(b - a for a, b in short)),
        "events": len(events),
        "events_outside_segments": len(outside),  # no kept segment overlaps them
        "events_topic_absent": not events_found,
        "grid_samples": int(sum(b - a for a, b in runs)),
        "low_variance_fields": len(warnings),
        "warnings": warnings,
        **(
            {"files": {str(path): sha256_file(path) for path, _ in readers.values()}}
            if readers
            else {}
        ),
    }
    return _Plan(src, digest, recipe, streams, kept, events, meta, quality)


def ingest_file(
    path: str | Path,
    recipe: Recipe,
    *,
    rate_hz: float | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    sha256: str | None = None,
) -> IngestResult:
    """Turn one source log into canonical segments at the recipe's (or the given) rate.

    The segments are held in memory (about 65 MB per GB of 1 kHz MCAP); `ingest_to_canonical`
    writes them to Parquet instead, with memory that does not grow with the file.
    Raises a PipelineError naming the file, topic/field and reason for bad input; recoverable
    oddities are counted in `IngestResult.quality`.
    """
    plan = _plan(
        path, recipe, rate_hz=rate_hz, chunk_size=chunk_size, sha256=sha256, spill_dir=None
    )
    segments = [next(plan.blocks(i, None)) for i in range(len(plan.kept))]
    return IngestResult(plan.src, plan.digest, segments, plan.quality)


def ingest_to_canonical(
    path: str | Path,
    recipe: Recipe,
    out_dir: str | Path,
    *,
    rate_hz: float | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    sha256: str | None = None,
    block_rows: int = BLOCK_ROWS,
) -> IngestResult:
    """Ingest one source log into canonical Parquet files `out_dir/segment<i>.parquet`.

    Same content as `ingest_file`, but memory stays flat in the file's size: the resampled
    streams are spilled to a temporary folder in `out_dir` (removed before returning) and each
    segment is written in blocks of `block_rows` samples (Parquet row groups). The result's
    `segments` is empty; `files` names the written files.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".spill-", dir=out) as spill:
        plan = _plan(
            path,
            recipe,
            rate_hz=rate_hz,
            chunk_size=chunk_size,
            sha256=sha256,
            spill_dir=Path(spill),
        )
        files = []
        for i in range(len(plan.kept)):
            with CanonicalWriter(out / f"segment{i:03d}.parquet") as writer:
                for block in plan.blocks(i, block_rows):
                    writer.write(block)
            files.append(writer.path)
    return IngestResult(plan.src, plan.digest, [], plan.quality, files)


def read_episode(
    path: str | Path, recipe: Recipe | str | Path, rate_hz: float | None = None
) -> EpisodeLog:
    """One source log (or canonical Parquet) as a canonical EpisodeLog with its events.

    Raises PipelineError when gaps split the log into several segments (use `ingest_file`).
    """
    src = Path(path)
    if src.suffix == ".parquet" and is_canonical(src):
        episode = read_canonical(src)
        stored = float(episode.metadata.get("rate_hz", 0.0))
        if rate_hz is not None and abs(stored - rate_hz) > 1e-9:
            raise PipelineError(
                f"{src}: canonical episode is at {stored:g} Hz, asked for {rate_hz:g} Hz"
            )
        return episode
    rec = recipe if isinstance(recipe, Recipe) else load_recipe(recipe)
    result = ingest_file(src, rec, rate_hz=rate_hz)
    if len(result.segments) != 1:
        gap = result.quality["totals"]["longest_gap_s"]
        raise PipelineError(
            f"{src}: gaps split the episode into {len(result.segments)} "
            f"segments (longest gap {gap:.3f} s > tolerance "
            f"{rec.quality.gap_tolerance_s:g} s); use pipeline.ingest.ingest_file"
        )
    return result.segments[0]


def iter_segments(results: list[IngestResult]) -> Iterator[EpisodeLog]:
    """All segments of several ingest results, in order."""
    for r in results:
        yield from r.segments


__all__ = [
    "INGEST_VERSION",
    "IngestResult",
    "episode_sha256",
    "ingest_file",
    "ingest_to_canonical",
    "is_canonical",
    "min_segment_samples",
    "read_canonical",
    "read_episode",
    "source_sha256",
    "write_canonical",
]
