"""Compile dotted field paths into fast getters on decoded messages, and fill FieldChunks.

Decoded messages come from the libraries' decoders: mcap_ros2 and genpy objects (``__slots__``),
rosbags dataclasses, or JSON dicts. A path is checked once on the first message of each message
type, so the per-message work is one C-level ``attrgetter`` call where the path allows it.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import numpy as np

from pipeline.errors import ReaderError
from pipeline.readers.base import FieldChunk
from pipeline.readers.stamps import SPLIT_PREFIX, UNIT_NS, parse_stamp_arg

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
_INDEX = re.compile(r"\[(\d+)\]")
_NS = 1_000_000_000

Getter = Callable[[Any], Any]


@dataclass(frozen=True)
class Where:
    """Where a path is looked up, for error messages: file name, topic and message type."""

    file: str
    topic: str
    msgtype: str

    def __str__(self) -> str:
        return f"{self.msgtype} on {self.topic} in {self.file}"


LOG, SPLIT, COMPUTED = 0, 1, 2
"""Stamp modes: the log time; (sec, nanosec) appended to each row; computed per message."""


@dataclass(frozen=True)
class FieldAccess:
    """Getters compiled for one message type.

    ``row(msg)`` gives the k field values, followed by (sec, nanosec) in mode SPLIT, so one
    C-level call reads a message; in mode COMPUTED ``stamp(msg)`` gives the stamp in ns.
    """

    row: Getter
    mode: int
    stamp: Callable[[Any], int] | None = None


def member_names(obj: object) -> list[str]:
    """Names of the fields of a decoded message or JSON object (empty for a scalar)."""
    if isinstance(obj, dict):
        return [str(k) for k in obj]
    if dataclasses.is_dataclass(obj):
        return [f.name for f in dataclasses.fields(obj) if not f.name.startswith("_")]
    slots = getattr(type(obj), "__slots__", None)
    if isinstance(slots, list | tuple):
        return [str(s) for s in slots if not str(s).startswith("_")]
    return []


def _parse(path: str) -> list[str | int]:
    """Split "a.b[2].c" into ["a", "b", 2, "c"]; ReaderError when a segment is malformed."""
    steps: list[str | int] = []
    for segment in path.split("."):
        match = _SEGMENT.match(segment)
        if match is None:
            raise ReaderError(f"malformed field path {path!r} (segment {segment!r})")
        steps.append(match.group(1))
        steps.extend(int(i) for i in _INDEX.findall(match.group(2)))
    return steps


def _step(obj: object, step: str | int) -> object:
    if isinstance(step, int):
        return obj[step]  # type: ignore[index]
    if isinstance(obj, dict):
        return obj[step]
    return getattr(obj, step)


def _resolve(sample: object, path: str, where: Where) -> object:
    """Follow `path` in `sample`; ReaderError naming the type and the fields there if it fails."""
    obj = sample
    done: list[str] = []
    for step in _parse(path):
        try:
            obj = _step(obj, step)
        except (AttributeError, KeyError, TypeError):
            prefix = ".".join(done) or "the message"
            have = ", ".join(member_names(obj)) or "no fields"
            raise ReaderError(f"field {path} not found in {where} ({prefix} has: {have})") from None
        except IndexError:
            prefix = ".".join(done)
            size = len(obj)  # type: ignore[arg-type]
            raise ReaderError(
                f"field {path} not found in {where} ({prefix} has {size} elements)"
            ) from None
        done.append(f"[{step}]" if isinstance(step, int) else step)
    return obj


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, str)


def _describe(value: object) -> str:
    names = member_names(value)
    if names:
        return f"a message with fields {', '.join(names)}"
    if isinstance(value, list | tuple | np.ndarray):
        return f"a sequence of {len(value)}; index it as field[i]"
    return type(value).__name__


def _path_getter(path: str) -> Getter:
    steps = _parse(path)

    def get(msg: object) -> object:
        obj = msg
        for step in steps:
            obj = _step(obj, step)
        return obj

    return get


def _plain(sample: object, paths: Sequence[str]) -> bool:
    """True when every path is attributes only, so one `attrgetter` reads them all."""
    return not isinstance(sample, dict) and all("[" not in p for p in paths)


def _row_getter(sample: object, paths: Sequence[str]) -> Getter:
    if _plain(sample, paths):
        if len(paths) == 1:
            single = attrgetter(paths[0])
            return lambda msg: (single(msg),)
        return attrgetter(*paths)
    getters = [_path_getter(p) for p in paths]
    return lambda msg: tuple(g(msg) for g in getters)


def compile_access(sample: object, fields: Sequence[str], stamp: str, where: Where) -> FieldAccess:
    """Check `fields` and `stamp` on `sample` and compile the getters for its message type.

    `stamp` is "log", "header" (header.stamp) or a field path holding a Time (sec/nanosec or
    secs/nsecs), int nanoseconds or float seconds; `unit=<unit>[@<rate_hz>]:<path>` (a recipe's
    `stamp: {field: path, unit: ms}`) reads a number field in that unit (`index`: a sample
    counter at rate_hz).
    """
    if not fields:
        raise ReaderError(f"no fields asked for on {where.topic} in {where.file}")
    for path in fields:
        value = _resolve(sample, path, where)
        if not _is_number(value):
            raise ReaderError(f"field {path} of {where} is not numeric ({_describe(value)})")
    if stamp == "log":
        return FieldAccess(_row_getter(sample, fields), LOG)
    if stamp.startswith("unit="):
        return FieldAccess(
            _row_getter(sample, fields), COMPUTED, _unit_getter(sample, stamp, where)
        )
    if stamp.startswith(SPLIT_PREFIX):
        raise ReaderError(f"stamp {stamp!r} of {where}: secs + nsecs stamps are for tables")
    parts = _time_parts(sample, stamp, where)
    if parts is not None and _plain(sample, [*fields, *parts]):
        return FieldAccess(_row_getter(sample, [*fields, *parts]), SPLIT)
    return FieldAccess(_row_getter(sample, fields), COMPUTED, _stamp_getter(sample, stamp, where))


def _stamp_path(sample: object, stamp: str, where: Where) -> tuple[str, object]:
    path = "header.stamp" if stamp == "header" else stamp
    try:
        value = _resolve(sample, path, where)
    except ReaderError:
        if stamp != "header":
            raise
        have = ", ".join(member_names(sample)) or "no fields"
        raise ReaderError(
            f"{where} has no header stamp (the message has: {have}); use stamp 'log'"
        ) from None
    return path, value


def _time_parts(sample: object, stamp: str, where: Where) -> tuple[str, str] | None:
    """The (sec, nanosec) paths when the stamp is a Time message, else None."""
    path, value = _stamp_path(sample, stamp, where)
    names = set(member_names(value))
    for sec, nsec in (("sec", "nanosec"), ("secs", "nsecs")):
        if {sec, nsec} <= names:
            return f"{path}.{sec}", f"{path}.{nsec}"
    return None


def _stamp_getter(sample: object, stamp: str, where: Where) -> Callable[[Any], int]:
    """A per-message getter of the stamp in ns (JSON Times, int ns or float s fields)."""
    path, value = _stamp_path(sample, stamp, where)
    names = set(member_names(value))
    get = _path_getter(path)
    for sec, nsec in (("sec", "nanosec"), ("secs", "nsecs")):
        if {sec, nsec} <= names:
            return _time_getter(get, sec, nsec)
    if isinstance(value, int | np.integer) and not isinstance(value, bool):
        return lambda msg: int(get(msg))
    if isinstance(value, float | np.floating):
        return lambda msg: round(float(get(msg)) * _NS)
    raise ReaderError(f"stamp field {path} of {where} is not a time ({_describe(value)})")


def _unit_getter(sample: object, stamp: str, where: Where) -> Callable[[Any], int]:
    """A per-message getter of the stamp in ns of a number field in a declared unit."""
    spec = parse_stamp_arg(stamp, where.file)
    (path,) = spec.columns
    value = _resolve(sample, path, where)
    if not _is_number(value):
        raise ReaderError(f"stamp field {path} of {where} is not a number ({_describe(value)})")
    get = _path_getter(path)
    if spec.unit == "index":
        assert spec.rate_hz is not None
        period_ns = _NS / spec.rate_hz
        return lambda msg: round(float(get(msg)) * period_ns)
    assert spec.unit is not None
    scale = UNIT_NS[spec.unit]
    if isinstance(value, int | np.integer):
        return lambda msg: int(get(msg)) * scale
    return lambda msg: round(float(get(msg)) * scale)


def _time_getter(get: Getter, sec: str, nsec: str) -> Callable[[Any], int]:
    """Stamp in ns of the Time (message or JSON object) that `get` returns."""
    sec_of, nsec_of = _path_getter(sec), _path_getter(nsec)

    def time_ns(msg: object) -> int:
        time = get(msg)
        return int(sec_of(time)) * _NS + int(nsec_of(time))

    return time_ns


def check_request(fields: Sequence[str], chunk_size: int, topic: str, file: str) -> None:
    """Refuse an empty field list, a malformed field path or a chunk size below 1, up front."""
    if not fields:
        raise ReaderError(f"no fields asked for on {topic} in {file}")
    for path in fields:
        _parse(path)
    if chunk_size < 1:
        raise ReaderError(f"chunk_size must be >= 1 (got {chunk_size})")


def fill_chunks(
    items: Iterable[tuple[int, object, Hashable]],
    access_for: Callable[[Hashable, object], FieldAccess],
    fields: Sequence[str],
    where: Callable[[Hashable], Where],
    chunk_size: int,
) -> Iterator[FieldChunk]:
    """Turn (log time ns, decoded message, type key) items into FieldChunks of `chunk_size`.

    `access_for(key, first_message)` compiles the getters once per key (a connection or schema).
    """
    cache: dict[Hashable, FieldAccess] = {}
    rows: list[tuple[Any, ...]] = []
    stamps: list[int] = []
    key: Hashable = None
    last: Hashable = object()
    mode = -1
    row: Getter = tuple
    stamp: Callable[[Any], int] | None = None
    count = 0
    try:
        for log_time, msg, key in items:
            if key != last:
                access = cache.get(key)
                if access is None:
                    access = cache[key] = access_for(key, msg)
                if mode not in (-1, access.mode):
                    raise ReaderError(
                        f"message types on {where(key).topic} in "
                        f"{where(key).file} keep their stamps differently"
                    )
                row, mode, stamp, last = access.row, access.mode, access.stamp, key
            rows.append(row(msg))
            if mode == LOG:
                stamps.append(log_time)
            elif stamp is not None:
                stamps.append(stamp(msg))
            if len(rows) == chunk_size:
                yield _chunk(stamps, rows, fields, mode, where(key), count)
                count += len(rows)
                rows = []
                stamps = []
    except (AttributeError, KeyError, IndexError, TypeError) as exc:
        raise ReaderError(
            f"message {count + len(rows)} of {where(key)} lacks a field of "
            f"{', '.join(fields)} ({type(exc).__name__}: {exc})"
        ) from None
    if rows:
        yield _chunk(stamps, rows, fields, mode, where(key), count)


def _chunk(
    stamps: list[int],
    rows: list[tuple[Any, ...]],
    fields: Sequence[str],
    mode: int,
    where: Where,
    first: int,
) -> FieldChunk:
    k = len(fields)
    try:
        table = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
    except (TypeError, ValueError):
        for i, values in enumerate(rows):
            for name, value in zip(fields, values[:k], strict=True):
                if not _is_number(value):
                    raise ReaderError(
                        f"field {name} of {where} is not numeric in message {first + i} "
                        f"({_describe(value)})"
                    ) from None
        raise
    if mode == SPLIT:
        # sec < 2**53 and nanosec < 1e9 are exact in float64, so the stamp is exact.
        t_ns = table[:, k].astype(np.int64) * _NS + table[:, k + 1].astype(np.int64)
        return FieldChunk(t_ns=t_ns, values=np.ascontiguousarray(table[:, :k]))
    return FieldChunk(t_ns=np.array(stamps, dtype=np.int64), values=table)
