"""CSV (pandas, in chunks) and Parquet (pyarrow, by record batch) tables as one-topic logs.

A table's only topic is "". Fields are column names. The stamp is a column (its unit declared
or inferred, see `pipeline.readers.stamps`), "secs+nsecs:<secs col>,<nsecs col>" for stamps
split in two integer columns, or "header": the first pair of columns named like
`[prefix]header.stamp.secs/nsecs` (or `sec/nanosec`), which is how ROS tools flatten a
message's header when they export CSV.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd
import pyarrow.parquet as pq  # type: ignore[import-untyped]

from pipeline.errors import ReaderError
from pipeline.readers.base import DEFAULT_CHUNK_SIZE, FieldChunk, TopicInfo
from pipeline.readers.cells import element_of, looks_like_sequence, split_cells
from pipeline.readers.guards import check_file, truncated
from pipeline.readers.layout import DEFAULT_LAYOUT, TableLayout, glued_separator
from pipeline.readers.stamps import (
    SPLIT_PREFIX,
    StampColumns,
    infer_int_unit,
    parse_stamp_arg,
    to_ns,
)

_NS = 1_000_000_000
_PAIRS = (("secs", "nsecs"), ("sec", "nanosec"))
I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]


class TableLogReader:
    """Reads a CSV or Parquet table; see `pipeline.readers.base.LogReader`."""

    def __init__(self, path: Path, layout: TableLayout = DEFAULT_LAYOUT) -> None:
        self.path = path
        self.layout = layout  # how a text table is split (ignored for Parquet)
        check_file(path)
        self._parquet = path.suffix.lower() in (".parquet", ".pq")
        self._csv_args = layout.read_csv_args(path.suffix)
        self.stamp_units: dict[str, str] = {}  # stamp column -> unit used (declared or inferred)
        self._columns, self._rows, self._metadata = self._read_header()

    def _read_header(self) -> tuple[list[str], int | None, dict[str, dict[str, str]]]:
        if self._parquet:
            try:
                meta = pq.ParquetFile(self.path).metadata
                schema = meta.schema.to_arrow_schema()
            except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
                raise truncated(self.path, exc) from None
            raw = schema.metadata or {}
            values = {
                k.decode(errors="replace"): v.decode(errors="replace")
                for k, v in raw.items()
                if k != b"ARROW:schema"
            }
            return list(schema.names), int(meta.num_rows), ({"parquet": values} if values else {})
        header_row = 0 if self.layout.header else None
        try:
            header = pd.read_csv(self.path, nrows=0, header=header_row, **self._csv_args)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            reason = str(exc).strip().splitlines()[0]
            raise ReaderError(f"cannot read CSV header of {self.path} ({reason})") from None
        columns = [str(c) for c in header.columns]
        if self.layout.names is not None:
            if len(self.layout.names) != len(columns):
                raise ReaderError(
                    f"{self.path.name} has {len(columns)} columns, table.names gives "
                    f"{len(self.layout.names)}"
                )
            columns = list(self.layout.names)
        self._check_last_line(len(columns))
        return columns, None, {}

    def _check_last_line(self, n_columns: int) -> None:
        """A CSV cut off mid-row ends in a row with fewer fields than the header: refuse it."""
        size = self.path.stat().st_size
        with self.path.open("rb") as stream:
            stream.seek(max(0, size - 65536))
            tail = stream.read().decode("utf-8", errors="replace")
        mark = self.layout.comment
        lines = [
            line
            for line in tail.splitlines()
            if line.strip() and not (mark and line.lstrip().startswith(mark))
        ]
        if len(lines) < 2 and size > 65536:
            return  # one very long row: nothing cheap to compare
        last = self.layout.split_line(lines[-1], self.path.suffix) if lines else []
        if len(last) < n_columns:
            raise ReaderError(
                f"truncated or damaged file: {self.path} (last row has {len(last)} of "
                f"{n_columns} fields)"
            )

    def topics(self) -> dict[str, TopicInfo]:
        """One topic named "" (the table); count is the row count (None for CSV until read)."""
        kind = "parquet" if self._parquet else "csv"
        return {"": TopicInfo(name="", msgtype="table", count=self._rows, encoding=kind)}

    def _stamp_columns(self, stamp: str) -> StampColumns:
        """The one or two columns that hold the stamp and its unit; ReaderError when absent."""
        if stamp == "log":
            raise ReaderError(
                f"table {self.path.name} has no log time; give a stamp column or "
                f"'{SPLIT_PREFIX}<secs col>,<nsecs col>'"
            )
        if stamp == "header":
            have = set(self._columns)
            for column in self._columns:
                for sec, nsec in _PAIRS:
                    if column.endswith(f"header.stamp.{sec}"):
                        other = column[: -len(sec)] + nsec
                        if other in have:
                            return StampColumns((column, other))
            raise ReaderError(
                f"table {self.path.name} has no header.stamp.secs/nsecs columns; give stamp "
                f"as a column or '{SPLIT_PREFIX}<secs col>,<nsecs col>'"
            )
        return parse_stamp_arg(stamp, self.path.name)

    def _check_columns(self, names: Sequence[str]) -> None:
        for name in names:
            if name not in self._columns and element_of(name, self._columns) is None:
                raise ReaderError(
                    f"column {name} not found in {self.path.name} "
                    f"(have: {', '.join(self._columns)}){self._layout_hint(name)}"
                )

    def _layout_hint(self, wanted: str) -> str:
        """What to set in the recipe's `table` when the header looks mis-split."""
        if self._parquet:
            return ""
        glued = glued_separator(self._columns, wanted)
        if glued is not None:
            return (
                f"; the header is one column of {glued!r}-separated names: "
                f"set table.separator: {glued}"
            )
        first = self._columns[0].lstrip() if self._columns else ""
        if first[:1] in ("#", "%", "/"):
            return (
                f"; the first line looks like a comment: set table.comment: {first[0]!r} "
                "or table.skip_rows"
            )
        if len(self._columns) == 1:
            return "; a header of one column: lines before it? set table.skip_rows"
        return ""

    def _source_columns(self, fields: Sequence[str]) -> list[str]:
        """The file's columns behind fields (the column of an element `col[i]`)."""
        out = []
        for f in fields:
            element = element_of(f, self._columns)
            out.append(f if element is None else element[0])
        return out

    def _frames(self, columns: list[str], chunk_size: int) -> Iterator[pd.DataFrame]:
        if self._parquet:
            try:
                for batch in pq.ParquetFile(self.path).iter_batches(
                    batch_size=chunk_size, columns=columns
                ):
                    yield batch.to_pandas()
            except (OSError, ValueError) as exc:
                raise truncated(self.path, exc) from None
            return
        names: dict[str, Any] = {
            "names": self._columns,
            "header": 0 if self.layout.header else None,
        }
        if self.layout.names is None and self.layout.header:
            names = {}
        try:
            with pd.read_csv(
                self.path, usecols=columns, chunksize=chunk_size, **names, **self._csv_args
            ) as frames:
                yield from frames
        except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as exc:
            raise ReaderError(f"cannot parse CSV {self.path}: {exc}".splitlines()[0]) from None

    def _numeric(self, frame: pd.DataFrame, name: str, row0: int) -> npt.NDArray[np.float64]:
        element = element_of(name, self._columns)
        if element is not None:
            base, i = element
            cells = split_cells(frame[base], base, self.path.name, row0)
            if i >= cells.shape[1]:
                raise ReaderError(
                    f"field {name} of {self.path.name}: column {base} holds {cells.shape[1]} "
                    f"values per cell ({base}[0]..{base}[{cells.shape[1] - 1}])"
                )
            return np.ascontiguousarray(cells[:, i])
        column = frame[name]
        if not pd.api.types.is_numeric_dtype(column.dtype):
            bad = next((v for v in column if not _is_number_text(v)), column.iloc[0])
            hint = (
                f"; address its elements as {name}[0], {name}[1], ..."
                if looks_like_sequence(bad)
                else ""
            )
            raise ReaderError(
                f"column {name} of {self.path.name} is not numeric "
                f"(rows {row0}..{row0 + len(column) - 1} hold e.g. {bad!r}){hint}"
            )
        return column.to_numpy(dtype=np.float64, na_value=np.nan)

    def _stamps(self, frame: pd.DataFrame, stamp: StampColumns, row0: int) -> I64:
        if len(stamp.columns) == 2:
            secs = self._integral(frame, stamp.columns[0], row0)
            nsecs = self._integral(frame, stamp.columns[1], row0)
            return secs * _NS + nsecs
        name = stamp.columns[0]
        column = frame[name]
        unit = stamp.unit or self.stamp_units.get(name)
        raw: I64 | F64
        if pd.api.types.is_integer_dtype(column.dtype):
            ints: I64 = column.to_numpy(dtype=np.int64)
            unit = unit or infer_int_unit(ints, name, self.path.name)
            raw = ints
        else:
            raw = self._numeric(frame, name, row0)
            unit = unit or "s"
        self.stamp_units[name] = unit  # the first chunk decides for the whole column
        return to_ns(raw, unit, stamp.rate_hz, name, self.path.name)

    def _integral(self, frame: pd.DataFrame, name: str, row0: int) -> npt.NDArray[np.int64]:
        column = frame[name]
        if pd.api.types.is_integer_dtype(column.dtype):
            return column.to_numpy(dtype=np.int64)
        values = self._numeric(frame, name, row0)
        if not np.all(np.isfinite(values)) or not np.all(values == np.round(values)):
            raise ReaderError(
                f"stamp column {name} of {self.path.name} holds empty or non-integer values"
            )
        return values.astype(np.int64)

    def read_fields(
        self,
        topic: str,
        fields: Sequence[str],
        *,
        stamp: str = "header",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> Iterator[FieldChunk]:
        """Chunks of the numeric columns `fields`, stamped by `stamp`, in row order.

        Topic, columns and stamp are checked here; values as each chunk is read.
        """
        if topic != "":
            raise ReaderError(f'{self.path.name} is a table: its topic is "" (asked for {topic})')
        if not fields:
            raise ReaderError(f"no fields asked for in {self.path.name}")
        if chunk_size < 1:
            raise ReaderError(f"chunk_size must be >= 1 (got {chunk_size})")
        fields = list(fields)
        stamp_columns = self._stamp_columns(stamp)
        self._check_columns([*fields, *stamp_columns.columns])
        return self._chunks(fields, stamp_columns, chunk_size)

    def _chunks(
        self, fields: list[str], stamp: StampColumns, chunk_size: int
    ) -> Iterator[FieldChunk]:
        wanted = list(dict.fromkeys([*self._source_columns(fields), *stamp.columns]))
        row0 = 0
        for frame in self._frames(wanted, chunk_size):
            if len(frame) == 0:
                continue
            values = np.stack([self._numeric(frame, f, row0) for f in fields], axis=1)
            yield FieldChunk(t_ns=self._stamps(frame, stamp, row0), values=values)
            row0 += len(frame)

    def read_json(self, topic: str) -> Iterator[tuple[int, dict[str, object]]]:
        """Tables hold no JSON topics."""
        raise ReaderError(f"{self.path.name} is a table and has no JSON topic {topic}")

    def metadata(self) -> dict[str, dict[str, str]]:
        """Parquet schema metadata under "parquet" (empty for CSV)."""
        return {name: dict(values) for name, values in self._metadata.items()}


def _is_number_text(value: object) -> bool:
    try:
        float(str(value))
    except ValueError:
        return False
    return True
