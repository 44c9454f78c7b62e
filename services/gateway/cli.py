"""`wayfast goal|estop|record|replay|gateway`: operator commands straight over Zenoh, and the gateway service."""
from __future__ import annotations

import getpass
import socket
import sys
import threading
import time

from common import keys as K
from common.cli_options import add_network_args, client_settings
from common.codec import DecodeError, decode
from common.config import ServiceSettings
from common.messages import Clock, GoalRequest
from common.node import QueryError
from common.session import open_session


def _client_name() -> str:
    return f"{getpass.getuser()}@{socket.gethostname()} (cli)"


def _now(session, settings: ServiceSettings, wait_s: float = 1.0) -> float:
    """A stamp on the stack's clock: the sim's `clock` key in the sim profile, else wall time."""
    if settings.clock != "sim":
        return time.time()
    got: list[float] = []
    seen = threading.Event()

    def on_clock(sample) -> None:
        try:
            got.append(decode(sample.payload.to_bytes(), Clock, str(sample.encoding)).time)
            seen.set()
        except DecodeError:
            pass

    sub = session.declare_subscriber(K.Keys(settings.robot).clock, on_clock)
    try:
        seen.wait(wait_s)
    finally:
        sub.undeclare()
    return got[-1] if got else time.time()


# ------------------------------------------------------------------ goal
def cmd_goal(args) -> int:
    from services.gateway import operator

    words = args.target
    if words in (["cancel"], ["get"], ["status"]):
        request = GoalRequest(action="cancel" if words[0] == "cancel" else "get", client=_client_name())
    elif len(words) == 2:
        try:
            x, y = float(words[0]), float(words[1])
        except ValueError:
            print(f"goal: expected X Y (metres, world ENU), 'cancel' or 'get'; got {' '.join(words)}", file=sys.stderr)
            return 2
        request = GoalRequest(action="set", x=x, y=y, tolerance=args.tolerance, client=_client_name())
    else:
        print("goal: expected X Y, 'cancel' or 'get'", file=sys.stderr)
        return 2
    settings = client_settings(args)
    session = open_session(settings.zenoh)
    try:
        reply = operator.goal(session, settings.robot, request, args.timeout)
    except (QueryError, ValueError) as exc:
        print(f"goal: {exc}", file=sys.stderr)
        return 1
    finally:
        session.close()
    status = reply.status
    where = f" goal=({status.goal_x:.2f}, {status.goal_y:.2f})" if status.goal_x is not None and status.goal_y is not None else ""
    dist = f" distance={status.distance:.2f} m" if status.distance is not None else ""
    verdict = "accepted" if reply.accepted else f"rejected: {reply.reason}"
    print(f"{request.action}: {verdict}; status={status.status}{where}{dist}")
    return 0 if reply.accepted else 1


# ------------------------------------------------------------------ estop
def cmd_estop(args) -> int:
    from services.gateway import operator

    settings = client_settings(args)
    session = open_session(settings.zenoh)
    try:
        stamp = _now(session, settings)
        matched = operator.estop(session, settings.robot, engaged=not args.release, source=_client_name(),
                                 reason=args.reason, timeout=args.timeout, stamp=stamp)
        time.sleep(0.2)  # let the sample leave before the session closes
    finally:
        session.close()
    what = "released" if args.release else "ENGAGED"
    if not matched:
        print(f"estop {what}, but no subscriber on {K.Keys(settings.robot).estop} was seen "
              f"within {args.timeout:.1f} s: is the robot reachable?", file=sys.stderr)
        return 1
    print(f"estop {what} on {settings.robot}")
    return 0


# ------------------------------------------------------------------ record / replay
def cmd_record(args) -> int:
    from services.gateway.recorder import Recorder

    settings = client_settings(args)
    session = open_session(settings.zenoh)
    stop = threading.Event()
    _stop_on_signals(stop)
    recorder = Recorder(session, settings.robot, args.output, keys=args.keys or None, truth=args.truth,
                        chunk_size=args.chunk_kb * 1024)
    print(f"recording {', '.join(recorder.relative_keys)} under {recorder.keys.prefix}/ to {args.output} "
          f"({'with' if args.truth else 'without'} truth); Ctrl-C to stop", flush=True)
    try:
        from tqdm import tqdm

        with tqdm(unit="msg", desc="recorded", disable=args.quiet) as bar:
            started = time.monotonic()
            while not stop.wait(0.5):
                bar.update(recorder.messages - bar.n)
                if args.duration and time.monotonic() - started >= args.duration:
                    break
            bar.update(recorder.messages - bar.n)
    finally:
        recorder.close()
        session.close()
    for key, n in sorted(recorder.counts.items()):
        print(f"{n:8d}  {key}")
    print(f"{recorder.messages} messages, {recorder.dropped} dropped -> {args.output}")
    return 0


def cmd_replay(args) -> int:
    from services.gateway.recorder import count_selected, replay

    settings = client_settings(args)
    total = count_selected(args.input, args.keys or None)
    session = open_session(settings.zenoh)
    stop = threading.Event()
    _stop_on_signals(stop)
    try:
        from tqdm import tqdm

        with tqdm(total=total, unit="msg", desc="replayed", disable=args.quiet) as bar:
            sent = replay(session, args.input, rate=args.rate, keys=args.keys or None, robot=args.target_robot,
                          stop=stop, on_message=lambda _: bar.update(), wait_for_subscribers_s=args.wait)
    finally:
        session.close()
    print(f"replayed {sent} of {total} messages from {args.input} at {args.rate}x")
    return 0


def _stop_on_signals(stop: threading.Event) -> None:
    import signal

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())


# ------------------------------------------------------------------ gateway service
def cmd_gateway(args) -> int:
    from services.gateway.__main__ import main

    argv = (["--profile", args.profile] if args.profile else []) + list(args.overrides)
    main(argv)
    return 0


def register(commands, benches) -> None:
    from services.gateway import bench

    bench.register(benches)

    p = commands.add_parser("goal", help="set, cancel or get the robot's goal (straight over Zenoh)")
    p.add_argument("target", nargs="+", metavar="X Y | cancel | get", help="goal in world ENU metres, or cancel / get")
    p.add_argument("--tolerance", type=float, default=None, help="reach radius (m); the controller's default if unset")
    p.add_argument("--timeout", type=float, default=3.0)
    add_network_args(p)
    p.set_defaults(func=cmd_goal)

    p = commands.add_parser("estop", help="emergency stop the robot (latched), or --release it")
    p.add_argument("--release", action="store_true")
    p.add_argument("--reason", default="operator")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the robot's subscriber")
    add_network_args(p)
    p.set_defaults(func=cmd_estop)

    p = commands.add_parser("record", help="record wayfast/<robot>/** (without truth) to an MCAP file")
    p.add_argument("-o", "--output", required=True, help="MCAP file to write")
    p.add_argument("--keys", nargs="+", metavar="KEY", help="key expressions relative to wayfast/<robot>/ (default **)")
    p.add_argument("--truth", action="store_true", help="also record truth/** (evaluation only)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--chunk-kb", type=int, default=256, help="MCAP chunk size: a killed recorder loses at most one chunk")
    p.add_argument("--quiet", action="store_true")
    add_network_args(p)
    p.set_defaults(func=cmd_record)

    p = commands.add_parser("replay", help="republish an MCAP recording with its original timing")
    p.add_argument("input", help="MCAP file")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast)")
    p.add_argument("--keys", nargs="+", metavar="KEY", help="relative key expressions to replay (default: all but diagnostics/**); "
                        "e.g. 'sensors/**' clock to rerun the estimator offline")
    p.add_argument("--wait", type=float, default=2.0, help="seconds to wait for a subscriber before starting")
    p.add_argument("--to-robot", dest="target_robot", default=None,
                   help="republish under wayfast/<ROBOT>/ instead of the recorded robot's keys")
    p.add_argument("--quiet", action="store_true")
    add_network_args(p)
    p.set_defaults(func=cmd_replay)

    p = commands.add_parser("gateway", help="run the gateway service (operator web UI)")
    p.add_argument("--profile", default=None)
    p.add_argument("overrides", nargs="*", help="setting overrides, field=value (e.g. port=8081 host=0.0.0.0)")
    p.set_defaults(func=cmd_gateway)
