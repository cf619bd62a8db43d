"""What a log holds, like `ros2 bag info`: topics, types, counts, rates, time span, readability.

Every topic is read to the end through the public reader API (`pipeline.readers.open_log`), so
"readable" means that the pipeline's own reader decodes every message of it: one numeric field
per message (the first numeric leaf of the message type, or the fields a recipe maps), or the
JSON objects of a JSON topic. Tables (CSV, Parquet) list their columns as topics.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ReaderError
from pipeline.log_types import numeric_leaf, type_definitions
from pipeline.readers import FieldChunk, LogReader, open_log
from pipeline.recipe import ChannelSpec, Recipe

_NS = 1_000_000_000
TABLE_STAMPS = ("t_ns", "stamp", "timestamp", "time", "t")
"""Column names tried (in order) as a table's stamp after header.stamp.secs/nsecs pairs."""


@dataclass
class TopicSummary:
    """One topic (or table column): type, messages read, time span, rate and readability.

    `messages` is the count read (the declared count when the topic could not be read);
    `declared` the count the file's index states (None when it states none).
    """

    topic: str
    type: str
    messages: int | None
    rate_hz: float | None
    readable: bool | None
    encoding: str = ""
    declared: int | None = None
    start_ns: int | None = None
    end_ns: int | None = None
    stamp: str = "log"
    fields: list[str] = field(default_factory=list)
    reason: str | None = None
    channels: list[str] = field(default_factory=list)


@dataclass
class LogSummary:
    """The whole log: format, overall time span and its topics in name order."""

    path: str
    format: str
    start_ns: int | None
    end_ns: int | None
    duration_s: float | None
    topics: list[TopicSummary]
    metadata: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able dict (the `forcewatch info --json` output)."""
        return asdict(self)


def log_format(path: Path) -> str:
    """Format name of a log as `open_log` reads it: mcap, ros1, ros2, csv or parquet."""
    if path.is_dir() or path.suffix.lower() == ".db3":
        return "ros2"
    suffix = path.suffix.lower()
    names = {
        ".mcap": "mcap",
        ".bag": "ros1",
        ".csv": "csv",
        ".parquet": "parquet",
        ".pq": "parquet",
    }
    return names.get(suffix, suffix.lstrip(".") or "unknown")


def summarize_log(path: Path | str, recipe: Recipe | None = None) -> LogSummary:
    """Open `path`, read every topic once and summarise it; ReaderError when it cannot be opened.

    With a recipe, the topics (columns) it maps are read with its fields and stamps and list the
    channels they give; a mapped topic the log lacks is listed as not readable.
    """
    path = Path(path)
    reader = open_log(path)
    fmt = log_format(path)
    if fmt in ("csv", "parquet"):
        topics = _table_topics(reader, path, recipe)
    else:
        topics = _message_topics(reader, path, fmt, recipe)
    starts = [t.start_ns for t in topics if t.start_ns is not None]
    ends = [t.end_ns for t in topics if t.end_ns is not None]
    start, end = (min(starts), max(ends)) if starts else (None, None)
    return LogSummary(
        path=str(path),
        format=fmt,
        start_ns=start,
        end_ns=end,
        duration_s=None if start is None or end is None else (end - start) / _NS,
        topics=topics,
        metadata=sorted(reader.metadata()),
    )


# -- reading ----------------------------------------------------------------------------------
def _span(chunks: Iterable[FieldChunk]) -> tuple[int, int | None, int | None]:
    """(messages, first stamp, last stamp) over the chunks; stamps as min and max."""
    n, lo, hi = 0, None, None
    for chunk in chunks:
        if len(chunk) == 0:
            continue
        n += len(chunk)
        a, b = int(np.min(chunk.t_ns)), int(np.max(chunk.t_ns))
        lo = a if lo is None else min(lo, a)
        hi = b if hi is None else max(hi, b)
    return n, lo, hi


def _json_span(
    items: Iterator[tuple[int, dict[str, object]]],
) -> tuple[int, int | None, int | None]:
    stamps = [t for t, _ in items]
    return len(stamps), (min(stamps) if stamps else None), (max(stamps) if stamps else None)


def _rate(n: int | None, start: int | None, end: int | None) -> float | None:
    if n is None or n < 2 or start is None or end is None or end <= start:
        return None
    return (n - 1) * _NS / (end - start)


def _read_into(summary: TopicSummary, read: Any) -> None:
    """Run `read()` -> (n, start, end) and fill the summary; a ReaderError makes it unreadable."""
    try:
        n, start, end = read()
    except ReaderError as exc:
        summary.readable, summary.reason = False, str(exc)
        summary.messages = summary.declared
        return
    summary.readable = True
    summary.messages, summary.start_ns, summary.end_ns = n, start, end
    summary.rate_hz = _rate(n, start, end)


def _stamp_arg(spec: ChannelSpec, recipe: Recipe) -> str:
    if spec.stamp is None:
        return recipe.stamp
    return spec.stamp if isinstance(spec.stamp, str) else spec.stamp.reader_arg()


def _recipe_uses(recipe: Recipe | None) -> dict[str, list[tuple[str, ChannelSpec]]]:
    """Topic (or table column) -> the recipe's (channel name, spec) pairs that read it."""
    uses: dict[str, list[tuple[str, ChannelSpec]]] = {}
    if recipe is None:
        return uses
    for name, spec in [*recipe.channels.items(), *recipe.extras.items()]:
        uses.setdefault(spec.topic, []).append((name, spec))
    return uses


# -- message logs (MCAP, bags) ----------------------------------------------------------------
def _message_topics(
    reader: LogReader, path: Path, fmt: str, recipe: Recipe | None
) -> list[TopicSummary]:
    infos = reader.topics()
    uses = _recipe_uses(recipe)
    events = recipe.events.topic if recipe is not None and recipe.events is not None else None
    definitions = None
    json_reason: str | None = None
    out: list[TopicSummary] = []
    for name in sorted(set(infos) | set(uses) | ({events} if events else set())):
        info = infos.get(name)
        summary = TopicSummary(
            topic=name,
            type=info.msgtype if info else "",
            messages=info.count if info else 0,
            rate_hz=None,
            readable=None,
            encoding=info.encoding if info else "",
            declared=info.count if info else None,
        )
        out.append(summary)
        if info is None:
            summary.messages = 0
            summary.channels = [c for c, _ in uses.get(name, [])] + (
                ["events"] if name == events else []
            )
            if name == events and name not in uses:  # ingest reads such a log as all normal
                summary.reason = f"topic {name} not in {path.name}: no events, all samples normal"
                continue
            summary.readable = False
            have = ", ".join(sorted(infos)) or "no topics"
            summary.reason = f"topic {name} not found in {path.name} (have: {have})"
            continue
        if name in uses and recipe is not None:
            _read_recipe_topic(reader, summary, uses[name], recipe)
            continue
        if name == events or _is_json(info.encoding, info.msgtype):
            summary.channels = ["events"] if name == events else []
            _read_into(summary, lambda t=name: _json_span(reader.read_json(t)))
            if summary.readable or name == events:
                continue
            json_reason = summary.reason  # a String that is not JSON: probe a numeric field
            summary.reason, summary.readable = None, None
        if definitions is None:
            definitions = type_definitions(path, fmt)
        leaf = numeric_leaf(definitions, info.msgtype, mcap_ros1=info.encoding == "ros1msg")
        if leaf is None:
            summary.reason = f"{info.msgtype} has no numeric field to read"
            if _is_json(info.encoding, info.msgtype):
                summary.reason += f", and is not JSON ({json_reason})"
            continue
        summary.fields = [leaf]
        _read_into(summary, lambda t=name, f=leaf: _span(reader.read_fields(t, [f], stamp="log")))
    return out


def _is_json(encoding: str, msgtype: str) -> bool:
    return encoding == "json" or msgtype == "std_msgs/msg/String"


def _read_recipe_topic(
    reader: LogReader,
    summary: TopicSummary,
    uses: list[tuple[str, ChannelSpec]],
    recipe: Recipe,
) -> None:
    """Read a topic with the fields and stamp(s) the recipe gives it; all must read."""
    summary.channels = [name for name, _ in uses]
    by_stamp: dict[str, list[str]] = {}
    for _, spec in uses:
        by_stamp.setdefault(_stamp_arg(spec, recipe), []).extend(spec.fields)
    stamp, fields = next(iter(by_stamp.items()))
    summary.stamp = stamp
    summary.fields = list(dict.fromkeys(f for fs in by_stamp.values() for f in fs))

    def read() -> tuple[int, int | None, int | None]:
        result = _span(reader.read_fields(summary.topic, list(dict.fromkeys(fields)), stamp=stamp))
        for other, more in list(by_stamp.items())[1:]:
            _span(reader.read_fields(summary.topic, list(dict.fromkeys(more)), stamp=other))
        return result

    _read_into(summary, read)


# -- tables (CSV, Parquet) --------------------------------------------------------------------
def _table_columns(path: Path) -> dict[str, str]:
    """Column name -> dtype name of a table (CSV: as pandas infers it from the first rows)."""
    if path.suffix.lower() == ".csv":
        import pandas as pd

        try:
            frame = pd.read_csv(path, nrows=1000)
        except (ValueError, UnicodeDecodeError) as exc:  # pandas' parser errors are ValueErrors
            raise ReaderError(f"cannot read CSV header of {path} ({exc})") from None
        return {str(c): str(t) for c, t in frame.dtypes.items()}
    import pyarrow.parquet as pq  # type: ignore[import-untyped]

    try:
        schema = pq.read_schema(path)
    except (OSError, ValueError) as exc:
        raise ReaderError(f"truncated or damaged file: {path} ({exc})") from None
    return {str(n): str(t) for n, t in zip(schema.names, schema.types, strict=True)}


def _table_stamp(reader: LogReader, columns: dict[str, str]) -> str | None:
    """The stamp a table's columns are read with when no recipe says: header pair or a name."""
    numeric = [c for c, t in columns.items() if _numeric_dtype(t)]
    if not numeric:
        return None
    try:
        next(iter(reader.read_fields("", numeric[:1], stamp="header", chunk_size=1)), None)
        return "header"
    except ReaderError:
        pass
    lowered = {c.lower(): c for c in numeric}
    for name in TABLE_STAMPS:
        if name in lowered:
            return lowered[name]
    return None


def _numeric_dtype(dtype: str) -> bool:
    return dtype.startswith(("int", "uint", "float", "double", "bool"))


def _table_topics(reader: LogReader, path: Path, recipe: Recipe | None) -> list[TopicSummary]:
    columns = _table_columns(path)
    uses = _recipe_uses(recipe)
    rows = reader.topics()[""].count
    stamp_of: dict[str, str] = {}
    if recipe is not None:
        for _, spec in uses.get("", []):
            for f in spec.fields:
                stamp_of.setdefault(f, _stamp_arg(spec, recipe))
    default = next(iter(stamp_of.values()), None) or _table_stamp(reader, columns)
    # Without a stamp column the rows are counted against any integer column (ints read as ns).
    counter = default or next((c for c, t in columns.items() if t.startswith(("int", "uint"))), "")
    label = recipe.events.label_column if recipe and recipe.events else None
    out: list[TopicSummary] = []
    for name, dtype in columns.items():
        out.append(
            TopicSummary(
                topic=name,
                type=dtype,
                messages=rows,
                rate_hz=None,
                readable=None,
                encoding=path.suffix.lower().lstrip("."),
                declared=rows,
                stamp=stamp_of.get(name, default or counter or name),
                fields=[name],
                channels=[c for c, s in uses.get("", []) if name in s.fields]
                + (["events"] if name == label else []),
            )
        )
    missing = {f for _, s in uses.get("", []) for f in s.fields} - set(columns)
    for name in sorted(missing):
        out.append(
            TopicSummary(
                topic=name,
                type="",
                messages=0,
                rate_hz=None,
                readable=False,
                stamp=stamp_of.get(name, ""),
                fields=[name],
                reason=f"column {name} not found in {path.name}",
                channels=[c for c, s in uses.get("", []) if name in s.fields],
            )
        )
    _read_columns(reader, [t for t in out if t.readable is None], timed=default is not None)
    return out


def _read_columns(reader: LogReader, topics: list[TopicSummary], timed: bool) -> None:
    """Read numeric-looking columns together per stamp, the rest (and failures) one by one."""
    groups: dict[str, list[TopicSummary]] = {}
    for t in topics:
        if _numeric_dtype(t.type) and t.stamp not in ("", t.topic):
            groups.setdefault(t.stamp, []).append(t)
    single = [t for t in topics if not any(t in g for g in groups.values())]
    for stamp, group in groups.items():
        try:
            n, start, end = _span(reader.read_fields("", [t.topic for t in group], stamp=stamp))
        except ReaderError:
            single.extend(group)
            continue
        for t in group:
            t.readable, t.messages, t.start_ns, t.end_ns = True, n, start, end
            t.rate_hz = _rate(n, start, end)
    for t in single:
        _read_into(t, lambda t=t: _span(reader.read_fields("", [t.topic], stamp=t.stamp)))
    rows = max((t.messages or 0 for t in topics if t.readable), default=None)
    for t in topics:
        if t.messages is None:  # CSV: the row count is known once any column was read
            t.messages = rows
    if not timed:  # no stamp column: rows counted, no time span
        for t in topics:
            t.start_ns = t.end_ns = t.rate_hz = None
            t.stamp = ""
