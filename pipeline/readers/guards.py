"""File-level checks every reader runs first: the path exists and is not a 0-byte file."""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import ReaderError


def check_file(path: Path) -> None:
    """Raise ReaderError when `path` is missing, not a file, or 0 bytes long."""
    if not path.exists():
        raise ReaderError(f"file not found: {path}")
    if not path.is_file():
        raise ReaderError(f"not a file: {path}")
    if path.stat().st_size == 0:
        raise ReaderError(f"empty file (0 bytes): {path}")


def truncated(path: Path, exc: BaseException) -> ReaderError:
    """The error for a file that ends early or whose index is damaged."""
    reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return ReaderError(f"truncated or damaged file: {path} ({reason})")


def topic_not_found(topic: str, file: str, have: list[str]) -> ReaderError:
    """The error for a topic the log does not hold, listing the topics it has."""
    listing = ", ".join(sorted(have)) if have else "no topics"
    return ReaderError(f"topic {topic} not found in {file} (have: {listing})")


SERVICE_EVENT_SUFFIX = "/_service_event"


def is_service_event(topic: str, msgtype: str) -> bool:
    """True for a ROS2 service-introspection topic ("<service>/_service_event"), not a signal."""
    if topic.endswith(SERVICE_EVENT_SUFFIX):
        return True
    return "/srv/" in msgtype and msgtype.endswith("_Event")


def service_event_not_read(topic: str, file: str) -> ReaderError:
    """The error for reading a service-event topic, which the readers leave out."""
    return ReaderError(f"topic {topic} in {file} is a ROS2 service-event topic (not read)")
