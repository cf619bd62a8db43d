"""Recordings from other labs read fully or fail in one line (issue 12, classes 4-6).

Every file is written by the real library (mcap Writer, rosbags writers, sqlite3); each test
first shows what the bare library does (crash, lost topics, wrong numbers), then what ours does.
"""

from __future__ import annotations

import json
import re
import sqlite3
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.writer import CompressionType, IndexType, Writer
from mcap_ros2._dynamic import generate_dynamic
from rosbags.rosbag2 import Reader
from rosbags.rosbag2 import Writer as Rosbag2Writer
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from typer.testing import CliRunner

from forcewatch.cli import build_app
from pipeline.errors import ReaderError, RecipeError
from pipeline.ingest import read_episode
from pipeline.readers import open_log
from pipeline.readers.mcap import McapLogReader
from pipeline.recipe import ColumnStamp, load_recipe
from tests.synthetic.writers import write_service_event_bag

N = 30
VALUES = [0.25 + i for i in range(N)]  # one "<i>.25" text per message in JSON


def _json_mcap(path: Path, **options: Any) -> Path:
    """N JSON messages {"f": VALUES[i]} on /f at log time i ms, mcap Writer `options`."""
    with path.open("wb") as stream:
        writer = Writer(stream, **options)
        writer.start(profile="", library="test")
        channel = writer.register_channel(
            "/f", "json", writer.register_schema("s", "jsonschema", b"{}")
        )
        for i, value in enumerate(VALUES):
            t = i * 1_000_000
            writer.add_message(
                channel, log_time=t, data=json.dumps({"f": value}).encode(), publish_time=t
            )
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def _values(path: Path) -> list[float]:
    chunks = list(open_log(path).read_fields("/f", ["f"], stamp="log"))
    return [float(v) for c in chunks for v in c.values[:, 0]]


# -- 4a: ROS2 service-event topic in a bare .mcap ------------------------------------------------


def _service_event_mcap(tmp_path: Path) -> Path:
    """The .mcap of a ROS2 bag with mcap storage holding a service-event and a Float64 topic."""
    (mcap,) = write_service_event_bag(tmp_path / "srv", "mcap").glob("*.mcap")
    return mcap


def test_service_event_topic_in_a_bare_mcap_is_one_line(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2._vendor.rosidl_adapter.parser import InvalidSpecification
    from mcap_ros2.decoder import DecoderFactory

    path = _service_event_mcap(tmp_path)
    with path.open("rb") as stream, pytest.raises(InvalidSpecification):  # the bare crash
        list(make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    reader = open_log(path)
    assert isinstance(reader, McapLogReader)
    assert list(reader.topics()) == ["/w"]
    assert reader.service_event_topics == ["/add/_service_event"]
    (chunk,) = reader.read_fields("/w", ["data"], stamp="log")
    assert chunk.t_ns.tolist() == [2] and chunk.values.tolist() == [[2.5]]
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields("/add/_service_event", ["a"], stamp="log"))
    assert str(exc.value) == (
        f"topic /add/_service_event in {path.name} is a ROS2 service-event topic (not read)"
    )


def _one_schema_mcap(path: Path, name: str, text: bytes, data: bytes) -> Path:
    """An MCAP of one cdr message on /odd with a ros2msg schema `name` of `text`."""
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(name, "ros2msg", text)
        channel = writer.register_channel("/odd", "cdr", schema)
        writer.add_message(channel, log_time=1, data=data, publish_time=1)
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def test_schema_the_ros2_parsers_reject_is_one_line(tmp_path: Path) -> None:
    """A field without a name: rosbags' and mcap_ros2's parsers both refuse it."""
    path = _one_schema_mcap(tmp_path / "odd.mcap", "lab_msgs/msg/Odd", b"float64\n", bytes(12))
    with pytest.raises(ReaderError) as exc:
        list(open_log(path).read_fields("/odd", ["x"], stamp="log"))
    assert (
        str(exc.value)
        == "cannot decode topic /odd in odd.mcap: bad schema lab_msgs/msg/Odd (float64)"
    )
    assert "\n" not in str(exc.value)


def test_a_schema_only_mcap_ros2_rejects_is_read_with_rosbags(tmp_path: Path) -> None:
    """mcap_ros2 refuses the type name Odd_Name; rosbags' parser reads it (ros2_cdr)."""
    data = b"\x00\x01\x00\x00" + struct.pack("<d", 2.5)
    path = _one_schema_mcap(tmp_path / "odd.mcap", "lab_msgs/msg/Odd_Name", b"float64 x\n", data)
    with pytest.raises(Exception, match="invalid message name"):  # the bare library
        generate_dynamic("lab_msgs/msg/Odd_Name", "float64 x\n")
    (chunk,) = open_log(path).read_fields("/odd", ["x"], stamp="log")
    assert chunk.values.tolist() == [[2.5]]


def test_trailing_bytes_rosbags_refuses_are_read_with_mcap_ros2(tmp_path: Path) -> None:
    """A message with 8 bytes after its last field: rosbags' size check refuses it, mcap_ros2
    reads it, and so does the reader (it falls back for that channel)."""
    data = b"\x00\x01\x00\x00" + struct.pack("<d", 1.5) + bytes(8)
    path = _one_schema_mcap(tmp_path / "pad.mcap", "lab_msgs/msg/P", b"float64 x\n", data)
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg("float64 x\n", "lab_msgs/msg/P"))
    with pytest.raises(SerdeError, match="size mismatch"):  # the bare library
        store.deserialize_cdr(data, "lab_msgs/msg/P")
    (chunk,) = open_log(path).read_fields("/odd", ["x"], stamp="log")
    assert chunk.values.tolist() == [[1.5]]


# -- 4b: damaged .db3 in the middle of a read ----------------------------------------------------


def _big_db3_bag(tmp_path: Path) -> Path:
    """A ROS2 sqlite3 bag of 40 Float64MultiArray messages of 3000 values (overflow pages)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: Any = store.types
    msgtype = "std_msgs/msg/Float64MultiArray"
    layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    bag = tmp_path / "big"
    with Rosbag2Writer(bag, version=9) as writer:
        conn = writer.add_connection("/a", msgtype, typestore=store)
        for i in range(40):
            msg = types[msgtype](layout=layout, data=np.full(3000, float(i)))
            writer.write(conn, i * 1_000_000, store.serialize_cdr(msg, msgtype))
    return bag


def _break_an_overflow_chain(db: Path) -> None:
    """Point the first overflow page of a message's blob at a page past the end of the file."""
    with sqlite3.connect(db) as con:
        pages = [
            n
            for (n,) in con.execute(
                "SELECT pageno FROM dbstat WHERE name = 'messages' AND pagetype = 'overflow' "
                "ORDER BY pageno"
            )
        ]
        page_size = con.execute("PRAGMA page_size").fetchone()[0]
    data = bytearray(db.read_bytes())
    for page in pages[len(pages) // 2 :]:
        offset = (page - 1) * page_size
        if int.from_bytes(data[offset : offset + 4], "big") != 0:  # not the chain's last page
            data[offset : offset + 4] = (2**31 - 1).to_bytes(4, "big")
            db.write_bytes(bytes(data))
            return
    raise AssertionError("no overflow chain of two pages found")


@pytest.fixture
def damaged_db3(tmp_path: Path) -> Path:
    bag = _big_db3_bag(tmp_path)
    db = bag / "big.db3"
    _break_an_overflow_chain(db)
    return db


@pytest.mark.parametrize("target", ["file", "bag"])
def test_damaged_db3_mid_read_is_one_line(damaged_db3: Path, target: str) -> None:
    import apsw

    read = 0
    with Reader(damaged_db3) as bare, pytest.raises(apsw.CorruptError):  # opens, then crashes
        for _ in bare.messages():
            read += 1
    assert read > 0
    path = damaged_db3 if target == "file" else damaged_db3.parent
    reader = open_log(path)
    assert reader.topics()["/a"].count == 40
    with pytest.raises(ReaderError) as exc:
        list(reader.read_fields("/a", ["data[0]"], stamp="log", chunk_size=8))
    assert str(exc.value) == (
        f"truncated or damaged file: {path} (database disk image is malformed)"
    )


# -- 5: MCAP summaries that list no channels; CRCs -----------------------------------------------


@pytest.mark.parametrize(
    "layout",
    [
        {"use_chunking": False},
        {"index_types": IndexType.NONE, "chunk_size": 256},
    ],
    ids=["unchunked", "chunked-no-index"],
)
def test_summary_of_schemas_only_is_scanned(tmp_path: Path, layout: dict[str, Any]) -> None:
    path = _json_mcap(
        tmp_path / "schemas.mcap", repeat_channels=False, use_statistics=False, **layout
    )
    with path.open("rb") as stream:  # the summary lists schemas, but no channels, so no topics
        summary = SeekingReader(stream).get_summary()
    assert summary is not None and list(summary.schemas) == [1]
    assert summary.channels == {} and summary.chunk_indexes == [] and summary.statistics is None
    reader = open_log(path)
    assert {k: v.count for k, v in reader.topics().items()} == {"/f": N}
    assert _values(path) == VALUES


def _flip_digit(path: Path, value: float) -> None:
    """Flip the lowest bit of the first digit of `value`'s JSON text (7.25 -> 6.25)."""
    data = bytearray(path.read_bytes())
    text = json.dumps({"f": value}).encode()
    at = data.index(text) + len(b'{"f": ')
    data[at] ^= 1
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("options", "record"),
    [
        ({"compression": CompressionType.NONE, "chunk_size": 256}, "Chunk"),
        ({"use_chunking": False, "enable_data_crcs": True}, "DataEnd"),
        # Chunked and indexed (the seeking path) with chunk CRCs off: only the data CRC is set.
        (
            {"compression": CompressionType.NONE, "enable_crcs": False, "enable_data_crcs": True},
            "DataEnd",
        ),
    ],
    ids=["chunk-crc", "data-crc", "data-crc-chunked"],
)
def test_flipped_bit_in_a_checksummed_mcap_is_an_error(
    tmp_path: Path, options: dict[str, Any], record: str
) -> None:
    path = _json_mcap(tmp_path / "crc.mcap", **options)
    assert _values(path) == VALUES
    _flip_digit(path, 7.25)
    with path.open("rb") as stream:  # the bare readers return a wrong number without a word
        bare = [json.loads(m.data)["f"] for _, _, m in SeekingReader(stream).iter_messages()]
    with path.open("rb") as stream:
        linear = [json.loads(m.data)["f"] for _, _, m in NonSeekingReader(stream).iter_messages()]
    assert bare == linear == [6.25 if v == 7.25 else v for v in VALUES]
    with pytest.raises(ReaderError) as exc:
        _values(path)
    assert re.fullmatch(
        rf"truncated or damaged file: {re.escape(str(path))} \(crc validation failed in "
        rf"{record}, expected: \d+, calculated: \d+\)",
        str(exc.value),
    )


def test_a_message_record_running_past_its_chunk_is_an_error(tmp_path: Path) -> None:
    """An uncompressed chunk without CRCs whose last message claims 64 more bytes than the
    chunk holds: the bare chunk parser hands on the short message; the reader refuses it."""
    path = _json_mcap(tmp_path / "long.mcap", compression=CompressionType.NONE, enable_crcs=False)
    data = bytearray(path.read_bytes())
    text = json.dumps({"f": VALUES[-1]}).encode()
    at = data.index(text) - 22 - 8  # channel id, sequence, two stamps; then the length
    (length,) = struct.unpack_from("<Q", data, at)
    struct.pack_into("<Q", data, at, length + 64)
    path.write_bytes(bytes(data))
    with path.open("rb") as stream:
        bare = [m.data for _, _, m in SeekingReader(stream).iter_messages()]
    assert len(bare) == N and bare[-1].startswith(text)  # the next records read as its data
    with pytest.raises(ReaderError) as exc:
        _values(path)
    assert str(exc.value) == f"truncated or damaged file: {path} (EndOfFile)"


def test_damaged_summary_is_ignored_and_the_data_scanned(tmp_path: Path) -> None:
    path = _json_mcap(tmp_path / "summary.mcap", use_statistics=False)
    assert {k: v.count for k, v in open_log(path).topics().items()} == {"/f": None}  # summary
    data = bytearray(path.read_bytes())
    assert data.count(b"/f") == 2  # the channel record in the data section and in the summary
    data[data.rindex(b"/f") + 1] ^= 1  # the summary's: /f -> /g
    path.write_bytes(bytes(data))
    with path.open("rb") as stream:  # the bare reader lists a topic that no message is on
        summary = SeekingReader(stream).get_summary()
    assert summary is not None and [c.topic for c in summary.channels.values()] == ["/g"]
    assert {k: v.count for k, v in open_log(path).topics().items()} == {"/f": N}
    assert _values(path) == VALUES


# -- 6: bags without message definitions from older distros --------------------------------------


def _strip_definitions(db: Path) -> None:
    """Make a rosbags-written .db3 look like a pre-Iron one: no message_definitions, no schema."""
    with sqlite3.connect(db) as con:
        con.executescript("DROP TABLE message_definitions; DROP TABLE schema;")


def _range_bag(tmp_path: Path, n: int = N) -> Path:
    """Foxy sensor_msgs/msg/Range (no `variance`, added later) at 1 kHz, without definitions."""
    foxy = get_typestore(Stores.ROS2_FOXY)
    types: Any = foxy.types
    msgtype = "sensor_msgs/msg/Range"
    bag = tmp_path / "foxy"
    with Rosbag2Writer(bag, version=8) as writer:
        conn = writer.add_connection("/tof", msgtype, typestore=foxy)
        for i in range(n):
            t = 10**9 + i * 1_000_000
            stamp = types["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
            header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="tof")
            msg = types[msgtype](
                header=header,
                radiation_type=1,
                field_of_view=0.1,
                min_range=0.01,
                max_range=2.0,
                range=0.5 + 0.001 * i,
            )
            writer.write(conn, t, foxy.serialize_cdr(msg, msgtype))
    _strip_definitions(bag / "foxy.db3")
    return bag


def _gid_bag(tmp_path: Path) -> Path:
    """Humble rmw_dds_common/msg/Gid (24 bytes; 16 in later distros), without definitions."""
    humble = get_typestore(Stores.ROS2_HUMBLE)
    types: Any = humble.types
    msgtype = "rmw_dds_common/msg/Gid"
    bag = tmp_path / "humble"
    with Rosbag2Writer(bag, version=8) as writer:
        conn = writer.add_connection("/gid", msgtype, typestore=humble)
        for i in range(N):
            msg = types[msgtype](data=np.full(24, i % 128, dtype=np.uint8))
            writer.write(conn, i, humble.serialize_cdr(msg, msgtype))
    _strip_definitions(bag / "humble.db3")
    return bag


def _hint(msgtype: str) -> str:
    return (
        f"; the bag has no definition of {msgtype}, so rosbags' latest store was used: if the "
        "bag was recorded with another ROS distro, set the recipe key typestore (e.g. "
        "ros1_noetic, ros2_foxy, ros2_humble, ros2_jazzy, latest)"
    )


@pytest.mark.parametrize(
    ("make", "topic", "field", "store", "reason", "expected"),
    [
        (
            _range_bag,
            "/tof",
            "range",
            "ros2_foxy",
            "Could not deserialize 'sensor_msgs/msg/Range': unpack_from requires a buffer of at "
            "least 40 bytes for unpacking 4 bytes at offset 36 (actual buffer size is 36)",
            [0.5 + 0.001 * i for i in range(N)],
        ),
        (
            _gid_bag,
            "/gid",
            "data[23]",
            "ros2_humble",
            "CDR message size mismatch for 'rmw_dds_common/msg/Gid'.",
            [float(i) for i in range(N)],
        ),
    ],
    ids=["foxy-range", "humble-gid"],
)
def test_older_distro_without_definitions_suggests_typestore(
    tmp_path: Path,
    make: Callable[[Path], Path],
    topic: str,
    field: str,
    store: str,
    reason: str,
    expected: list[float],
) -> None:
    bag = make(tmp_path)
    (db,) = bag.glob("*.db3")
    with Reader(db) as bare:  # no definition in the bag: the bare latest store fails
        conn, _, raw = next(bare.messages())
        msgtype = conn.msgtype
        assert conn.msgdef.data == ""
        with pytest.raises(SerdeError) as bare_exc:
            get_typestore(Stores.LATEST).deserialize_cdr(raw, conn.msgtype)
    assert str(bare_exc.value) == reason
    with pytest.raises(ReaderError) as exc:
        list(open_log(db).read_fields(topic, [field], stamp="log"))
    assert str(exc.value) == (
        f"cannot deserialise {msgtype} on {topic} in {db.name} ({reason}){_hint(msgtype)}"
    )
    for path in (db, bag):
        chunks = list(open_log(path, typestore=store).read_fields(topic, [field], stamp="log"))
        values = np.concatenate([c.values[:, 0] for c in chunks])
        np.testing.assert_allclose(values, expected, rtol=1e-6)


def test_type_unknown_to_the_store_names_the_key(tmp_path: Path) -> None:
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg("float64 x", "lab_msgs/msg/Load"))
    types: Any = store.types
    bag = tmp_path / "lab"
    with Rosbag2Writer(bag, version=8) as writer:
        conn = writer.add_connection("/load", "lab_msgs/msg/Load", typestore=store)
        writer.write(
            conn, 1, store.serialize_cdr(types["lab_msgs/msg/Load"](x=1.0), "lab_msgs/msg/Load")
        )
    _strip_definitions(bag / "lab.db3")
    with pytest.raises(ReaderError) as exc:
        list(open_log(bag).read_fields("/load", ["x"], stamp="log"))
    assert str(exc.value) == (
        "no message definition for lab_msgs/msg/Load on /load in lab (the bag has none and "
        "rosbags' latest store lacks it; set the recipe key typestore to the bag's ROS distro, "
        "e.g. ros1_noetic, ros2_foxy, ros2_humble, ros2_jazzy, latest)"
    )


def test_typestore_does_not_override_stored_definitions(tmp_path: Path) -> None:
    bag = tmp_path / "jazzy"
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    types: Any = jazzy.types
    with Rosbag2Writer(bag, version=9) as writer:  # stores the Jazzy definition of Range
        conn = writer.add_connection("/tof", "sensor_msgs/msg/Range", typestore=jazzy)
        msg = types["sensor_msgs/msg/Range"](
            header=types["std_msgs/msg/Header"](
                stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=""
            ),
            radiation_type=0,
            field_of_view=0.1,
            min_range=0.0,
            max_range=1.0,
            range=0.75,
            variance=0.5,
        )
        writer.write(conn, 5, jazzy.serialize_cdr(msg, "sensor_msgs/msg/Range"))
    (chunk,) = open_log(bag, typestore="ros2_foxy").read_fields(
        "/tof", ["range", "variance"], stamp="log"
    )
    assert chunk.values.tolist() == [[0.75, 0.5]]


def test_unknown_typestore_name(tmp_path: Path) -> None:
    bag = _range_bag(tmp_path, n=2)
    with pytest.raises(ReaderError) as exc:
        open_log(bag, typestore="ros2_rolling")
    assert str(exc.value).startswith("unknown type store 'ros2_rolling' (have: latest, ros1_noetic")


# -- the recipe key and the whole ingest ---------------------------------------------------------


def _range_recipe(folder: Path, source: Path, typestore: str | None) -> Path:
    """A recipe reading force and twist from Range fields (numbers only matter for the reader)."""
    fields = ["range", "min_range", "max_range"]
    data: dict[str, Any] = {
        "sources": [str(source)],
        "rate_hz": 100,
        "stamp": "header",
        "channels": {
            "force": {"topic": "/tof", "fields": fields},
            "lin_vel": {"topic": "/tof", "fields": fields},
            "ang_vel": {"topic": "/tof", "fields": fields},
        },
    }
    if typestore is not None:
        data["typestore"] = typestore
    recipe = folder / f"range_{typestore}.yaml"
    recipe.write_text(yaml.safe_dump(data))
    return recipe


def test_recipe_typestore_key(tmp_path: Path) -> None:
    bag = _range_bag(tmp_path, n=2)
    plain = load_recipe(_range_recipe(tmp_path, bag, None))
    assert plain.typestore is None and "typestore" not in plain.to_json()
    foxy = load_recipe(_range_recipe(tmp_path, bag, "ros2_foxy"))
    assert foxy.typestore == "ros2_foxy" and foxy.to_json()["typestore"] == "ros2_foxy"
    assert foxy.ingest_hash != plain.ingest_hash
    bad = _range_recipe(tmp_path, bag, "foxy")
    with pytest.raises(RecipeError) as exc:
        load_recipe(bad)
    assert str(exc.value).startswith(
        f"{bad.resolve()}: typestore: must be one of latest, ros1_noetic, ros2_dashing, "
    )
    assert str(exc.value).endswith(", ros2_jazzy, ros2_kilted, ros2_lyrical, got 'foxy'")


def test_ingest_reads_an_old_bag_with_the_recipe_typestore(tmp_path: Path) -> None:
    bag = _range_bag(tmp_path, n=700)
    with pytest.raises(ReaderError) as exc:
        read_episode(bag, _range_recipe(tmp_path, bag, None))
    assert _hint("sensor_msgs/msg/Range") in str(exc.value)
    episode = read_episode(bag, _range_recipe(tmp_path, bag, "ros2_foxy"))
    force_z = np.asarray(episode.columns["force.z"])
    assert len(force_z) >= 60 and np.allclose(force_z, 2.0)
    force_x = np.asarray(episode.columns["force.x"])
    assert np.all((force_x > 0.5) & (force_x < 0.5 + 0.001 * 700))


# -- the CLI contract: one error line, exit 1, no dataset ----------------------------------------


def test_cli_reports_a_damaged_db3_in_one_line(damaged_db3: Path, tmp_path: Path) -> None:
    fields = ["data[0]", "data[1]", "data[2]"]
    recipe = tmp_path / "big.yaml"
    recipe.write_text(
        yaml.safe_dump(
            {
                "sources": [str(damaged_db3)],
                "stamp": "log",
                "rate_hz": 100,
                "channels": {
                    name: {"topic": "/a", "fields": fields}
                    for name in ("force", "lin_vel", "ang_vel")
                },
            }
        )
    )
    out = tmp_path / "ds"
    result = CliRunner().invoke(
        build_app(), ["dataset", str(recipe), "--out", str(out), "--jobs", "1"]
    )
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert result.output.strip().splitlines()[-1] == (
        f"error: truncated or damaged file: {damaged_db3} (database disk image is malformed)"
    )
    assert not out.exists()


# -- 1 for messages: an integer stamp field in a declared unit ------------------------------------


def _stamped_json_mcap(path: Path) -> Path:
    """N JSON messages {"f", "t_us" (microseconds), "n" (a 1 kHz sample counter), "s"} on /f."""
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        channel = writer.register_channel(
            "/f", "json", writer.register_schema("s", "jsonschema", b"{}")
        )
        for i, value in enumerate(VALUES):
            t = i * 1_000_000
            msg = {"f": value, "t_us": 5_000_000 + i * 1000, "n": i, "s": "x"}
            writer.add_message(channel, log_time=t, data=json.dumps(msg).encode(), publish_time=t)
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def _stamps(path: Path, stamp: str) -> list[int]:
    chunks = list(open_log(path).read_fields("/f", ["f"], stamp=stamp))
    return [int(t) for c in chunks for t in c.t_ns]


def test_a_message_stamp_field_is_read_in_its_declared_unit(tmp_path: Path) -> None:
    path = _stamped_json_mcap(tmp_path / "units.mcap")
    us = [(5_000_000 + i * 1000) * 1000 for i in range(N)]
    assert _stamps(path, "t_us") == [5_000_000 + i * 1000 for i in range(N)]  # taken as ns
    assert _stamps(path, "unit=us:t_us") == us
    assert _stamps(path, "unit=index@1000.0:n") == [i * 1_000_000 for i in range(N)]
    with pytest.raises(ReaderError, match=r"stamp field s of .* is not a number"):
        _stamps(path, "unit=ms:s")
    # The recipe spells it {field: t_us, unit: us} for a message topic.
    spec = {
        "name": "units",
        "sources": ["*.mcap"],
        "format": "mcap",
        "rate_hz": 100,
        "window": {"L": 20, "stride": 1},
        "channels": {
            "force": {
                "topic": "/f",
                "fields": ["f", "f", "f"],
                "stamp": {"field": "t_us", "unit": "us"},
            },
            "lin_vel": {"topic": "/f", "fields": ["f", "f", "f"], "stamp": "log"},
            "ang_vel": {"topic": "/f", "fields": ["f", "f", "f"], "stamp": "log"},
        },
    }
    recipe_path = tmp_path / "units.yaml"
    recipe_path.write_text(yaml.safe_dump(spec))
    stamp = load_recipe(recipe_path).channels["force"].stamp
    assert isinstance(stamp, ColumnStamp) and stamp.reader_arg() == "unit=us:t_us"
    spec["channels"]["force"]["stamp"] = {"field": "t_us", "column": "t_us"}  # type: ignore[index]
    recipe_path.write_text(yaml.safe_dump(spec))
    with pytest.raises(RecipeError, match="give either field"):
        load_recipe(recipe_path)
