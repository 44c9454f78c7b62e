import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from common import messages as m
from common.codec import ALIGN, ARRAY_EXT, DecodeError, decode, decode_any, encode, encoding_for, peek_header
from tests.common.message_examples import STRATEGIES, assert_same


def test_every_registered_message_has_a_strategy():
    assert set(STRATEGIES) == set(m.REGISTRY.values())


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
def test_round_trip(cls):
    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(STRATEGIES[cls])
    def check(msg):
        payload = encode(msg)
        out = decode(payload, cls, encoding_for(cls))
        assert out.header.schema_name == cls.SCHEMA and out.header.version == cls.VERSION
        assert_same(msg, out)
        assert_same(decode_any(payload, encoding_for(cls)), out)

    check()


def _map():
    return m.TraversabilityMap(kind="image", mu=np.full((24, 42), 0.5, np.float32))


def _split(payload: bytes) -> tuple[dict, bytes]:
    """The payload's msgpack document and its array bytes, read by the documented layout."""
    (n,) = struct.unpack_from("<I", payload)
    start = 4 + n + (-(4 + n) % ALIGN)
    return msgpack.unpackb(payload[4:4 + n], raw=False), payload[start:]  # arrays stay ExtType


def _array(dtype, shape, offset, code=ARRAY_EXT):
    return msgpack.ExtType(code, msgpack.packb([dtype, shape, offset]))


def _frame(document, arrays: bytes = b"") -> bytes:
    doc = msgpack.packb(document, use_bin_type=True)
    return struct.pack("<I", len(doc)) + doc + bytes(-(4 + len(doc)) % ALIGN) + arrays


def test_arrays_decode_as_views_on_the_payload_without_copy():
    payload = encode(m.State(pose=m.Pose3(), covariance=np.eye(6)))
    out = decode(payload, m.State)
    assert not out.covariance.flags.writeable and not out.covariance.flags.owndata
    start = np.frombuffer(payload, np.uint8).ctypes.data
    address = out.covariance.ctypes.data
    assert start <= address < start + len(payload) and (address - start) % ALIGN == 0


def test_layout_is_length_document_then_aligned_array_bytes():
    msg = m.TraversabilityMap(kind="image", mu=np.arange(6, dtype=np.float32).reshape(2, 3),
                              T_base_camera=np.eye(4))
    document, arrays = _split(encode(msg))
    assert document["mu"] == _array("<f4", [2, 3], 0)
    assert document["T_base_camera"] == _array("<f8", [4, 4], 32)  # 24 bytes of mu, padded to 32
    assert arrays[:24] == msg.mu.tobytes() and arrays[32:32 + 128] == np.eye(4).tobytes()


def test_peek_header_reads_only_the_header():
    payload = encode(m.State(header=m.Header(stamp=12.5, seq=7), pose=m.Pose3(), covariance=np.eye(6)))
    assert peek_header(payload)["stamp"] == 12.5 and peek_header(payload)["seq"] == 7
    for junk in (b"", b"\x00garbage", b"\xff\xff\xff\xff", _frame([1, 2])):
        assert peek_header(junk) is None


@pytest.mark.parametrize("mutate", [
    lambda b: b[: len(b) // 2],  # truncated
    lambda b: b[:4] + b"\xc1" + b[5:],  # invalid msgpack byte
    lambda b: b"",
    lambda b: b"\x01\x02",  # shorter than the length prefix
    lambda b: b"\xff\xff\xff\x7f" + b[4:],  # document longer than the payload
    lambda b: msgpack.packb(_split(b)[0]),  # a bare msgpack document, without the framing
    lambda b: _frame([1, 2, 3]),  # not a map
    lambda b: _frame({"header": {"schema_name": "wayfast.TraversabilityMap", "version": 1}}),  # missing fields
])
def test_malformed_payload_raises_decode_error(mutate):
    with pytest.raises(DecodeError):
        decode(mutate(encode(_map())), m.TraversabilityMap)


def test_wrong_schema_is_rejected_by_encoding_and_by_header():
    payload = encode(m.CmdVel(v=1.0, omega=0.0))
    with pytest.raises(DecodeError, match="encoding"):
        decode(payload, m.State, encoding_for(m.CmdVel))
    with pytest.raises(DecodeError, match="header"):
        decode(payload, m.State)
    with pytest.raises(DecodeError, match="unknown schema"):
        decode_any(payload, "application/wayfast+msgpack;wayfast.Nope/1")
    with pytest.raises(DecodeError, match="encoding"):  # the plain-msgpack wire of before
        decode(payload, m.CmdVel, "application/msgpack;wayfast.CmdVel/1")


def test_newer_version_is_rejected():
    obj, _ = _split(encode(m.CmdVel(v=1.0, omega=0.0)))
    obj["header"]["version"] = 2
    with pytest.raises(DecodeError):
        decode(_frame(obj), m.CmdVel)


def test_cmd_vel_source_stamp_round_trips_and_older_commands_still_decode():
    sent = m.CmdVel(v=0.5, omega=0.1, source_stamp=12.25)
    assert decode(encode(sent), m.CmdVel, encoding_for(m.CmdVel)).source_stamp == 12.25
    obj, _ = _split(encode(m.CmdVel(v=0.5, omega=0.1)))
    del obj["source_stamp"]  # as recorded before the field existed
    assert decode(_frame(obj), m.CmdVel).source_stamp is None


def _tamper(msg, path, value, arrays: bytes | None = None):
    obj, tail = _split(encode(msg))
    node = obj
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return _frame(obj, tail if arrays is None else arrays)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_nan_and_inf_scalars_are_rejected(value):
    with pytest.raises(DecodeError):
        decode(_tamper(m.CmdVel(v=1.0, omega=0.0), ["v"], value), m.CmdVel)


def test_nan_in_array_is_rejected():
    bad = np.full((2, 2), np.nan, np.float32)
    payload = _tamper(_map(), ["mu"], _array("<f4", [2, 2], 0), bad.tobytes())
    with pytest.raises(DecodeError, match="NaN"):
        decode(payload, m.TraversabilityMap)


@pytest.mark.parametrize("array", [
    ["<f4", [100, 100], 0],  # more elements than the payload holds
    ["<f4", [2, 2], 24 * 42 * 4],  # starts past the end
    ["<f4", [2, 2], -16],  # before the array bytes
    ["|O", [1], 0],  # object dtype is never decoded
    ["<f4", [-1], 0],
    ["<f4", [2, 2], "x"],
    "nonsense",
])
def test_bad_arrays_are_rejected(array):
    with pytest.raises(DecodeError):
        decode(_tamper(_map(), ["mu"], msgpack.ExtType(ARRAY_EXT, msgpack.packb(array))), m.TraversabilityMap)


def test_unknown_extension_and_free_dicts_that_look_like_arrays():
    with pytest.raises(DecodeError, match="extension"):
        decode(_tamper(_map(), ["mu"], _array("<f4", [2, 2], 0, code=9)), m.TraversabilityMap)
    reply = m.ModelReply(ok=True, models=[m.ModelInfo(name="x", kind="builtin", card={"__nd__": ["<f4", [1], 0]})])
    assert decode(encode(reply), m.ModelReply).models[0].card == {"__nd__": ["<f4", [1], 0]}


def test_out_of_range_fields_are_rejected():
    state = m.State(pose=m.Pose3(), covariance=np.eye(6))
    with pytest.raises(DecodeError):
        decode(_tamper(state, ["mu"], 1.5), m.State)
    with pytest.raises(DecodeError):
        decode(_tamper(state, ["covariance"], _array("<f8", [3, 3], 0)), m.State)


def test_unencodable_content_raises_encode_error():
    from common.codec import EncodeError

    with pytest.raises(EncodeError):
        encode(m.ModelReply(ok=True, models=[m.ModelInfo(name="x", kind="builtin", card={"n": 2**70})]))


def test_a_message_whose_only_array_is_empty_round_trips():
    # Empty arrays take no bytes, so such a payload ends with its document (no array section, no padding).
    msg = m.OperatorMap(png=b"\x89PNG", rows=1, cols=3, origin_x=0.0, origin_y=0.0, resolution=0.25,
                        route=np.zeros((0, 2), np.float32))
    payload = encode(msg)
    back = decode(payload, m.OperatorMap)
    assert back.route.shape == (0, 2) and back.route.dtype == np.float32 and back.png == b"\x89PNG"
