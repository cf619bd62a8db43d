"""What a reader must give back for an episode written by `tests.synthetic.writers`.

Each geometry topic maps to its channel names in message field order, so a test can compare the
(N, K) values it decoded against `episode.stack(TOPIC_FIELDS[topic])` and stamps to `t_ns`.
"""

from __future__ import annotations

from typing import Any

from sim_collect.mcap_writer import POSE_TOPIC, TWIST_TOPIC, WRENCH_TOPIC

# topic -> (message attribute path, channel name), in field order
TOPIC_FIELDS: dict[str, tuple[tuple[str, str], ...]] = {
    WRENCH_TOPIC: (
        ("wrench.force.x", "force.x"),
        ("wrench.force.y", "force.y"),
        ("wrench.force.z", "force.z"),
        ("wrench.torque.x", "torque.x"),
        ("wrench.torque.y", "torque.y"),
        ("wrench.torque.z", "torque.z"),
    ),
    TWIST_TOPIC: (
        ("twist.linear.x", "lin_vel.x"),
        ("twist.linear.y", "lin_vel.y"),
        ("twist.linear.z", "lin_vel.z"),
        ("twist.angular.x", "ang_vel.x"),
        ("twist.angular.y", "ang_vel.y"),
        ("twist.angular.z", "ang_vel.z"),
    ),
    POSE_TOPIC: (
        ("pose.position.x", "pos.x"),
        ("pose.position.y", "pos.y"),
        ("pose.position.z", "pos.z"),
        ("pose.orientation.x", "quat.x"),
        ("pose.orientation.y", "quat.y"),
        ("pose.orientation.z", "quat.z"),
        ("pose.orientation.w", "quat.w"),
    ),
}
TOPIC_FRAMES: dict[str, str] = {WRENCH_TOPIC: "tool", TWIST_TOPIC: "tool", POSE_TOPIC: "world"}


def field(msg: Any, path: str) -> Any:
    """Follow a dotted path through attributes (decoded objects) or keys (JSON dicts)."""
    for part in path.split("."):
        msg = msg[part] if isinstance(msg, dict) else getattr(msg, part)
    return msg


def stamp_ns(msg: Any) -> int:
    """Header stamp of a decoded Stamped message in nanoseconds."""
    stamp = field(msg, "header.stamp")
    sec = stamp["sec"] if isinstance(stamp, dict) else stamp.sec
    nsec = stamp["nanosec"] if isinstance(stamp, dict) else stamp.nanosec
    return int(sec) * 1_000_000_000 + int(nsec)


def channel_names(topic: str) -> tuple[str, ...]:
    """Channel names of a geometry topic in message field order."""
    return tuple(name for _, name in TOPIC_FIELDS[topic])


__all__ = ["TOPIC_FIELDS", "TOPIC_FRAMES", "channel_names", "field", "stamp_ns"]
