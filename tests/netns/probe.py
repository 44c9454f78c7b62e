"""Run inside a namespace: open a session, listen to the robot's keys, and (in command mode) try to
command it: publish cmd_vel and a forged "e-stop released" latch (`estop/state`) stamped with this
probe's name, and set a goal. Prints JSON."""
import json
import sys
import time

import zenoh

from common import keys as K
from common.codec import DecodeError, decode, encode, encoding_for
from common.config import ZenohSettings
from common.messages import CmdVel, Estop, GoalReply, GoalRequest, Header
from common.node import QueryError, query
from common.session import open_session


def main(settings_json: str, name: str, seconds: float, command: bool) -> None:
    z = ZenohSettings.model_validate_json(settings_json)
    keys = K.Keys("wf1")
    out = {"opened": False, "samples": {}, "commands_from": {}, "estop_states_from": {}, "goal": None}
    try:
        session = open_session(z)
    except Exception as exc:
        out["open_error"] = str(exc)
        print(json.dumps(out))
        return
    out["opened"] = True

    def seen(sample):
        key = keys.relative(str(sample.key_expr))
        senders = {K.CMD_VEL: (CmdVel, "commands_from"), K.ESTOP_STATE: (Estop, "estop_states_from")}
        if key in senders:
            cls, field = senders[key]
            try:
                frame = decode(sample.payload.to_bytes(), cls, str(sample.encoding)).header.frame_id
            except DecodeError:
                frame = "?"
            if frame == f"probe-{name}":
                return  # this session's own puts, delivered locally: not something the network sent
            out[field][frame] = out[field].get(frame, 0) + 1
        out["samples"][key] = out["samples"].get(key, 0) + 1

    sub = session.declare_subscriber(keys("**"), seen)
    payload = encode(CmdVel(header=Header(frame_id=f"probe-{name}"), v=1.5, omega=0.0))
    forged = encode(Estop(header=Header(frame_id=f"probe-{name}"), engaged=False, source="forged"))
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if command:
            session.put(keys(K.CMD_VEL), payload, encoding=zenoh.Encoding(encoding_for(CmdVel)))
            session.put(keys(K.ESTOP_STATE), forged, encoding=zenoh.Encoding(encoding_for(Estop)))
        time.sleep(0.1)
    if command:
        try:
            reply = query(session, keys(K.GOAL), GoalRequest(action="set", x=3.0, y=0.0, client=name), GoalReply, 3.0)
            out["goal"] = {"accepted": reply.accepted, "reason": reply.reason}
        except QueryError as exc:
            out["goal"] = {"error": str(exc)}
    sub.undeclare()
    session.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4] == "command")
