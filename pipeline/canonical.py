"""Canonical episodes as Parquet (DESIGN.md contract 2): channel columns, label and event on a
uniform grid, with schema metadata (source file and its sha256, rate, recipe hash, frames,
units, events, the episode's metadata). Written atomically (temp + rename): whole
(`write_canonical`) or block by block as row groups (`CanonicalWriter`), so that a long episode
never has to be in memory at once.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from forcewatch.base.files import AtomicFile, atomic_write_bytes
from pipeline.episode import EpisodeLog, Event
from pipeline.errors import ReaderError, SchemaError
from pipeline.schema import CHANNELS_BY_NAME, EVENT_COLUMN, TIME_COLUMN

CANONICAL_KEY = b"forcewatch.canonical"
CANONICAL_FORMAT = "forcewatch.canonical"


def _arrow() -> tuple[Any, Any]:
    # pyarrow ships no type information; use it through Any.
    return importlib.import_module("pyarrow"), importlib.import_module("pyarrow.parquet")


def _table(episode: EpisodeLog, where: str) -> Any:
    """The episode as a pyarrow Table with the canonical schema metadata."""
    pa, _ = _arrow()
    episode.validate(where)  # unknown columns would otherwise be left out silently
    names = [c for c in CHANNELS_BY_NAME if c in episode.columns]
    table = pa.table(
        {
            TIME_COLUMN: pa.array(np.asarray(episode.t_ns, np.int64)),
            **{n: pa.array(np.asarray(episode.columns[n], np.float64)) for n in names},
            "label": pa.array(episode.labels()),
            EVENT_COLUMN: pa.array(episode.event_names(), type=pa.string()),
        }
    )
    meta = {
        "format": CANONICAL_FORMAT,
        "version": 1,
        "source": episode.metadata.get("source"),
        "sha256": episode.metadata.get("sha256"),
        "rate_hz": episode.metadata.get("rate_hz"),
        "recipe_hash": episode.metadata.get("recipe_hash"),
        "frames": {n: CHANNELS_BY_NAME[n].frame.value for n in names},
        "units": {n: CHANNELS_BY_NAME[n].unit for n in names},
        "events": [e.to_json() for e in episode.events],
        "metadata": episode.metadata,
    }
    return table.replace_schema_metadata({CANONICAL_KEY: json.dumps(meta, default=str)})


def write_canonical(path: str | Path, episode: EpisodeLog) -> Path:
    """Write a canonical episode as Parquet with schema metadata; atomic (temp + rename)."""
    pa, pq = _arrow()
    out = Path(path)
    table = _table(episode, str(out))
    sink = pa.BufferOutputStream()  # one episode is a few MB: write in memory, then atomically
    pq.write_table(table, sink)
    atomic_write_bytes(out, sink.getvalue().to_pybytes())
    return out


class CanonicalWriter:
    """Write one canonical episode block by block (one Parquet row group each); atomic.

    Every block is an EpisodeLog of consecutive samples carrying the whole episode's events and
    metadata (the schema metadata, identical for all blocks). The file is written under a
    temporary name and renamed into place by `close`; leaving the `with` block by an exception
    removes it.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._atomic = AtomicFile(self.path)
        self._writer: Any = None
        self.rows = 0

    def write(self, block: EpisodeLog) -> None:
        """Append a block of samples (after all earlier blocks' stamps)."""
        _, pq = _arrow()
        table = _table(block, f"{self.path} rows {self.rows}..")
        if self._writer is None:
            self._writer = pq.ParquetWriter(str(self._atomic.tmp), table.schema)
        self._writer.write_table(table)
        self.rows += len(block)

    def close(self) -> Path:
        """Finish the file and rename it into place."""
        if self._writer is None:
            raise SchemaError(f"{self.path}: episode has no samples")
        self._writer.close()
        return self._atomic.commit()

    def abort(self) -> None:
        """Drop the unfinished file."""
        if self._writer is not None:
            self._writer.close()
        self._atomic.abort()

    def __enter__(self) -> CanonicalWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _canonical_meta(path: Path) -> dict[str, Any] | None:
    _, pq = _arrow()
    try:
        schema = pq.read_schema(path)
    except (OSError, ValueError) as exc:
        raise ReaderError(f"{path}: not a readable Parquet file ({exc})") from None
    raw = (schema.metadata or {}).get(CANONICAL_KEY)
    return None if raw is None else dict(json.loads(raw))


def is_canonical(path: str | Path) -> bool:
    """Whether a Parquet file is a canonical episode written by `write_canonical`."""
    return _canonical_meta(Path(path)) is not None


def read_canonical(path: str | Path) -> EpisodeLog:
    """Read a canonical episode Parquet back into an EpisodeLog (columns, events, metadata)."""
    _, pq = _arrow()
    src = Path(path)
    meta = _canonical_meta(src)
    if meta is None or meta.get("format") != CANONICAL_FORMAT:
        raise SchemaError(
            f"{src}: not a canonical episode (schema metadata {CANONICAL_KEY.decode()!r} missing)"
        )
    table = pq.read_table(src)
    t_ns = np.asarray(table.column(TIME_COLUMN).to_numpy(), dtype=np.int64)
    columns = {
        n: np.asarray(table.column(n).to_numpy(), dtype=np.float64)
        for n in table.column_names
        if n in CHANNELS_BY_NAME and n != "label"
    }
    episode = EpisodeLog(
        t_ns=t_ns,
        columns=columns,
        events=[Event.from_json(e) for e in meta["events"]],
        metadata=dict(meta["metadata"]),
    )
    episode.validate(str(src))
    return episode


__all__ = [
    "CANONICAL_FORMAT",
    "CANONICAL_KEY",
    "CanonicalWriter",
    "is_canonical",
    "read_canonical",
    "write_canonical",
]
