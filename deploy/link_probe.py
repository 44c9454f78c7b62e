"""What one host of the field network sees of the robot, as a timeline (run inside that host).

Every `period` s it prints one JSON line: wall time, running counts of state, operator image and
goal status samples, the latest state (x, y, v, status) and goal status (with its detail), with
`--diagnostics` each service's latest diagnostics (status and detail: why a robot that should drive
does not; off by default, as they would add to what a probe across the field link measures), and,
given a gateway URL, what the gateway shows the operator (online, e-stop). With `--goal-rtt N` it
first times N goal `get` round trips as the operator CLI makes them (services.gateway.operator.goal). It stops on
SIGINT/SIGTERM or after `--seconds`, closing its session.

    python -m deploy.link_probe SETTINGS_JSON [--gateway URL --token T] [--goal-rtt N] [--seconds S] [--diagnostics]
"""
from __future__ import annotations

import argparse
import json
import signal
import threading
import time
import urllib.request
from typing import Optional

from common import keys as K
from common.codec import DecodeError, decode
from common.config import ZenohSettings
from common.messages import (CompressedRgbd, Diagnostics, Estop, GoalRequest, GoalStatus, OperatorImage, OperatorMap,
                             State)
from common.node import QueryError
from common.session import open_session

WATCHED = {K.STATE: State, K.OPERATOR_IMAGE: OperatorImage, K.GOAL_STATUS: GoalStatus, K.OPERATOR_MAP: OperatorMap,
           K.ESTOP_STATE: Estop}
LEARNER = {K.RGBD_COMPRESSED: CompressedRgbd}  # what a learner on the laptop subscribes to (--learner-frames)


class Timeline:
    """Counts and latest values of the watched keys (Zenoh callbacks only count and keep)."""

    def __init__(self, watched: dict = WATCHED):
        self.watched = watched
        self.counts = {key: 0 for key in watched}
        self.bytes = {key: 0 for key in watched}
        self.state: Optional[State] = None
        self.goal: Optional[GoalStatus] = None
        self.services: dict[str, dict] = {}
        self._lock = threading.Lock()

    def on_diagnostics(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), Diagnostics, str(sample.encoding))
        except DecodeError:
            return
        with self._lock:
            self.services[msg.service] = {"status": msg.status, **msg.detail}

    def on(self, key: str):
        cls = self.watched[key]

        def callback(sample) -> None:
            payload = sample.payload.to_bytes()
            try:
                msg = decode(payload, cls, str(sample.encoding))
            except DecodeError:
                return
            with self._lock:
                self.counts[key] += 1
                self.bytes[key] += len(payload)
                if key == K.STATE:
                    self.state = msg
                elif key == K.GOAL_STATUS:
                    self.goal = msg

        return callback

    def row(self) -> dict:
        with self._lock:
            s, g = self.state, self.goal
            return {"t": time.time(), "counts": dict(self.counts), "bytes": dict(self.bytes),
                    "state": None if s is None else {"x": s.pose.x, "y": s.pose.y, "v": s.v, "mu": s.mu,
                                                     "status": s.status, "stamp": s.stamp},
                    "goal": None if g is None else {"status": g.status, "distance": g.distance, "detail": g.detail},
                    "services": dict(self.services)}


def gateway_view(url: str, token: str, timeout: float = 1.0) -> dict:
    """What the operator's UI shows: online and e-stop, or the error reaching the gateway."""
    request = urllib.request.Request(f"{url.rstrip('/')}/api/status", headers={"Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            status = json.load(response)
    except Exception as exc:  # the gateway may be starting or stopping
        return {"error": str(exc)}
    estop = status.get("estop") or {}
    return {"online": bool(status.get("online")), "estop": bool(estop.get("engaged"))}


def goal_round_trips(session, robot: str, n: int, timeout: float = 10.0) -> list[float]:
    """Milliseconds per goal `get` round trip, as `wayfast goal get` makes it. The timeout is long: during
    a push on a link full both ways a round trip takes 2-3 s, and a shorter one censored them all."""
    from services.gateway import operator

    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        try:
            operator.goal(session, robot, GoalRequest(action="get", client="link-probe"), timeout)
        except (QueryError, ValueError):
            continue
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.link_probe")
    p.add_argument("settings", help="ZenohSettings as JSON (the host's profile session)")
    p.add_argument("--robot", default="wf1")
    p.add_argument("--gateway", help="the gateway's URL on this host")
    p.add_argument("--token", default="")
    p.add_argument("--goal-rtt", type=int, default=0)
    p.add_argument("--period", type=float, default=0.25)
    p.add_argument("--seconds", type=float, default=3600.0)
    p.add_argument("--diagnostics", action="store_true", help="also keep each service's latest diagnostics")
    p.add_argument("--learner-frames", action="store_true",
                   help="also subscribe to the small frames perception sends a learner off the robot")
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(ZenohSettings.model_validate_json(args.settings))
    keys = K.Keys(args.robot)
    timeline = Timeline(WATCHED | LEARNER if args.learner_frames else WATCHED)
    subs = [session.declare_subscriber(keys(key), timeline.on(key)) for key in timeline.watched]
    if args.diagnostics:
        subs.append(session.declare_subscriber(keys.diagnostics(), timeline.on_diagnostics))
    try:
        if args.goal_rtt:
            print(json.dumps({"goal_rtt_ms": goal_round_trips(session, args.robot, args.goal_rtt)}), flush=True)
        end = time.monotonic() + args.seconds
        while not stop.wait(args.period) and time.monotonic() < end:
            row = timeline.row()
            if args.gateway:
                row["gateway"] = gateway_view(args.gateway, args.token)
            print(json.dumps(row), flush=True)
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
