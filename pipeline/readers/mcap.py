"""MCAP reader: ros2msg (rosbags, else mcap_ros2: `ros2_cdr`), ros1msg (mcap_ros1) and JSON
channels, streamed in file order.

Messages are read chunk by chunk (one chunk in memory at a time; `_chunk_messages`),
since mcap 1.6.0's SeekingReader in file order decompresses the whole file first. Files without
a summary, or whose summary lacks schema/channel records (where the SeekingReader raises
KeyError, DESIGN.md pitfalls, or a summary of schemas only lists no topics), or whose summary
CRC does not match, are scanned with mcap's streaming StreamReader. Chunk and data-section CRCs
are validated wherever the file has them (mcap leaves this off unless asked), so a flipped bit
is an error, not a wrong number.
ROS2 service-event topics are left out of the topics, as in the ROS2 bag reader.
A std_msgs/msg/String channel whose metadata says `content_type: application/json` (the JSON
topics of `sim_collect`'s episodes, so that ROS 2 tools open them) is handed on as the decoded
JSON of each message's `data`, like a JSON-encoded channel.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.decoder import DecoderFactory
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream
from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory
from zstandard import ZstdError

from pipeline.errors import ReaderError
from pipeline.readers.base import DEFAULT_CHUNK_SIZE, FieldChunk, TopicInfo
from pipeline.readers.fields import (
    FieldAccess,
    Where,
    check_request,
    compile_access,
    fill_chunks,
)
from pipeline.readers.guards import (
    check_file,
    is_service_event,
    service_event_not_read,
    topic_not_found,
    truncated,
)
from pipeline.readers.ros2_cdr import Ros2CdrDecoderFactory

_READ_ERRORS = (
    McapError,
    EOFError,
    OSError,
    ValueError,
    AssertionError,
    struct.error,
    ZstdError,
    RuntimeError,  # lz4.frame's error for damaged data
)


_DATA_END_OPCODE = int(Opcode.DATA_END)
_MESSAGE_OPCODE = int(Opcode.MESSAGE)
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
CONTENT_TYPE_KEY = "content_type"
JSON_CONTENT_TYPE = "application/json"
STRING_TYPE = "std_msgs/msg/String"


def is_json_string(channel: Channel, schema: Schema | None) -> bool:
    """Whether a channel is a std_msgs/msg/String channel marked as holding JSON objects."""
    return (
        schema is not None
        and schema.name == STRING_TYPE
        and channel.metadata.get(CONTENT_TYPE_KEY) == JSON_CONTENT_TYPE
    )


def _json_of_string(decode: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    """A decoder giving the JSON value of a decoded String's `data`."""
    return lambda data: json.loads(decode(data).data)


class _JsonDecoderFactory(DecoderFactory):
    """Decodes channels with message encoding "json" with the standard library."""

    def decoder_for(
        self, message_encoding: str, schema: Schema | None
    ) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


def _decoder_factories() -> list[DecoderFactory]:
    return [Ros2CdrDecoderFactory(), Ros1DecoderFactory(), _JsonDecoderFactory()]


@dataclass
class _Index:
    """Schemas, channels, message counts per channel and metadata of one MCAP file."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    """Chunk indexes in file order; empty when the file is read as a stream."""


class McapLogReader:
    """Reads one MCAP file; see `pipeline.readers.base.LogReader`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        check_file(path)
        self._index = self._read_index()
        self._factories = _decoder_factories()
        self._data_crc_checked = False
        self.service_event_topics = sorted(
            {c.topic for c in self._index.channels.values() if self._is_service_event(c)}
        )
        """Service-event topics that the file holds and this reader leaves out."""

    def _read_index(self) -> _Index:
        with self.path.open("rb") as stream:
            try:
                reader = SeekingReader(stream)
            except InvalidMagic:
                raise ReaderError(f"not an MCAP file: {self.path} (bad magic)") from None
            except _READ_ERRORS as exc:
                raise truncated(self.path, exc) from None
            try:
                summary = reader.get_summary()
            except (*_READ_ERRORS, KeyError, StopIteration):
                summary = None
            if summary is not None and _summary_complete(summary) and _summary_crc_ok(stream):
                index = _Index(
                    schemas=dict(summary.schemas),
                    channels=dict(summary.channels),
                    counts=(
                        dict(summary.statistics.channel_message_counts)
                        if summary.statistics is not None
                        else None
                    ),
                    chunk_indexes=sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset),
                )
                try:
                    index.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                except (*_READ_ERRORS, KeyError, StopIteration) as exc:
                    raise truncated(self.path, exc) from None
                return index
        return self._scan_index()

    def _scan_index(self) -> _Index:
        """Scan the data section once with the streaming reader (summary absent or unusable)."""
        index = _Index(counts={})
        counts: dict[int, int] = {}
        with self.path.open("rb") as stream:
            try:
                for record in StreamReader(stream, validate_crcs=True).records:
                    if isinstance(record, McapMessage):
                        counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                    elif isinstance(record, Channel):
                        index.channels[record.id] = record
                    elif isinstance(record, Schema):
                        index.schemas[record.id] = record
                    elif isinstance(record, Metadata):
                        index.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, DataEnd):  # CRC checked; the summary may be damaged
                        break
            except InvalidMagic:
                raise ReaderError(f"not an MCAP file: {self.path} (bad magic)") from None
            except _READ_ERRORS as exc:
                raise truncated(self.path, exc) from None
        index.counts = counts
        return index

    def _msgtype(self, channel: Channel) -> str:
        schema = self._index.schemas.get(channel.schema_id)
        return schema.name if schema is not None else ""

    def _is_service_event(self, channel: Channel) -> bool:
        return is_service_event(channel.topic, self._msgtype(channel))

    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name, with schema name, message count (None without statistics), encoding."""
        found: dict[str, TopicInfo] = {}
        counts = self._index.counts
        for channel in self._index.channels.values():
            if self._is_service_event(channel):
                continue
            count = None if counts is None else counts.get(channel.id, 0)
            old = found.get(channel.topic)
            if old is not None:
                count = None if old.count is None or count is None else old.count + count
            found[channel.topic] = TopicInfo(
                name=channel.topic,
                msgtype=self._msgtype(channel),
                count=count,
                encoding=channel.message_encoding,
            )
        return found

    def _channels_of(self, topic: str) -> list[Channel]:
        if topic in self.service_event_topics:
            raise service_event_not_read(topic, self.path.name)
        channels = [c for c in self._index.channels.values() if c.topic == topic]
        if not channels:
            raise topic_not_found(topic, self.path.name, sorted(self.topics()))
        return channels

    def _where(self, topic: str) -> Callable[[Hashable], Where]:
        names: dict[Hashable, str] = {
            c.id: f"JSON in {STRING_TYPE}"
            if is_json_string(c, self._index.schemas.get(c.schema_id))
            else self._msgtype(c) or c.message_encoding
            for c in self._channels_of(topic)
        }
        return lambda key: Where(self.path.name, topic, names.get(key, "message"))

    def _decoded(self, topic: str) -> Iterator[tuple[int, Any, int]]:
        """(log time ns, decoded message, channel id) of `topic` in file order."""
        channels = self._channels_of(topic)
        ids = {c.id for c in channels}
        decoders: dict[int, Callable[[bytes], Any]] = {}
        done = 0
        try:
            for message in self._messages(ids):
                decode = decoders.get(message.channel_id)
                if decode is None:
                    decode = decoders[message.channel_id] = self._decoder(message.channel_id)
                try:
                    decoded = decode(message.data)
                except (*_READ_ERRORS, IndexError, KeyError, UnicodeDecodeError) as exc:
                    raise ReaderError(
                        f"cannot decode message {done} on topic {topic} in {self.path.name} "
                        f"({type(exc).__name__}: {exc})"
                    ) from None
                done += 1
                yield message.log_time, decoded, message.channel_id
        except InvalidMagic:
            raise ReaderError(f"not an MCAP file: {self.path} (bad magic)") from None
        except _READ_ERRORS as exc:
            raise truncated(self.path, exc) from None
        self._check_count(topic, channels, done)

    def _messages(self, ids: set[int]) -> Iterator[McapMessage]:
        """Message records of the channels `ids` in file order, one chunk in memory at a time.

        mcap 1.6.0's SeekingReader in file order (log_time_order=False) decompresses every
        chunk before it yields the first message, so memory grows with the file; here the
        library's chunk records are read and broken up one by one instead.
        """
        with self.path.open("rb") as stream:
            if not self._index.chunk_indexes:
                for record in StreamReader(stream, validate_crcs=True).records:
                    if isinstance(record, McapMessage) and record.channel_id in ids:
                        yield record
                return
            for chunk_index in self._index.chunk_indexes:
                offsets = chunk_index.message_index_offsets
                if offsets and ids.isdisjoint(offsets):
                    continue
                stream.seek(chunk_index.chunk_start_offset + 1 + 8)  # opcode and length
                chunk = Chunk.read(ReadDataStream(stream))
                if chunk.uncompressed_crc == 0 and not self._data_crc_checked:
                    self._check_data_crc(stream)  # a chunk without a CRC of its own
                yield from _chunk_messages(chunk, ids)

    def _check_data_crc(self, stream: IO[bytes]) -> None:
        """Check the data-section CRC once (the seeking path meets a chunk written without a
        CRC: only the DataEnd record's CRC, if any, protects its bytes)."""
        crc = _data_section_crc(stream)
        self._data_crc_checked = True
        if crc is not None and crc[0] != crc[1]:
            error = CRCValidationError(crc[0], crc[1], DataEnd(data_section_crc=crc[0]))
            raise truncated(self.path, error)

    def _decoder(self, channel_id: int) -> Callable[[bytes], Any]:
        """The decoder of a channel from the ros2msg, ros1msg and JSON decoder factories."""
        channel = self._index.channels[channel_id]
        schema = self._index.schemas.get(channel.schema_id)
        for factory in self._factories:
            try:
                decoder = factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # parsers raise their own types (InvalidSpecification)
                raise ReaderError(
                    f"cannot decode topic {channel.topic} in {self.path.name}: bad schema "
                    f"{schema.name if schema else ''} ({exc})"
                ) from None
            if decoder is not None:
                return _json_of_string(decoder) if is_json_string(channel, schema) else decoder
        schema_encoding = schema.encoding if schema is not None else "none"
        raise ReaderError(
            f"no decoder for topic {channel.topic} in {self.path.name} (message encoding "
            f"{channel.message_encoding}, schema encoding {schema_encoding})"
        )

    def _check_count(self, topic: str, channels: list[Channel], read: int) -> None:
        counts = self._index.counts
        if counts is None:
            return
        declared = sum(counts.get(c.id, 0) for c in channels)
        if read != declared:
            raise ReaderError(
                f"read {read} of {declared} messages declared for topic {topic} in "
                f"{self.path.name} (file damaged?)"
            )

    def read_fields(
        self,
        topic: str,
        fields: Sequence[str],
        *,
        stamp: str = "header",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> Iterator[FieldChunk]:
        """Chunks of the numeric `fields` of `topic` in file order; see LogReader.

        A missing topic, an empty field list or a bad chunk size raise here; a missing field on
        the first message read.
        """
        where = self._where(topic)
        fields = list(fields)
        check_request(fields, chunk_size, topic, self.path.name)

        def access_for(key: Hashable, sample: object) -> FieldAccess:
            return compile_access(sample, fields, stamp, where(key))

        return fill_chunks(self._decoded(topic), access_for, fields, where, chunk_size)

    def read_json(self, topic: str) -> Iterator[tuple[int, dict[str, object]]]:
        """(log time ns, object) for each message of a JSON channel; checks the topic here."""
        for channel in self._channels_of(topic):
            schema = self._index.schemas.get(channel.schema_id)
            if channel.message_encoding != "json" and not is_json_string(channel, schema):
                raise ReaderError(
                    f"topic {topic} in {self.path.name} is not JSON "
                    f"(encoding {channel.message_encoding}; expected JSON, or {STRING_TYPE} "
                    f"with channel metadata {CONTENT_TYPE_KEY}: {JSON_CONTENT_TYPE})"
                )
        return self._json_objects(topic)

    def _json_objects(self, topic: str) -> Iterator[tuple[int, dict[str, object]]]:
        for log_time, decoded, _ in self._decoded(topic):
            if not isinstance(decoded, dict):
                raise ReaderError(
                    f"topic {topic} in {self.path.name} holds JSON {type(decoded).__name__}, "
                    "expected an object"
                )
            yield log_time, decoded

    def metadata(self) -> dict[str, dict[str, str]]:
        """MCAP metadata records by name."""
        return {name: dict(values) for name, values in self._index.metadata.items()}


def _chunk_messages(chunk: Chunk, ids: set[int]) -> Iterator[McapMessage]:
    """Message records of the channels `ids` in one chunk, in chunk order.

    mcap's `breakup_chunk` builds a record object for every record in the chunk, through a
    Python stream with 4-5 calls per field; that was 40 % of reading a 12 s episode, once per
    topic (0.42 s against 0.07 s here per topic of 12 000 messages; MCAP rows of
    `tests/bench/bench_readers.py`: 15 k msg/s bare, 37 k msg/s ours with `ros2_cdr`). Here the
    library decompresses the chunk and checks its CRC, and only the record heads are unpacked,
    so records of other channels are skipped without being built.
    """
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream.read(size) if size else b""
    pos = 0
    while pos < size:
        if pos + _RECORD_HEAD.size > size:
            raise EndOfFile()
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        body = pos + _RECORD_HEAD.size
        pos = body + length
        if pos > size:
            raise EndOfFile()
        if opcode != _MESSAGE_OPCODE:
            continue
        if length < _MESSAGE_HEAD.size:
            raise McapError(f"message record of {length} bytes in a chunk")
        channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, body)
        if channel_id in ids:
            yield McapMessage(
                channel_id=channel_id,
                sequence=sequence,
                log_time=log_time,
                publish_time=publish_time,
                data=data[body + _MESSAGE_HEAD.size : pos],
            )


def _summary_crc_ok(stream: IO[bytes]) -> bool:
    """False when the footer holds a summary CRC that the summary section does not match.

    The summary is only an index: a damaged one is ignored and the data section scanned.
    """
    end = stream.seek(0, io.SEEK_END) - 8 - 4  # magic, then the footer's summary_crc
    stream.seek(end - 16)
    summary_start, _, crc = struct.unpack("<QQI", stream.read(20))
    expected = int(crc)
    if expected == 0 or not 0 < summary_start < end:
        return expected == 0
    stream.seek(int(summary_start))
    return zlib.crc32(stream.read(end - int(summary_start))) == expected


def _data_section_crc(stream: IO[bytes]) -> tuple[int, int] | None:
    """(expected, calculated) CRC-32 of the data section (the bytes before the DataEnd record
    that sits just before the summary); None when that record holds 0 (no CRC) or is not there."""
    end = stream.seek(0, io.SEEK_END) - 8 - 4  # magic, then the footer's summary_crc
    stream.seek(end - 16)
    summary_start = int(struct.unpack("<Q", stream.read(8))[0])
    at = summary_start - 13  # DataEnd: opcode, length 4, data_section_crc
    if at < 8:
        return None
    stream.seek(at)
    opcode, length, expected = struct.unpack("<BQI", stream.read(13))
    if opcode != _DATA_END_OPCODE or length != 4 or expected == 0:
        return None
    stream.seek(0)
    crc, left = 0, at
    while left > 0 and (block := stream.read(min(left, 1 << 20))):
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return int(expected), crc


def _summary_complete(summary: Any) -> bool:
    """True when every channel the chunk indexes and statistics name is in the summary."""
    channels = summary.channels
    for chunk_index in summary.chunk_indexes:
        if any(cid not in channels for cid in chunk_index.message_index_offsets):
            return False
    stats = summary.statistics
    if stats is not None and any(
        cid not in channels for cid, n in stats.channel_message_counts.items() if n
    ):
        return False
    if not channels:  # a summary of schemas only says nothing about topics: scan the data
        return False
    return all(c.schema_id == 0 or c.schema_id in summary.schemas for c in channels.values())
