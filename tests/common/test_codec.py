import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from common import messages as m
from common.codec import DecodeError, decode, decode_any, encode, encoding_for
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


def test_arrays_decode_as_views_without_copy_of_the_payload_buffer():
    out = decode(encode(_map()), m.TraversabilityMap)
    assert not out.mu.flags.writeable and not out.mu.flags.owndata


@pytest.mark.parametrize("mutate", [
    lambda b: b[: len(b) // 2],  # truncated
    lambda b: b"\xc1" + b[1:],  # invalid msgpack byte
    lambda b: b"",
    lambda b: msgpack.packb([1, 2, 3]),  # not a map
    lambda b: msgpack.packb({"header": {"schema_name": "wayfast.TraversabilityMap", "version": 1}}),  # missing fields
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
        decode_any(payload, "application/msgpack;wayfast.Nope/1")


def test_newer_version_is_rejected():
    obj = msgpack.unpackb(encode(m.CmdVel(v=1.0, omega=0.0)))
    obj["header"]["version"] = 2
    with pytest.raises(DecodeError):
        decode(msgpack.packb(obj), m.CmdVel)


def _tamper(msg, path, value):
    obj = msgpack.unpackb(encode(msg), raw=False)
    node = obj
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_nan_and_inf_scalars_are_rejected(value):
    with pytest.raises(DecodeError):
        decode(_tamper(m.CmdVel(v=1.0, omega=0.0), ["v"], value), m.CmdVel)


def test_nan_in_array_is_rejected():
    bad = np.full((2, 2), np.nan, np.float32)
    payload = _tamper(_map(), ["mu"], {"__nd__": ["<f4", [2, 2], bad.tobytes()]})
    with pytest.raises(DecodeError, match="NaN"):
        decode(payload, m.TraversabilityMap)


@pytest.mark.parametrize("array", [
    {"__nd__": ["<f4", [5, 5], b"\x00" * 12]},  # shape does not match bytes
    {"__nd__": ["|O", [1], b"\x00" * 8]},  # object dtype is never decoded
    {"__nd__": ["<f4", [-1], b""]},
    {"__nd__": "nonsense"},
])
def test_bad_arrays_are_rejected(array):
    with pytest.raises(DecodeError):
        decode(_tamper(_map(), ["mu"], array), m.TraversabilityMap)


def test_out_of_range_fields_are_rejected():
    state = m.State(pose=m.Pose3(), covariance=np.eye(6))
    with pytest.raises(DecodeError):
        decode(_tamper(state, ["mu"], 1.5), m.State)
    with pytest.raises(DecodeError):
        decode(_tamper(state, ["covariance"], {"__nd__": ["<f8", [3, 3], np.eye(3).tobytes()]}), m.State)


def test_unencodable_content_raises_encode_error():
    from common.codec import EncodeError

    with pytest.raises(EncodeError):
        encode(m.ModelReply(ok=True, models=[m.ModelInfo(name="x", kind="builtin", card={"n": 2**70})]))
