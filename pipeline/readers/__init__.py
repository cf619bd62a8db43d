"""Streaming readers of robot logs: MCAP, ROS1 bags, ROS2 bags, CSV and Parquet tables."""

from pipeline.readers.base import DEFAULT_CHUNK_SIZE, FieldChunk, LogReader, TopicInfo
from pipeline.readers.open import open_log

__all__ = ["DEFAULT_CHUNK_SIZE", "FieldChunk", "LogReader", "TopicInfo", "open_log"]
