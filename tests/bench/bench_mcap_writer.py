"""Benchmark: sim_collect.mcap_writer against mcap_ros2's own Writer, side by side in one run.

Both write the same 20 s, 1 kHz synthetic episode's three geometry topics (60k ROS2 messages,
zstd chunks). Then a streamed synthetic MCAP of --large-mb MB reports throughput and peak RSS.

    .venv/bin/python tests/bench/bench_mcap_writer.py [--large-mb 200]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from mcap_ros2.writer import Writer as Ros2Writer  # noqa: E402

from pipeline.episode import EpisodeLog  # noqa: E402
from sim_collect.mcap_writer import (  # noqa: E402
    POSE_MSGDEF,
    POSE_TOPIC,
    TWIST_MSGDEF,
    TWIST_TOPIC,
    WRENCH_MSGDEF,
    WRENCH_TOPIC,
    write_episode_mcap,
)
from tests.synthetic.expected import TOPIC_FIELDS, TOPIC_FRAMES  # noqa: E402
from tests.synthetic.generator import make_episode  # noqa: E402
from tests.synthetic.writers import write_large_mcap  # noqa: E402


def write_with_mcap_ros2(path: Path, ep: EpisodeLog) -> None:
    """The straightforward way: one dict per message through mcap_ros2's dynamic encoder."""
    types = {
        WRENCH_TOPIC: ("geometry_msgs/msg/WrenchStamped", WRENCH_MSGDEF),
        TWIST_TOPIC: ("geometry_msgs/msg/TwistStamped", TWIST_MSGDEF),
        POSE_TOPIC: ("geometry_msgs/msg/PoseStamped", POSE_MSGDEF),
    }
    cols = {k: v.tolist() for k, v in ep.columns.items()}
    with path.open("wb") as f:
        writer = Ros2Writer(f)
        schemas = {t: writer.register_msgdef(*types[t]) for t in types}
        for i, t in enumerate(ep.t_ns.tolist()):
            header = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}}
            for topic, schema in schemas.items():
                msg: dict[str, object] = {"header": {**header, "frame_id": TOPIC_FRAMES[topic]}}
                for field, name in TOPIC_FIELDS[topic]:
                    *parents, leaf = field.split(".")
                    node = msg
                    for part in parents:
                        node = node.setdefault(part, {})  # type: ignore[assignment]
                    node[leaf] = cols[name][i]
                writer.write_message(topic, schema, msg, log_time=t, publish_time=t)
        writer.finish()  # type: ignore[no-untyped-call]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--large-mb", type=float, default=200.0, help="size of the streamed file")
    args = parser.parse_args()

    ep = make_episode(0, 20.0)
    geometry_only = EpisodeLog(
        ep.t_ns,
        {
            k: v
            for k, v in ep.columns.items()
            if k.split(".")[0] in {"force", "torque", "lin_vel", "ang_vel", "pos", "quat"}
        },
        [],
        ep.metadata,
    )
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        t0 = time.perf_counter()
        write_episode_mcap(d / "ours.mcap", geometry_only)
        ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_with_mcap_ros2(d / "ros2.mcap", geometry_only)
        theirs = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_episode_mcap(d / "full.mcap", ep)
        full = time.perf_counter() - t0
        print("20 s at 1 kHz, 3 geometry topics (60k messages), zstd:")
        for label, seconds, name in (
            ("sim_collect.mcap_writer", ours, "ours.mcap"),
            ("mcap_ros2 Writer", theirs, "ros2.mcap"),
        ):
            mb = (d / name).stat().st_size / 1e6
            print(f"  {label:24s}: {seconds:6.2f} s  ({mb:.1f} MB)")
        print(f"  {'speed-up':24s}: {theirs / ours:6.1f} x")
        print(f"  with /controller/state (80k messages): {full:.2f} s")

        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        t0 = time.perf_counter()
        path, n = write_large_mcap(d / "large.mcap", int(args.large_mb * 1e6))
        dt = time.perf_counter() - t0
        size = path.stat().st_size / 1e6
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(
            f"streamed {size:.0f} MB ({n} samples, {4 * n} messages) in {dt:.1f} s: "
            f"{size / dt:.1f} MB/s; peak RSS {rss0:.0f} MB before, {rss1:.0f} MB after"
        )


if __name__ == "__main__":
    main()
