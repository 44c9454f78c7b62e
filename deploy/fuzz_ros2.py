"""The ROS 2 side of `wayfast bench fuzz`: seeded garbage on every ROS 2 topic the bridge subscribes to.

A robot's ROS 2 graph is not ours to trust: a driver built against another message definition, a
sample cut short by a dropped link, a node that publishes NaN. The bridge says which topics it takes
(diagnostics `detail.ros2_inputs`: topic -> type). Each gets, on its rmw_zenoh data key (ros2/rmw_zenoh,
docs/design.md: `<domain>/<topic>/<dds type>/<RIHS01 hash>`, attachment (sequence, source timestamp,
GID)), mutations of a valid sample:
- the CDR bytes (deploy/fuzz_payloads.py's byte mutations);
- one field of the decoded message set to an odd value (NaN, inf, a huge or negative number, an empty
  or long string, a sequence emptied or cut), serialized again, so it is well-formed CDR;
- the key's type hash or type name changed (another definition, another distro);
- the attachment garbled or left out.
Valid samples are what the robot publishes on the topic (the sim, in the sim-ros2 profile) or, where
nothing does, built (a goal pose, an e-stop Bool that releases). Each is restamped with the stack's
clock first, so a mutation that stays valid gets past the bridge's stamp order to the conversion.
Rejections are the bridge's `rejected/ros2<topic>/<kind>` counters.
"""
from __future__ import annotations

import copy
import dataclasses
import time
from typing import Any, Callable, Optional

import numpy as np

from common.ros2 import convert
from common.ros2.rmw import encode_attachment, topic_key
from common.ros2.types import TYPESTORE, ConvertError, dds_type_name, deserialize, serialize, type_hash
from deploy.fuzz_payloads import Mutator

_T = TYPESTORE.types
ODD_FLOATS = (float("nan"), float("inf"), -float("inf"), 1e308, -1e308, -1.0, 0.0)
ODD_INTS = (0, 1, 2 ** 31 - 1, 2 ** 32 - 1, 65535, 255)
ODD_STRINGS = ("", "x" * 300, "/", "odom\x00", "\u00e9\u4e2d")
# Topics no robot publishes by itself: a valid sample of each type, built at the stack's time t.
BUILT: dict[str, Callable[[float], Any]] = {
    "geometry_msgs/msg/PoseStamped": lambda t: _T["geometry_msgs/msg/PoseStamped"](
        header=convert.header(t, "map"),
        pose=_T["geometry_msgs/msg/Pose"](position=_T["geometry_msgs/msg/Point"](x=3.0, y=1.0, z=0.0),
                                          orientation=_T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))),
    "std_msgs/msg/Bool": lambda t: _T["std_msgs/msg/Bool"](data=False),
}


def ros2_receivers(latest: dict) -> tuple[dict[str, dict], int]:
    """(topic -> {"type", "services"}, the ROS domain) over every service's `detail.ros2_inputs`."""
    out: dict[str, dict] = {}
    domain = 0
    for service, d in sorted(latest.items()):
        for topic, ros_type in (d.detail.get("ros2_inputs") or {}).items():
            out.setdefault(topic, {"type": ros_type, "services": []})["services"].append(service)
            domain = int(d.detail.get("ros2_domain_id", 0))
    return out, domain


def record_examples(session, domain_id: int, seconds: float) -> dict[str, bytes]:
    """The newest CDR payload on each ROS 2 data key of the domain over `seconds`."""
    seen: dict[str, bytes] = {}

    def on(sample) -> None:
        seen[str(sample.key_expr)] = sample.payload.to_bytes()

    sub = session.declare_subscriber(f"{domain_id}/**", on)
    time.sleep(seconds)
    sub.undeclare()
    return seen


def example_for(topic: str, ros_type: str, domain_id: int, recorded: dict[str, bytes], now: float) -> Optional[Any]:
    """A valid message for the topic: the robot's last one, or a built one; None if neither."""
    payload = recorded.get(topic_key(domain_id, topic, ros_type, type_hash(ros_type)))
    if payload is not None:
        try:
            return deserialize(payload, ros_type)
        except ConvertError:
            return None
    return BUILT[ros_type](now) if ros_type in BUILT else None


def restamped(msg: Any, t: float) -> Any:
    """The message at time t (a copy): its header's stamp, each transform's, or a Clock's time."""
    msg = copy.deepcopy(msg)
    stamp = convert.ros_time(t)
    if hasattr(msg, "header"):
        msg.header.stamp = stamp
    if hasattr(msg, "clock"):
        msg.clock = stamp
    for transform in getattr(msg, "transforms", []):
        transform.header.stamp = stamp
    return msg


class RosMutator:
    """mutate(msg, ros_type) -> (key suffix type chunk and hash, CDR payload, attachment or None, kind)."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.bytes = Mutator(seed + 1, [])
        self.gid = self.rng.bytes(16)
        self.sequence = 0

    def mutate(self, msg: Any, ros_type: str) -> tuple[str, str, bytes, Optional[bytes], str]:
        dds, hash_ = dds_type_name(ros_type), type_hash(ros_type)
        payload = serialize(msg, ros_type)
        self.sequence += 1
        attachment: Optional[bytes] = encode_attachment(self.sequence, time.time_ns(), self.gid)
        roll = self.rng.random()
        if roll < 0.4:
            payload, kind = self.bytes.mutate_bytes(payload)
        elif roll < 0.75:
            payload, kind = self._field(msg, ros_type, payload)
        elif roll < 0.85:
            kind = "type_hash"
            hash_ = "RIHS01_" + self.rng.bytes(32).hex() if self.rng.random() < 0.7 else "TypeHashNotSupported"
        elif roll < 0.9:
            kind, dds = "type_name", dds_type_name(str(self.rng.choice(list(_T))))
        else:
            kind = "attachment"
            attachment = None if self.rng.random() < 0.5 else self.rng.bytes(int(self.rng.integers(0, 40)))
        return dds, hash_, payload, attachment, kind

    def _field(self, msg: Any, ros_type: str, valid: bytes) -> tuple[bytes, str]:
        """One leaf of the message set to an odd value, serialized again; bytes mutated if it does not serialize."""
        odd = copy.deepcopy(msg)
        leaves = list(_leaves(odd))
        if leaves:
            box, name = leaves[int(self.rng.integers(len(leaves)))]
            setattr(box, name, self._odd(getattr(box, name)))
            try:
                return serialize(odd, ros_type), f"field:{name}"
            except Exception:  # rosbags refuses a value its type cannot carry: a wire fault, not a CDR one
                pass
        return self.bytes.mutate_bytes(valid)

    def _odd(self, value: Any) -> Any:
        pick = lambda options: options[int(self.rng.integers(len(options)))]  # noqa: E731
        if isinstance(value, bool):
            return not value
        if isinstance(value, float):
            return pick(ODD_FLOATS)
        if isinstance(value, int):
            return pick(ODD_INTS)
        if isinstance(value, str):
            return pick(ODD_STRINGS)
        if isinstance(value, np.ndarray):
            out = value.copy()
            if out.size and self.rng.random() < 0.5:
                if out.dtype.kind == "f":
                    out.flat[int(self.rng.integers(out.size))] = pick(ODD_FLOATS)
                    return out
                return out[: int(self.rng.integers(0, out.size))]
            return np.concatenate([out, out]) if out.size else out
        if isinstance(value, list):
            return [] if value and self.rng.random() < 0.5 else value + value
        return value


def _leaves(msg: Any, depth: int = 0):
    """(object, field name) of every field of a message, nested messages' included."""
    if depth > 5 or not dataclasses.is_dataclass(msg):
        return
    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, depth + 1)
        else:
            yield msg, f.name
            if isinstance(value, list):
                for item in value[:2]:
                    yield from _leaves(item, depth + 1)


def fuzz_topic(session, domain_id: int, topic: str, ros_type: str, example: Any, mutator: RosMutator, n: int,
               bytes_per_s: float, now: Callable[[], float], ahead_s: float) -> dict:
    """n mutations of `example` on the topic's data key; what was sent, by kind. The stamps run on from the
    stack's clock at the start: fuzzing /clock moves that clock, and the fuzz must not follow its own garbage."""
    prefix = topic_key(domain_id, topic, ros_type, type_hash(ros_type)).rsplit("/", 2)[0]
    kinds: dict[str, int] = {}
    start, wall = now() + ahead_s, time.monotonic()
    for i in range(n):
        msg = restamped(example, start + time.monotonic() - wall + 1e-6 * i)
        dds, hash_, payload, attachment, kind = mutator.mutate(msg, ros_type)
        kind = kind.split(":")[0]
        kinds[kind] = kinds.get(kind, 0) + 1
        kw = {"attachment": attachment} if attachment is not None else {}
        session.put(f"{prefix}/{dds}/{hash_}", payload, **kw)
        time.sleep(max(1e-4, len(payload) / bytes_per_s))
    return {"sent": n, "type": ros_type, "mutations": kinds}
