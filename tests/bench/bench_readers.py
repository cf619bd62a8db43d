"""Messages/s of forcewatch's readers against iterating the same file with the bare library.

For each format one synthetic episode is written with the libraries' own writers, then, in the
same run and interleaved, (a) the bare library iterates and decodes every message of the wrench
topic, (b) our reader yields the 6 wrench fields and header stamps of the same topic as
FieldChunks. The best of several repeats is kept; the ratio ours/bare should be >= 0.8.
With --rss-mb, the peak RSS of reading a large MCAP (tests.synthetic.writers.write_large_mcap)
is measured in a child process for two file sizes, to show memory does not grow with size.

Run: .venv/bin/python tests/bench/bench_readers.py [--seconds 20] [--repeats 5] [--rss-mb 0]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.readers import open_log  # noqa: E402
from sim_collect.mcap_writer import WRENCH_TOPIC  # noqa: E402
from tests.synthetic import writers  # noqa: E402
from tests.synthetic.expected import TOPIC_FIELDS  # noqa: E402
from tests.synthetic.generator import make_episode  # noqa: E402

FIELDS = [path for path, _ in TOPIC_FIELDS[WRENCH_TOPIC]]


def bare_mcap(path: Path) -> int:
    """Iterate and decode the wrench topic with mcap + mcap_ros2 (ros1/json decoders too)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _ in reader.iter_decoded_messages(topics=[WRENCH_TOPIC], log_time_order=False):
            n += 1
    return n


def bare_mcap_time_order(path: Path) -> int:
    """The same with mcap's default log-time order (its file order holds the whole file)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _ in reader.iter_decoded_messages(topics=[WRENCH_TOPIC]):
            n += 1
    return n


def bare_rosbags(path: Path) -> int:
    """Iterate and deserialise the wrench topic with rosbags' reader and type store."""
    from rosbags.highlevel import AnyReader

    n = 0
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == WRENCH_TOPIC]
        for conn, _, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def ours(path: Path) -> int:
    """Our reader: 6 numeric fields and the header stamp, in FieldChunks."""
    reader = open_log(path)
    return sum(len(c) for c in reader.read_fields(WRENCH_TOPIC, FIELDS, stamp="header"))


def rate(fn: Callable[[Path], int], path: Path) -> tuple[float, int]:
    """Messages per second of CPU time of this process (others' load on the machine aside)."""
    start = time.process_time()
    n = fn(path)
    return n / (time.process_time() - start), n


def throughput(seconds: float, repeats: int) -> None:
    episode = make_episode(11, seconds, 1000.0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        mcap_file = writers.write_mcap_ros2(root / "a.mcap", episode)
        cases: list[tuple[str, Path, Callable[[Path], int]]] = [
            ("MCAP ros2msg", mcap_file, bare_mcap),
            ("MCAP (b: time)", mcap_file, bare_mcap_time_order),
            ("ROS1 bag", writers.write_rosbag1(root / "b.bag", episode), bare_rosbags),
            (
                "ROS1 bag lz4",
                writers.write_rosbag1(root / "c.bag", episode, compression="lz4"),
                bare_rosbags,
            ),
            ("ROS2 sqlite3", writers.write_rosbag2(root / "d", episode), bare_rosbags),
            ("ROS2 mcap", writers.write_rosbag2(root / "e", episode, storage="mcap"), bare_rosbags),
        ]
        print(
            f"{len(episode.t_ns)} wrench messages per file; best of {repeats} interleaved runs "
            "in one process, messages per CPU-second"
        )
        print("bare: mcap file order (log_time_order=False) / rosbags AnyReader + deserialize;")
        print("'MCAP (b: time)': bare mcap in its default log-time order")
        print(f"{'format':<14} {'bare msg/s':>12} {'ours msg/s':>12} {'ours/bare':>10}")
        for name, path, bare in cases:
            bare(path), ours(path)  # warm-up: imports, type generation, page cache
            bare_best = ours_best = 0.0
            for i in range(repeats):
                first, second = (bare, ours) if i % 2 == 0 else (ours, bare)
                rate_1, n_1 = rate(first, path)
                rate_2, n_2 = rate(second, path)
                (rate_b, n_b), (rate_o, n_o) = (
                    ((rate_1, n_1), (rate_2, n_2)) if i % 2 == 0 else ((rate_2, n_2), (rate_1, n_1))
                )
                if n_b != n_o:
                    raise SystemExit(f"{name}: bare read {n_b} messages, ours {n_o}")
                bare_best, ours_best = max(bare_best, rate_b), max(ours_best, rate_o)
            ratio = ours_best / bare_best
            print(f"{name:<14} {bare_best:>12.0f} {ours_best:>12.0f} {ratio:>10.2f}")


def _child_rss(path: str) -> None:
    """In a fresh process: read the wrench topic of `path` and print messages and peak RSS."""
    n = ours(Path(path))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{n} {peak_mb:.1f}")


def rss(target_mb: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        print(f"peak RSS of a child process reading {WRENCH_TOPIC} of a large MCAP:")
        for size_mb in (target_mb // 4, target_mb):
            path, _ = writers.write_large_mcap(Path(tmp) / f"{size_mb}.mcap", size_mb << 20)
            out = subprocess.run(
                [sys.executable, __file__, "--child", str(path)],
                check=True,
                capture_output=True,
                text=True,
            ).stdout.split()
            file_mb = path.stat().st_size / 2**20
            print(f"  file {file_mb:8.1f} MB, {int(out[0]):>9} messages: peak RSS {out[1]} MB")
            path.unlink()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="episode length at 1 kHz")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rss-mb", type=int, default=0, help="large MCAP size; 0 skips")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child_rss(args.child)
        return
    throughput(args.seconds, args.repeats)
    if args.rss_mb:
        rss(args.rss_mb)


if __name__ == "__main__":
    main()
