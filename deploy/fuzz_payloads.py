"""Seeded mutations of valid wire payloads (common/codec.py's layout), for `wayfast bench fuzz`.

Three layers, each a fault seen on real networks or from buggy peers:
- bytes: bit flips, a truncation, inserted or repeated bytes, a zeroed run, random garbage, nothing;
- the document: a field set to a value of another type (None, 2**70, NaN, inf, a string, a list,
  a nested map), a field dropped or added, an array's dtype, shape or offset changed, the header's
  schema name or version changed, then packed again into a well-formed payload;
- the encoding: another schema's, a garbled one, none.
Valid payloads are mutated on purpose only partly: a mutation that happens to stay valid is also a
test (a NaN in a frame's pixels, a goal 10^6 m away).
"""
from __future__ import annotations

import struct
from typing import Callable, Optional

import msgpack
import numpy as np

from common.codec import ARRAY_EXT, MIME

_LENGTH = struct.Struct("<I")
ODD_VALUES = (None, 2 ** 70, -(2 ** 63), -1, 0, float("nan"), float("inf"), -1e308, "", "x" * 300, [], [1, "a", None],
              {"a": {"b": []}}, True, b"\x00\xff")
BYTE_KINDS = 7  # the first kinds work on any bytes
ARRAY_DTYPES = ("<f4", "<f8", "|u1", "<u2", "<i8", "|b1", "<c16", "O", "")


class Mutator:
    """mutate(payload, encoding) -> (payload, encoding), reproducible from the seed."""

    def __init__(self, seed: int, schemas: list[str]):
        self.rng = np.random.default_rng(seed)
        self.schemas = schemas
        self.kinds: list[tuple[str, Callable]] = [
            ("bitflip", self._bitflip), ("truncate", self._truncate), ("insert", self._insert),
            ("repeat", self._repeat), ("zeros", self._zeros), ("garbage", self._garbage), ("empty", self._empty),
            ("field_value", self._field_value), ("field_drop", self._field_drop), ("field_add", self._field_add),
            ("array_header", self._array_header), ("schema", self._schema), ("encoding", self._encoding),
        ]

    def mutate(self, payload: bytes, encoding: str) -> tuple[bytes, Optional[str], str]:
        """A mutated (payload, encoding) and the mutation's name."""
        name, fn = self.kinds[int(self.rng.integers(len(self.kinds)))]
        out = fn(bytearray(payload), encoding)
        if out is None:  # the document would not unpack: garble the bytes instead
            name, out = "bitflip", self._bitflip(bytearray(payload), encoding)
        data, enc = out
        return bytes(data), enc, name

    def mutate_bytes(self, payload: bytes) -> tuple[bytes, str]:
        """A byte-level mutation only (payloads in another layout than ours: CDR), and its name."""
        name, fn = self.kinds[int(self.rng.integers(BYTE_KINDS))]
        return bytes(fn(bytearray(payload), None)[0]), name

    # ---------------------------------------------------------------- bytes
    def _bitflip(self, b: bytearray, enc):
        if b:
            for i in self.rng.integers(0, len(b), int(self.rng.integers(1, 9))):
                b[i] ^= 1 << int(self.rng.integers(8))
        return b, enc

    def _truncate(self, b: bytearray, enc):
        return b[: int(self.rng.integers(0, max(1, len(b))))], enc

    def _insert(self, b: bytearray, enc):
        at = int(self.rng.integers(0, len(b) + 1))
        return b[:at] + self.rng.bytes(int(self.rng.integers(1, 64))) + b[at:], enc

    def _repeat(self, b: bytearray, enc):
        if not b:
            return b, enc
        i = int(self.rng.integers(0, len(b)))
        j = min(len(b), i + int(self.rng.integers(1, 256)))
        return b[:j] + b[i:j] * int(self.rng.integers(1, 8)) + b[j:], enc

    def _zeros(self, b: bytearray, enc):
        if b:
            i = int(self.rng.integers(0, len(b)))
            n = int(self.rng.integers(1, 128))
            b[i:i + n] = bytes(len(b[i:i + n]))
        return b, enc

    def _garbage(self, b: bytearray, enc):
        return bytearray(self.rng.bytes(int(self.rng.integers(0, 2048)))), enc

    def _empty(self, b: bytearray, enc):
        return bytearray(), enc

    # ---------------------------------------------------------------- the document
    def _split(self, b: bytes):
        if len(b) < _LENGTH.size:
            return None
        (n,) = _LENGTH.unpack_from(b)
        try:
            doc = msgpack.unpackb(bytes(b[4:4 + n]), raw=False, strict_map_key=False)
        except Exception:
            return None
        end = 4 + n
        return (doc, bytes(b[end + (-end % 16):])) if isinstance(doc, dict) else None  # the arrays, unpadded

    def _join(self, doc: dict, tail: bytes, enc):
        try:
            packed = msgpack.packb(doc, use_bin_type=True)
        except (TypeError, OverflowError, ValueError):
            return None
        head = _LENGTH.pack(len(packed)) + packed
        pad = bytes(-len(head) % 16) if tail else b""  # the arrays start where their offsets say
        return bytearray(head + pad + tail), enc

    def _pick(self, doc: dict, depth: int = 0):
        """A (container, key) somewhere in the document (header included)."""
        keys = list(doc)
        if not keys:
            return doc, None
        key = keys[int(self.rng.integers(len(keys)))]
        if isinstance(doc[key], dict) and depth < 3 and self.rng.random() < 0.4:
            return self._pick(doc[key], depth + 1)
        return doc, key

    def _odd(self):
        return ODD_VALUES[int(self.rng.integers(len(ODD_VALUES)))]

    def _on_document(self, b: bytearray, enc, change: Callable[[dict, int], bool]):
        """Unpack the document, let `change(doc, array_bytes)` edit it (False: it could not), pack it again."""
        split = self._split(b)
        if split is None:
            return None
        doc, tail = split
        return self._join(doc, tail, enc) if change(doc, len(tail)) else None

    def _field_value(self, b: bytearray, enc):
        def change(doc, _):
            box, key = self._pick(doc)
            if key is not None:
                box[key] = self._odd()
            return key is not None

        return self._on_document(b, enc, change)

    def _field_drop(self, b: bytearray, enc):
        def change(doc, _):
            box, key = self._pick(doc)
            if key is not None:
                del box[key]
            return key is not None

        return self._on_document(b, enc, change)

    def _field_add(self, b: bytearray, enc):
        def change(doc, _):
            box, _ = self._pick(doc)
            box[f"unknown_{int(self.rng.integers(1000))}"] = self._odd()
            return True

        return self._on_document(b, enc, change)

    def _array_header(self, b: bytearray, enc):
        def change(doc, array_bytes):
            arrays = [(box, k) for box, k in _walk(doc)
                      if isinstance(box[k], msgpack.ExtType) and box[k].code == ARRAY_EXT]
            if not arrays:
                return False
            box, k = arrays[int(self.rng.integers(len(arrays)))]
            dtype, shape, offset = msgpack.unpackb(box[k].data)
            what = int(self.rng.integers(4))
            if what == 0:
                dtype = ARRAY_DTYPES[int(self.rng.integers(len(ARRAY_DTYPES)))]
            elif what == 1 and shape:
                shape = list(shape)
                shape[int(self.rng.integers(len(shape)))] = int(self.rng.choice([0, -1, 1, 2 ** 31, int(shape[0]) + 1]))
            elif what == 2:
                shape = list(shape) + [int(self.rng.integers(0, 5))] if self.rng.random() < 0.5 else list(shape)[:-1]
            else:
                offset = int(self.rng.choice([-16, 1, 2 ** 40, array_bytes]))
            box[k] = msgpack.ExtType(ARRAY_EXT, msgpack.packb([dtype, shape, offset]))
            return True

        return self._on_document(b, enc, change) or self._field_value(b, enc)

    def _schema(self, b: bytearray, enc):
        def change(doc, _):
            header = doc.get("header")
            if not isinstance(header, dict):
                return False
            if self.rng.random() < 0.5:
                header["schema_name"] = self.schemas[int(self.rng.integers(len(self.schemas)))].split("/")[0]
            else:
                header["version"] = int(self.rng.choice([0, 2, 99, -1]))
            return True

        return self._on_document(b, enc, change)

    # ---------------------------------------------------------------- the encoding
    def _encoding(self, b: bytearray, enc):
        choice = int(self.rng.integers(3))
        if choice == 0:
            return b, f"{MIME};{self.schemas[int(self.rng.integers(len(self.schemas)))]}"
        if choice == 1:
            return b, (enc or "")[: int(self.rng.integers(0, len(enc or "") + 1))] + "\x00garbage"
        return b, None


def _walk(doc, depth: int = 0):
    """(container, key) of every value in a nested msgpack document."""
    if depth > 4:
        return
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for k, v in items:
        yield doc, k
        if isinstance(v, (dict, list)):
            yield from _walk(v, depth + 1)
