"""rmw_zenoh's wire formats, from its design document (ros2/rmw_zenoh, docs/design.md) and sources
(rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, attachment_helpers.cpp), over real Zenoh sessions.

No ROS 2 install runs here, so the reference is the published format: the data key expression
`<domain>/<topic>/<type>/<hash>` with the design document's `/chatter` example, the 33-byte
attachment of zenoh-ext serialization (int64 sequence number, int64 source timestamp, 16-byte GID
as a length-prefixed sequence), and the liveliness token layout `@ros2_lv/<domain>/<zid>/<nid>/
<eid>/<kind>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`.
"""
from __future__ import annotations

import threading
import time

import pytest
import zenoh

from common.ros2 import rmw
from common.ros2.types import TYPESTORE, ConvertError, serialize
from common.session import open_session
from common.config import ZenohSettings
from common.testing import connect_zenoh, free_port, listen_zenoh, wait_until

# The key expression of `ros2 topic echo /chatter` in rmw_zenoh's design document and README (Jazzy).
CHATTER_KEY = "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def string_msg(text: str):
    return TYPESTORE.types["std_msgs/msg/String"](data=text)


def test_topic_key_is_the_design_documents_example():
    h = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert rmw.topic_key(0, "/chatter", "std_msgs/msg/String", h) == CHATTER_KEY
    assert rmw.topic_key(3, "/robot1/gnss/fix", "sensor_msgs/msg/NavSatFix", "X") == \
        "3/robot1/gnss/fix/sensor_msgs::msg::dds_::NavSatFix_/X"
    for bad in ("/", "", "/a//b", "/a/*"):
        with pytest.raises(ValueError):
            rmw.topic_key(0, bad, "std_msgs/msg/String", h)


def test_attachment_is_33_bytes_seq_stamp_gid():
    gid = bytes(range(16))
    data = rmw.encode_attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(data) == 33
    assert data[:8] == (7).to_bytes(8, "little")
    assert data[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little", signed=True)
    assert data[16] == 16 and data[17:] == gid  # the GID's length prefix, then its bytes
    a = rmw.decode_attachment(data)
    assert (a.sequence, a.source_timestamp_ns, a.gid) == (7, 1_700_000_000_123_456_789, gid)
    # the last: a length byte that zenoh-ext would have tried to allocate (7 PB) before reading, aborting
    for bad in (b"", data[:20], b"\xff" * 40, data[:16] + b"\x04abcd", data[:16] + bytes.fromhex("a5a5a5a5a5a5a5a501") + gid[:8]):
        with pytest.raises(ConvertError) as exc:
            rmw.decode_attachment(bad)
        assert exc.value.kind == "bad_attachment"


def test_qos_and_names_as_rmw_zenoh_writes_them():
    assert rmw.Qos().keyexpr() == "::,10:,:,:,,"  # reliable, volatile, keep last 10: all defaults
    assert rmw.SENSOR_QOS.keyexpr() == "2::,5:,:,:,,"
    assert rmw.LATCHED_QOS.keyexpr() == ":1:,1:,:,:,,"
    assert rmw.mangle("/gnss/fix") == "%gnss%fix" and rmw.mangle("/") == "%" and rmw.mangle("") == "%"


def test_tokens_parse_back():
    node = rmw.parse_token("@ros2_lv/0/aabbcc/0/0/NN/%/%/talker")
    assert (node.kind, node.namespace, node.node) == ("NN", "/", "talker")
    pub = rmw.parse_token("@ros2_lv/0/aabbcc/0/11/MP/%/%robot1/talker/%chatter/std_msgs::msg::dds_::String_/"
                          "RIHS01_df66/::,10:,:,:,,")
    assert (pub.kind, pub.namespace, pub.topic, pub.type_name, pub.qos) == \
        ("MP", "/robot1", "/chatter", "std_msgs::msg::dds_::String_", "::,10:,:,:,,")
    for bad in ("@ros2_lv/0/a/0/0/XX/%/%/n", "wayfast/wf1/state", "@ros2_lv/0/a/0/1/MP/%/%/n"):
        with pytest.raises(ValueError):
            rmw.parse_token(bad)


@pytest.fixture
def two_sessions():
    port = free_port()
    a = open_session(ZenohSettings(**listen_zenoh(port)))
    b = open_session(ZenohSettings(**connect_zenoh(port)))
    time.sleep(0.3)
    yield a, b
    b.close()
    a.close()


def collect(node: rmw.RosNode, topic: str, ros_type: str):
    got, rejected, event = [], [], threading.Event()

    def on_msg(msg, received):
        got.append((msg, received))
        event.set()

    def on_reject(kind, reason):
        rejected.append(kind)
        event.set()

    node.subscription(topic, ros_type, on_msg, on_reject)
    return got, rejected, event



def test_publish_subscribe_with_attachment_and_graph(two_sessions):
    a, b = two_sessions
    talker = rmw.RosNode(a, "talker", "/robot1")
    listener = rmw.RosNode(b, "listener")
    got, rejected, _ = collect(listener, "/robot1/chatter", "std_msgs/msg/String")
    pub = talker.publisher("chatter", "std_msgs/msg/String")  # relative: under the node's namespace
    assert pub.key.startswith("0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_")
    time.sleep(0.3)
    for i in range(3):
        pub.publish(string_msg(f"hello {i}"))
    assert wait_until(lambda: len(got) == 3)
    assert [m.data for m, _ in got] == ["hello 0", "hello 1", "hello 2"]
    assert [r.attachment.sequence for _, r in got] == [1, 2, 3]
    assert {r.attachment.gid for _, r in got} == {pub.gid}
    assert abs(got[0][1].attachment.source_timestamp_ns / 1e9 - time.time()) < 5
    assert not rejected

    entities = rmw.graph(b)
    nodes = {(e.namespace, e.node) for e in entities if e.kind == "NN"}
    assert {("/robot1", "talker"), ("/", "listener")} <= nodes  # what `ros2 node list` shows
    topics = {(e.kind, e.topic, e.type_name) for e in entities if e.kind in ("MP", "MS")}
    assert ("MP", "/robot1/chatter", "std_msgs::msg::dds_::String_") in topics  # `ros2 topic list -t`
    assert ("MS", "/robot1/chatter", "std_msgs::msg::dds_::String_") in topics
    talker.close()
    assert wait_until(lambda: not any(e.node == "talker" for e in rmw.graph(b, timeout=1.0)))
    listener.close()


def test_wrong_type_hash_malformed_cdr_and_wrong_type_are_refused(two_sessions):
    a, b = two_sessions
    listener = rmw.RosNode(b, "listener")
    got, rejected, _ = collect(listener, "/chatter", "std_msgs/msg/String")
    good_key = listener._entities[0].key
    time.sleep(0.3)
    other_hash = good_key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    a.put(other_hash, serialize(string_msg("x"), "std_msgs/msg/String"))
    a.put(good_key, b"\x00\x01\x00\x00\xff\xff\xff\x7f")  # a string length past the payload's end
    a.put("0/chatter/std_msgs::msg::dds_::Int32_/RIHS01_" + "1" * 64, b"\x00\x01\x00\x00\x05\x00\x00\x00")
    a.put(good_key, serialize(string_msg("fine"), "std_msgs/msg/String"))  # no attachment: still accepted
    assert wait_until(lambda: len(rejected) == 3 and len(got) == 1)
    assert sorted(rejected) == ["malformed_cdr", "type_hash", "wrong_type"]
    assert got[0][0].data == "fine" and got[0][1].attachment is None
    listener.close()


def test_humble_uses_the_placeholder_hash(two_sessions):
    a, _ = two_sessions
    node = rmw.RosNode(a, "old_robot", distro="humble")
    pub = node.publisher("/chatter", "std_msgs/msg/String")
    assert pub.key == "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
    node.close()


def test_a_node_refuses_bad_names_and_domains(two_sessions):
    a, _ = two_sessions
    for kwargs in ({"name": "a/b"}, {"name": ""}, {"name": "n", "domain_id": 300},
                   {"name": "n", "attachment_format": "v0"}):
        with pytest.raises(ValueError):
            rmw.RosNode(a, **kwargs)


def test_a_latched_topic_reaches_a_late_subscriber(two_sessions):
    """/tf_static is transient local: a subscription made after the only publish still gets it."""
    a, b = two_sessions
    robot = rmw.RosNode(a, "robot")
    robot.publisher("/tf_static", "std_msgs/msg/String", rmw.LATCHED_QOS).publish(string_msg("latched"))
    time.sleep(0.5)
    late = rmw.RosNode(b, "late")
    got = []
    late.subscription("/tf_static", "std_msgs/msg/String", lambda msg, _: got.append(msg.data),
                      lambda kind, reason: got.append(kind), rmw.LATCHED_QOS)
    assert wait_until(lambda: got == ["latched"])
    late.close()
    robot.close()
