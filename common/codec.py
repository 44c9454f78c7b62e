"""msgpack codec for common.messages: numpy arrays travel as raw bytes with dtype and shape.

The Zenoh encoding carries the schema ("application/msgpack;wayfast.State/1"), so a
receiver rejects a payload it does not understand before unpacking it. Every failure
to decode raises DecodeError, and nothing else.
"""
from __future__ import annotations

from typing import TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from common.messages import REGISTRY, Message

MIME = "application/msgpack"
ARRAY_TAG = "__nd__"  # an array is the map {ARRAY_TAG: [dtype, shape, raw bytes]}
_ALLOWED_DTYPES = {np.dtype(t).str for t in ("u1", "u2", "i2", "i4", "i8", "f2", "f4", "f8", "|b1")}

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """A payload that is malformed, of another schema, or fails validation."""


class EncodeError(ValueError):
    """A message holding something msgpack cannot carry (an integer beyond 64 bits, an object)."""


def encoding_for(cls: type[Message]) -> str:
    return f"{MIME};{cls.schema_id()}"


def _pack_default(obj):
    if isinstance(obj, BaseModel):  # nested models pack field by field, without a model_dump pass
        return obj.__dict__
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        # A memoryview packs as msgpack bin without an intermediate bytes copy.
        return {ARRAY_TAG: [a.dtype.str, list(a.shape), a.data.cast("B") if a.size else b""]}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _unpack_map(obj: dict):
    if ARRAY_TAG not in obj:
        return obj
    try:
        (dtype_str, shape, data), = (obj[ARRAY_TAG],)
        shape = tuple(int(s) for s in shape)
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"malformed array: {exc}") from exc
    if dtype_str not in _ALLOWED_DTYPES or not isinstance(data, bytes):
        raise DecodeError(f"array dtype {dtype_str!r} not allowed")
    dtype = np.dtype(dtype_str)
    count = int(np.prod(shape)) if shape else 1
    if any(s < 0 for s in shape) or count * dtype.itemsize != len(data):
        raise DecodeError(f"array of shape {shape} does not match its {len(data)} bytes")
    # A view on the unpacked bytes, no second copy; arrays from the wire are read-only.
    return np.frombuffer(data, dtype=dtype, count=count).reshape(shape)


def encode(msg: Message) -> bytes:
    header = msg.header
    header.schema_name, header.version = msg.SCHEMA, msg.VERSION
    try:
        return msgpack.packb(msg.__dict__, default=_pack_default, use_bin_type=True)
    except (TypeError, OverflowError, ValueError) as exc:
        raise EncodeError(f"cannot encode {msg.schema_id()}: {exc}") from exc


def decode(payload: bytes | bytearray | memoryview, cls: type[M], encoding: str | None = None) -> M:
    """Decode a payload as `cls`; `encoding` (when given) must name cls's schema."""
    if encoding is not None and encoding != encoding_for(cls):
        raise DecodeError(f"encoding {encoding!r} where {encoding_for(cls)!r} is expected")
    try:
        obj = msgpack.unpackb(payload, object_hook=_unpack_map, raw=False)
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


def decode_any(payload: bytes, encoding: str) -> Message:
    """Decode by the schema the encoding names (for recorders and tools that take any key)."""
    schema = encoding.partition(";")[2]
    cls = REGISTRY.get(schema)
    if cls is None:
        raise DecodeError(f"unknown schema {schema!r}")
    return decode(payload, cls, encoding)
