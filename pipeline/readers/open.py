"""Open a log by its suffix or layout: .mcap, .bag, ROS2 bag directory, .db3, text tables
(.csv, .tsv, .txt, .dat), .parquet."""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import ReaderError
from pipeline.readers.base import LogReader
from pipeline.readers.layout import DEFAULT_LAYOUT, TEXT_SUFFIXES, TableLayout

SUFFIXES = (".mcap", ".bag", ".db3", *TEXT_SUFFIXES, ".parquet", ".pq")
"""File suffixes `open_log` knows, besides ROS2 bag directories."""


def open_log(path: Path | str, table: TableLayout = DEFAULT_LAYOUT) -> LogReader:
    """Open `path` with the reader its suffix or layout calls for; ReaderError if none fits.

    .mcap: MCAP (ros2msg/ros1msg/json channels); .bag: ROS1 bag; a directory with metadata.yaml
    or a .db3 file: ROS2 bag; .csv/.tsv/.txt/.dat (split as `table` says)/.parquet: table.
    """
    path = Path(path)
    if path.is_dir():
        from pipeline.readers.rosbag2 import Rosbag2LogReader

        return Rosbag2LogReader(path)
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        from pipeline.readers.mcap import McapLogReader

        return McapLogReader(path)
    if suffix == ".bag":
        from pipeline.readers.rosbag1 import Rosbag1LogReader

        return Rosbag1LogReader(path)
    if suffix == ".db3":
        from pipeline.readers.rosbag2 import Rosbag2LogReader

        return Rosbag2LogReader(path)
    if suffix in (*TEXT_SUFFIXES, ".parquet", ".pq"):
        from pipeline.readers.table import TableLogReader

        return TableLogReader(path, table)
    if not path.exists():
        raise ReaderError(f"file not found: {path}")
    raise ReaderError(
        f"unknown log format: {path} (expected .mcap, .bag, .db3, .csv, .tsv, .txt, .dat, "
        ".parquet or a ROS2 bag directory)"
    )
