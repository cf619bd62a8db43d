"""CDR decoding of MCAP ros2msg channels with rosbags' generated deserialisers.

mcap_ros2's dynamic decoder walks each message field by field through Python closures: on a
12 s sim episode (12 000 WrenchStamped) it takes 0.39 s a topic, rosbags' deserialiser 0.25 s
(`tests/bench/bench_readers.py`, MCAP rows). Both parse the same concatenated `ros2msg` schema.
rosbags is stricter in one place: it refuses a message with more than 3 bytes after its last
field ("CDR message size mismatch"), which mcap_ros2 reads. So a message rosbags refuses is
decoded by mcap_ros2 instead, and that channel stays with mcap_ros2 from then on: what the
reader accepted before, it still accepts, with the same values.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache, partial
from typing import Any

from mcap.decoder import DecoderFactory
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory as McapRos2DecoderFactory
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype
from rosbags.typesys.store import Typestore

_CDR = "cdr"
_ROS2MSG = "ros2msg"


class Ros2CdrDecoderFactory(DecoderFactory):
    """Decoders for `cdr` messages with a `ros2msg` schema; None for anything else."""

    def __init__(self) -> None:
        self._fallback = McapRos2DecoderFactory()

    def decoder_for(
        self, message_encoding: str, schema: Schema | None
    ) -> Callable[[bytes], Any] | None:
        if message_encoding != _CDR or schema is None or schema.encoding != _ROS2MSG:
            return None
        deserialize = _rosbags_deserializer(schema.name, schema.data)
        if deserialize is None:  # rosbags refuses the schema: mcap_ros2 parses (or refuses) it
            return self._fallback.decoder_for(message_encoding, schema)
        return _Decoder(deserialize, lambda: self._mcap_decoder(schema))

    def _mcap_decoder(self, schema: Schema) -> Callable[[bytes], Any]:
        decode = self._fallback.decoder_for(_CDR, schema)
        if decode is None:  # pragma: no cover - the same schema was accepted above
            raise SerdeError(f"mcap_ros2 has no decoder for {schema.name}")
        return decode


@lru_cache(maxsize=64)
def _rosbags_deserializer(name: str, text: bytes) -> Callable[[bytes], Any] | None:
    """rosbags' deserialiser of the ros2msg schema `name` with definition `text`; None when
    rosbags refuses it. Cached: the reader asks once per topic read and file, and parsing a
    schema and generating its deserialiser cost about 27 ms (a sim episode has 6 reads)."""
    store = get_typestore(Stores.EMPTY)  # one per schema: no clash between schemas
    typename = normalize_msgtype(name)
    try:
        store.register(get_types_from_msg(text.decode(), name))
        store.get_msgdef(typename)  # resolves nested types: KeyError for a missing one
    except Exception:
        return None
    return partial(_deserialize_as, store, typename)


def _deserialize_as(store: Typestore, typename: str, data: bytes) -> Any:
    return store.deserialize_cdr(data, typename)


class _Decoder:
    """rosbags' deserialiser of one type; mcap_ros2's once rosbags refuses a message (this
    state is per reader and channel, so it is not cached with the deserialiser)."""

    def __init__(
        self,
        deserialize: Callable[[bytes], Any],
        fallback: Callable[[], Callable[[bytes], Any]],
    ) -> None:
        self._deserialize = deserialize
        self._make_fallback = fallback
        self._fallback: Callable[[bytes], Any] | None = None

    def __call__(self, data: bytes) -> Any:
        if self._fallback is not None:
            return self._fallback(data)
        try:
            return self._deserialize(data)
        except SerdeError:
            self._fallback = self._make_fallback()
            return self._fallback(data)
