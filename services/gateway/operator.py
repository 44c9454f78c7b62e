"""Operator commands over Zenoh, for the CLI and the gateway alike: goals, e-stop, model requests.

A freshly opened session does not yet know the routes to the robot, so each command first waits
(up to its timeout) until a matching queryable or subscriber is known, then sends once.
"""
from __future__ import annotations

import time

import zenoh

from common import keys as K
from common.codec import DecodeError, decode, encode, encoding_for
from common.messages import Estop, GoalReply, GoalRequest, Message, ModelReply, ModelRequest
from common.node import QueryError


def _wait_matching(entity, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not entity.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True


def ask(session: zenoh.Session, key: str, request: Message, reply_cls, timeout: float,
        priority: zenoh.Priority = zenoh.Priority.DATA):
    querier = session.declare_querier(key, timeout=timeout, priority=priority)
    try:
        if not _wait_matching(querier, timeout):
            raise QueryError(f"nothing serves {key} (is the robot's service up and reachable?)")
        for reply in querier.get(payload=encode(request), encoding=zenoh.Encoding(encoding_for(type(request)))):
            if reply.ok is None:
                raise QueryError(f"{key}: {reply.err.payload.to_string()}")
            try:
                return decode(reply.ok.payload.to_bytes(), reply_cls, str(reply.ok.encoding))
            except DecodeError as exc:
                raise QueryError(f"bad reply from {key}: {exc}") from exc
        raise QueryError(f"no reply from {key} within {timeout:.1f} s")
    finally:
        querier.undeclare()


def goal(session: zenoh.Session, robot: str, request: GoalRequest, timeout: float = 3.0) -> GoalReply:
    return ask(session, K.Keys(robot).goal, request, GoalReply, timeout)


def model(session: zenoh.Session, robot: str, request: ModelRequest, timeout: float = 10.0) -> ModelReply:
    """A model upload goes at background priority: megabytes that must not hold goals back on the link."""
    bulky = request.checkpoint is not None or request.patch is not None
    return ask(session, K.Keys(robot).perception_model, request, ModelReply, timeout,
               zenoh.Priority.BACKGROUND if bulky else zenoh.Priority.DATA)


def estop(session: zenoh.Session, robot: str, engaged: bool, source: str, reason: str = "",
          timeout: float = 2.0, stamp: float | None = None) -> bool:
    """Publish an e-stop (or its release). Returns whether any subscriber was known to receive it."""
    pub = session.declare_publisher(K.Keys(robot).estop, encoding=zenoh.Encoding(encoding_for(Estop)),
                                    priority=zenoh.Priority.REAL_TIME, express=True)
    try:
        matched = _wait_matching(pub, timeout)
        msg = Estop(engaged=engaged, source=source, reason=reason)
        msg.header.stamp = time.time() if stamp is None else stamp
        msg.header.frame_id = source
        pub.put(encode(msg))
        return matched
    finally:
        pub.undeclare()
