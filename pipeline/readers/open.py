"""Open a log by its suffix or layout: .mcap, .bag, ROS2 bag directory, .db3, .csv, .parquet."""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import ReaderError
from pipeline.readers.base import LogReader

SUFFIXES = (".mcap", ".bag", ".db3", ".csv", ".parquet", ".pq")
"""File suffixes `open_log` knows, besides ROS2 bag directories."""


def open_log(path: Path | str) -> LogReader:
    """Open `path` with the reader its suffix or layout calls for; ReaderError if none fits.

    .mcap: MCAP (ros2msg/ros1msg/json channels); .bag: ROS1 bag; a directory with metadata.yaml
    or a .db3 file: ROS2 bag; .csv/.parquet: table.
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
    if suffix in (".csv", ".parquet", ".pq"):
        from pipeline.readers.table import TableLogReader

        return TableLogReader(path)
    if not path.exists():
        raise ReaderError(f"file not found: {path}")
    raise ReaderError(
        f"unknown log format: {path} (expected .mcap, .bag, .db3, .csv, .parquet "
        "or a ROS2 bag directory)"
    )
