"""MCAP files of WayFAST traffic, with no Zenoh in sight.

One channel per key; the channel's message encoding is the Zenoh encoding of its samples
("application/wayfast+msgpack;wayfast.State/1"), so a replay republishes them byte for byte, and its
schema is named after the wire schema ("wayfast.State/1", with the pydantic JSON schema as data
for viewers). log_time is the receive time, publish_time the header stamp, sequence the header seq.
Chunks are small and flushed as they close, so a writer killed mid-run leaves a file that reads
back up to its last complete chunk (read_messages stops there instead of failing).
"""
from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from typing import BinaryIO, Iterator, Optional

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from common.codec import peek_header
from common.messages import REGISTRY

# What the mcap reader raises on a file that ends mid-record.
_TORN = (McapError, ValueError, EOFError, OSError, struct.error)

PROFILE = "wayfast"


def header_of(payload: bytes) -> tuple[Optional[float], int]:
    """(stamp, seq) from a message's header without unpacking the rest (images stay untouched)."""
    header = peek_header(payload) or {}  # not a WayFAST message: recorded anyway, without a stamp
    stamp, seq = header.get("stamp"), header.get("seq", 0)
    stamp = float(stamp) if isinstance(stamp, (int, float)) else None
    return stamp, int(seq) if isinstance(seq, int) and seq >= 0 else 0


def _schema_text(schema_id: str) -> bytes:
    cls = REGISTRY.get(schema_id)
    if cls is None:
        return b""
    try:
        return json.dumps(cls.model_json_schema()).encode()
    except Exception:  # a field type without a JSON schema: the name alone still identifies it
        return b""


@dataclass
class Recorded:
    key: str
    encoding: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int


class McapLog:
    """Append samples to an MCAP file; close() writes the summary (and is safe to skip on a crash)."""

    def __init__(self, path: str | os.PathLike, chunk_size: int = 256 * 1024, metadata: Optional[dict] = None):
        self.path = os.fspath(path)
        self._file: BinaryIO = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="wayfast-gateway")
        if metadata:
            self._writer.add_metadata("wayfast", {k: str(v) for k, v in metadata.items()})
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._closed = False

    def _channel(self, key: str, encoding: str) -> int:
        channel = self._channels.get((key, encoding))
        if channel is None:
            schema_name = encoding.partition(";")[2]
            schema = 0
            if schema_name:
                schema = self._schemas.get(schema_name)
                if schema is None:
                    data = _schema_text(schema_name)
                    schema = self._writer.register_schema(schema_name, "jsonschema" if data else "", data)
                    self._schemas[schema_name] = schema
            channel = self._writer.register_channel(key, encoding, schema, {"zenoh_encoding": encoding})
            self._channels[(key, encoding)] = channel
        return channel

    def add(self, key: str, encoding: str, payload: bytes, log_time_ns: int) -> None:
        stamp, seq = header_of(payload)
        publish_ns = int(stamp * 1e9) if stamp is not None and stamp >= 0 else log_time_ns
        position = self._file.tell()
        self._writer.add_message(self._channel(key, encoding), log_time=log_time_ns, data=payload,
                                 publish_time=publish_ns, sequence=seq)
        if self._file.tell() != position:  # a chunk closed: get it to the disk now
            self._file.flush()
        self.counts[key] = self.counts.get(key, 0) + 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()


def read_messages(path: str | os.PathLike, keys: Optional[list[str]] = None) -> Iterator[Recorded]:
    """Messages in log-time order; a file cut short (killed writer) yields what its complete chunks hold."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except _TORN:
            summary = None
        if summary is not None and summary.chunk_indexes:
            f.seek(0)
            for _, channel, message in make_reader(f).iter_messages(topics=keys, log_time_order=True):
                yield _recorded(channel, message)
            return
        f.seek(0)
        # No summary: the writer never finished. Read linearly and stop at the torn tail.
        messages = []
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(topics=keys, log_time_order=False):
                messages.append(_recorded(channel, message))
        except _TORN:
            pass
    messages.sort(key=lambda r: r.log_time_ns)
    yield from messages


def _recorded(channel, message) -> Recorded:
    return Recorded(channel.topic, channel.message_encoding, bytes(message.data), message.log_time,
                    message.publish_time, message.sequence)
