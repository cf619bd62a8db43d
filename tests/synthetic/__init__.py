"""Synthetic logs for tests: a generator with a known force law and writers for every format.

`generator.make_episode` builds an EpisodeLog; `writers.write_*` put it into MCAP (ros2msg,
ros1msg, json), ROS1 bags, ROS2 bags (sqlite3, mcap), CSV and Parquet; `expected` says which
message fields hold which channels.
"""
