"""Open a log by its suffix or layout: .mcap, .bag, ROS2 bag directory, .db3, text tables
(.csv, .tsv, .txt, .dat), .parquet."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.errors import ReaderError
from pipeline.readers.base import LogReader
from pipeline.readers.layout import DEFAULT_LAYOUT, TEXT_SUFFIXES, TableLayout

if TYPE_CHECKING:
    from rosbags.typesys import Stores

SUFFIXES = (".mcap", ".bag", ".db3", *TEXT_SUFFIXES, ".parquet", ".pq")
"""File suffixes `open_log` knows, besides ROS2 bag directories."""


def open_log(
    path: Path | str, *, typestore: str | None = None, table: TableLayout = DEFAULT_LAYOUT
) -> LogReader:
    """Open `path` with the reader its suffix or layout calls for; ReaderError if none fits.

    .mcap: MCAP (ros2msg/ros1msg/json channels); .bag: ROS1 bag; a directory with metadata.yaml
    or a .db3 file: ROS2 bag; .csv/.tsv/.txt/.dat (split as `table` says)/.parquet: table.
    `typestore` (a rosbags Stores value such as "ros2_foxy") decodes bag types without a stored
    definition; None: the reader's default.
    """
    path = Path(path)
    if path.is_dir() or path.suffix.lower() in (".bag", ".db3"):
        return _open_bag(path, _store(typestore))
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        from pipeline.readers.mcap import McapLogReader

        return McapLogReader(path)
    if suffix in (*TEXT_SUFFIXES, ".parquet", ".pq"):
        from pipeline.readers.table import TableLogReader

        return TableLogReader(path, table)
    if not path.exists():
        raise ReaderError(f"file not found: {path}")
    raise ReaderError(
        f"unknown log format: {path} (expected .mcap, .bag, .db3, .csv, .tsv, .txt, .dat, "
        ".parquet or a ROS2 bag directory)"
    )


def _store(typestore: str | None) -> Stores | None:
    """The rosbags store named `typestore`; ReaderError for a name rosbags does not know."""
    if typestore is None:
        return None
    from rosbags.typesys import Stores

    try:
        return Stores(typestore)
    except ValueError:
        names = ", ".join(s.value for s in Stores if s is not Stores.EMPTY)
        raise ReaderError(f"unknown type store {typestore!r} (have: {names})") from None


def _open_bag(path: Path, store: Stores | None) -> LogReader:
    """A ROS1 bag (.bag) or a ROS2 bag (directory or .db3)."""
    if path.suffix.lower() == ".bag" and not path.is_dir():
        from pipeline.readers.rosbag1 import Rosbag1LogReader

        return Rosbag1LogReader(path, store)
    from pipeline.readers.rosbag2 import Rosbag2LogReader

    return Rosbag2LogReader(path, store)
