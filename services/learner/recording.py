"""MCAP recordings as the gateway's recorder writes them: one channel per Zenoh key, the channel's
message encoding = the Zenoh encoding ("application/wayfast+msgpack;wayfast.State/1"), payload = the wire bytes (common/codec.py).

Only what learning needs is read: `sensors/rgbd` frames and the estimator's `state`. Truth keys are
never read. A file whose writer was killed (no summary) is read linearly up to its torn tail.
"""
from __future__ import annotations

import os
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from common import keys as K
from common.codec import DecodeError, decode_any, encode, encoding_for
from common.messages import Message, RgbdFrame, State

_TORN = (McapError, ValueError, EOFError, OSError, struct.error)
WANTED = (K.RGBD, K.STATE)


def relative_key(topic: str) -> Optional[str]:
    """'wayfast/wf1/sensors/rgbd' -> 'sensors/rgbd'; None for keys outside wayfast/<robot>/."""
    parts = topic.split("/", 2)
    return parts[2] if len(parts) == 3 and parts[0] == K.ROOT else None


@dataclass
class Sample:
    key: str  # relative key
    log_time_ns: int
    message: Message


class RecordingError(ValueError):
    """A recording none of whose wanted messages can be read (another wire format, say)."""


def read(path: str | os.PathLike, keys: tuple[str, ...] = WANTED,
         errors: Optional[Counter] = None) -> Iterator[Sample]:
    """Decoded samples of the given relative keys, in log-time order; undecodable payloads are skipped
    (and counted by reason in `errors`)."""
    for key, log_time, encoding, data in _raw(Path(path)):
        rel = relative_key(key)
        if rel not in keys:
            continue
        try:
            msg = decode_any(data, encoding)
        except DecodeError as exc:
            if errors is not None:
                errors[f"{encoding}: {exc}"[:200]] += 1
            continue
        yield Sample(rel, log_time, msg)


def _raw(path: Path):
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except _TORN:
            summary = None
        f.seek(0)
        if summary is not None and summary.chunk_indexes:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
                yield channel.topic, message.log_time, channel.message_encoding, message.data
            return
        rows = []
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                rows.append((channel.topic, message.log_time, channel.message_encoding, bytes(message.data)))
        except _TORN:
            pass
    rows.sort(key=lambda r: r[1])
    yield from rows


def metadata(path: str | os.PathLike) -> dict[str, str]:
    """The recording's `wayfast` metadata record (what its writer noted about the run); {} without one."""
    with open(path, "rb") as f:
        try:
            for record in make_reader(f).iter_metadata():
                if record.name == "wayfast":
                    return dict(record.metadata)
        except _TORN:
            pass
    return {}


def message_count(path: str | os.PathLike, keys: tuple[str, ...] = WANTED) -> Optional[int]:
    """Messages of the given relative keys by the recording's summary; None when it has none (a torn file)."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except _TORN:
            return None
    if summary is None or summary.statistics is None:
        return None
    return sum(n for channel, n in summary.statistics.channel_message_counts.items()
               if relative_key(summary.channels[channel].topic) in keys)


def load(path: str | os.PathLike) -> tuple[list[tuple[int, RgbdFrame]], list[tuple[int, State]]]:
    """(frames, states) of a recording, each as (log_time_ns, message) in log-time order.

    RecordingError if it holds frames or states but none of them decodes."""
    frames, states, errors = [], [], Counter()
    for s in read(path, errors=errors):
        if isinstance(s.message, RgbdFrame) and s.key == K.RGBD:
            frames.append((s.log_time_ns, s.message))
        elif isinstance(s.message, State) and s.key == K.STATE:
            states.append((s.log_time_ns, s.message))
    if errors and not frames and not states:
        reason = errors.most_common(1)[0][0]
        raise RecordingError(f"{Path(path).name}: none of its {sum(errors.values())} messages decode ({reason})")
    return frames, states


class RecordingWriter:
    """Writes messages in the recorder's layout (used by `collect` and by tests)."""

    def __init__(self, path: str | os.PathLike, robot: str = "wf1", metadata: Optional[dict] = None):
        self.keys = K.Keys(robot)
        self._file = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self._writer.start(profile="wayfast", library="wayfast-collect")
        if metadata:
            self._writer.add_metadata("wayfast", {k: str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def add_raw(self, relative: str, encoding: str, payload: bytes, log_time_ns: int,
                stamp: Optional[float] = None) -> None:
        channel = self._channels.get(relative)
        if channel is None:
            schema_name = encoding.partition(";")[2]
            schema = self._schemas.get(schema_name)
            if schema is None:
                schema = self._writer.register_schema(schema_name, "", b"")
                self._schemas[schema_name] = schema
            channel = self._writer.register_channel(self.keys(relative), encoding, schema,
                                                    {"zenoh_encoding": encoding})
            self._channels[relative] = channel
        publish = int(stamp * 1e9) if stamp is not None and stamp >= 0 else log_time_ns
        self._writer.add_message(channel, log_time=log_time_ns, data=payload, publish_time=publish)
        self.counts[relative] = self.counts.get(relative, 0) + 1

    def add(self, relative: str, msg: Message, log_time_ns: int) -> None:
        self.add_raw(relative, encoding_for(type(msg)), encode(msg), log_time_ns, msg.header.stamp)

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
