"""msgpack codec for common.messages: numpy arrays travel as raw bytes with dtype and shape.

Payload layout: a 4-byte little-endian length, the msgpack document of the message, then the raw
bytes of its arrays, each starting on a 16-byte boundary. In the document an array is the msgpack
extension ARRAY_EXT holding msgpack [dtype, shape, offset], the offset counted from the first array
byte (an extension type, so that no free-form dict in a message can be mistaken for an array). Arrays stay
out of the msgpack document so that encoding copies them once (as a plain put of the bytes would)
and decoding does not copy them at all: a decoded array is a read-only view on the payload.

The Zenoh encoding carries the schema ("application/wayfast+msgpack;wayfast.State/1"), so a
receiver rejects a payload it does not understand before unpacking it. Every failure
to decode raises DecodeError, and nothing else.
"""
from __future__ import annotations

import math
import struct
from typing import Optional, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from common.messages import REGISTRY, Message

MIME = "application/wayfast+msgpack"
ARRAY_EXT = 1
ALIGN = 16
_LENGTH = struct.Struct("<I")
_PAD = bytes(ALIGN)
_DTYPES = {np.dtype(t).str: np.dtype(t) for t in ("u1", "u2", "i2", "i4", "i8", "f2", "f4", "f8", "|b1")}

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """A payload that is malformed, of another schema, or fails validation."""


class EncodeError(ValueError):
    """A message holding something msgpack cannot carry (an integer beyond 64 bits, an object)."""


def encoding_for(cls: type[Message]) -> str:
    return f"{MIME};{cls.schema_id()}"


def _padding(n: int) -> int:
    return -n % ALIGN


def encode(msg: Message) -> bytes:
    header = msg.header
    header.schema_name, header.version = msg.SCHEMA, msg.VERSION
    arrays: list[memoryview] = []
    tail = 0

    def default(obj):
        nonlocal tail
        if isinstance(obj, BaseModel):  # nested models pack field by field, without a model_dump pass
            return obj.__dict__
        if isinstance(obj, np.ndarray):
            a = np.ascontiguousarray(obj)
            ref = msgpack.ExtType(ARRAY_EXT, msgpack.packb([a.dtype.str, list(a.shape), tail]))
            if a.nbytes:
                arrays.append(a.data.cast("B"))
                tail += a.nbytes + _padding(a.nbytes)
            return ref
        if isinstance(obj, np.generic):
            return obj.item()
        raise TypeError(f"cannot encode {type(obj).__name__}")

    try:
        document = msgpack.packb(msg.__dict__, default=default, use_bin_type=True)
    except (TypeError, OverflowError, ValueError) as exc:
        raise EncodeError(f"cannot encode {msg.schema_id()}: {exc}") from exc
    parts = [_LENGTH.pack(len(document)), document]
    if arrays:
        parts.append(_PAD[:_padding(_LENGTH.size + len(document))])
        for a in arrays:
            parts += (a, _PAD[:_padding(a.nbytes)])
    return b"".join(parts)


def _split(payload) -> tuple[memoryview, int]:
    """(the msgpack document, where the array bytes start)."""
    if len(payload) < _LENGTH.size:
        raise DecodeError(f"payload of {len(payload)} bytes is truncated")
    (length,) = _LENGTH.unpack_from(payload)
    end = _LENGTH.size + length
    if end > len(payload):
        raise DecodeError(f"document of {length} bytes overruns the {len(payload)}-byte payload")
    return memoryview(payload)[_LENGTH.size:end], end + _padding(end)


def _array_hook(payload, base: int):
    def hook(code: int, data: bytes):
        if code != ARRAY_EXT:
            raise DecodeError(f"unknown msgpack extension {code}")
        try:
            dtype_str, shape, offset = msgpack.unpackb(data)
            shape, offset = tuple(int(s) for s in shape), int(offset)
        except (TypeError, ValueError, msgpack.UnpackException) as exc:
            raise DecodeError(f"malformed array: {exc}") from exc
        dtype = _DTYPES.get(dtype_str) if isinstance(dtype_str, str) else None
        if dtype is None:
            raise DecodeError(f"array dtype {dtype_str!r} not allowed")
        count = math.prod(shape)
        start = base + offset
        if any(s < 0 for s in shape) or offset < 0:
            raise DecodeError(f"array of shape {shape} at offset {offset} is malformed")
        if count == 0:  # no bytes: a message whose arrays are all empty has no array section at all
            return np.empty(shape, dtype)
        if start + count * dtype.itemsize > len(payload):
            raise DecodeError(f"array of shape {shape} at offset {offset} overruns the payload")
        return np.frombuffer(payload, dtype=dtype, count=count, offset=start).reshape(shape)

    return hook


def decode(payload: bytes | bytearray | memoryview, cls: type[M], encoding: str | None = None) -> M:
    """Decode a payload as `cls`; `encoding` (when given) must name cls's schema."""
    if encoding is not None and encoding != encoding_for(cls):
        raise DecodeError(f"encoding {encoding!r} where {encoding_for(cls)!r} is expected")
    document, base = _split(payload)
    try:
        obj = msgpack.unpackb(document, ext_hook=_array_hook(payload, base), raw=False)
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises many types for truncated or garbage input
        raise DecodeError(f"malformed msgpack: {exc}") from exc
    if not isinstance(obj, dict):
        raise DecodeError(f"payload is a {type(obj).__name__}, not a message")
    header = obj.get("header")
    if not isinstance(header, dict) or header.get("schema_name") != cls.SCHEMA or header.get("version") != cls.VERSION:
        raise DecodeError(f"header does not name {cls.schema_id()}")
    try:
        return cls.model_validate(obj)
    except ValidationError as exc:
        raise DecodeError(f"invalid {cls.schema_id()}: {exc.error_count()} error(s): {exc.errors()[0]['msg']}") from exc


def peek_header(payload) -> Optional[dict]:
    """A message's header (a dict, unvalidated) without unpacking the rest; None if there is none."""
    try:
        unpacker = msgpack.Unpacker(raw=False)
        unpacker.feed(_split(payload)[0])
        for _ in range(unpacker.read_map_header()):
            if unpacker.unpack() == "header":
                header = unpacker.unpack()
                return header if isinstance(header, dict) else None
            unpacker.skip()
    except Exception:
        return None
    return None


def decode_any(payload: bytes, encoding: str) -> Message:
    """Decode by the schema the encoding names (for recorders and tools that take any key)."""
    schema = encoding.partition(";")[2]
    cls = REGISTRY.get(schema)
    if cls is None:
        raise DecodeError(f"unknown schema {schema!r}")
    return decode(payload, cls, encoding)
