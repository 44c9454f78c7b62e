"""`wayfast model list|use NAME|push FILE` (over Zenoh, from any machine) and `wayfast bench perception`."""
from __future__ import annotations

import argparse
import getpass
import json
import socket
import sys
import time
from pathlib import Path

from common.cli_options import add_network_args, open_client


def register(commands, benches) -> None:
    model = commands.add_parser("model", help="list, select or upload the perception model of a running robot")
    actions = model.add_subparsers(dest="model_action", required=True, metavar="ACTION")
    for name, help_text in (("list", "models the perception service offers, the active one marked"),
                            ("get", "the active model and its card")):
        p = actions.add_parser(name, help=help_text)
        _common(p)
    use = actions.add_parser("use", help="switch to a model by name (built-in or known checkpoint)")
    use.add_argument("name")
    _common(use)
    push = actions.add_parser("push", help="upload a TravNet checkpoint file and switch to it")
    push.add_argument("file", type=Path)
    push.add_argument("--name", help="name to register it under (default: the file's stem)")
    push.add_argument("--on", type=Path, metavar="BASE",
                      help="the checkpoint the robot serves now: send only what FILE changed from it (compressed)")
    _common(push)

    snapshot = actions.add_parser("snapshot", help="write the next traversability map (with its camera image) as a PNG")
    snapshot.add_argument("--out", type=Path, default=Path("traversability.png"))
    _common(snapshot)
    snapshot.set_defaults(func=cmd_snapshot)

    bench = benches.add_parser("perception", help="model inference at 424x240 (CPU, CUDA) and frame-to-map latency")
    bench.add_argument("--iterations", type=int, default=20, help="timed runs per model")
    bench.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    bench.add_argument("--frames", type=int, default=30, help="frames sent for the frame-to-map latency")
    bench.add_argument("--json", dest="json_path", help="write the figures as JSON")
    bench.set_defaults(func=lambda a: __import__("services.perception.bench", fromlist=["run"]).run(a))


def _common(parser: argparse.ArgumentParser) -> None:
    add_network_args(parser)
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the reply")
    parser.add_argument("--json", dest="json_path",
                        help="also write the reply as JSON (a push adds what it sent: sent, sent_bytes, checkpoint_bytes)")
    parser.set_defaults(func=cmd_model)


def _card_line(card: dict) -> str:
    keys = ("variant", "outputs", "dtype", "created", "validation", "description")
    return ", ".join(f"{k}={card[k]}" for k in keys if k in card)


def cmd_model(args: argparse.Namespace) -> int:
    from common import keys as K
    from common.messages import ModelReply, ModelRequest
    import zenoh

    from common.node import QueryError, query

    client = f"{getpass.getuser()}@{socket.gethostname()}"
    sent: dict = {}  # what a push sent, for --json
    if args.model_action == "push":
        from common.traversability.checkpoint import CheckpointError, load_bytes, make_patch

        try:
            data = args.file.read_bytes()
            pushed_card = load_bytes(data)[1]  # refuse a bad file here, before sending megabytes to the robot
            patch = make_patch(args.on.read_bytes(), data)[0] if args.on else None
        except (OSError, CheckpointError) as exc:
            print(f"{args.file}: {exc}", file=sys.stderr)
            return 1
        request = ModelRequest(action="swap", name=args.name or args.file.stem, client=client,
                               **({"patch": patch} if patch is not None else {"checkpoint": data}))
        sent = {"sent": "patch" if patch is not None else "checkpoint",
                "sent_bytes": len(patch if patch is not None else data), "checkpoint_bytes": len(data)}
        print(f"sending {sent['sent_bytes'] / 1e6:.2f} MB"
              f"{f' (what changed from {args.on.name})' if patch is not None else ''}", file=sys.stderr)
    elif args.model_action == "use":
        request = ModelRequest(action="swap", name=args.name, client=client)
    else:
        request = ModelRequest(action=args.model_action, client=client)

    session, keys, _ = open_client(args)
    try:
        # a file of megabytes goes behind goals and the e-stop on the field link
        priority = zenoh.Priority.BACKGROUND if args.model_action == "push" else None
        started = time.monotonic()
        reply = query(session, keys(K.PERCEPTION_MODEL), request, ModelReply, timeout=args.timeout, priority=priority)
    except QueryError as exc:
        left = args.timeout - (time.monotonic() - started)
        reply = served_anyway(session, keys, request.name, pushed_card, left) if args.model_action == "push" else None
        if reply is None:
            print(exc, file=sys.stderr)
            if args.json_path:
                Path(args.json_path).write_text(json.dumps({"ok": False, "error": str(exc), **sent}, indent=2))
            return 2
        print(f"{exc}, but perception serves {request.name} with this file's card: the reply was lost on the way",
              file=sys.stderr)
        sent["reply_lost"] = True
    finally:
        session.close()
    if args.json_path:
        Path(args.json_path).write_text(json.dumps({**reply.model_dump(mode="json"), **sent}, indent=2, default=str))
    active = reply.active.name if reply.active else "?"
    if not reply.ok:
        print(f"refused: {reply.error} (still running {active})", file=sys.stderr)
        return 1
    if args.model_action == "list":
        for m in reply.models:
            print(f"{'*' if m.name == active else ' '} {m.name:<24} {m.kind}")
    else:
        print(f"active: {active} ({reply.active.kind}) {_card_line(reply.active.card)}")
    return 0


def served_anyway(session, keys, name: str, card: dict, timeout: float):
    """Perception's `get` reply once it serves `name` with `card`, asked every 2 s for `timeout` seconds, else
    None: for a push whose query ended without a reply. On a slow link full both ways the reply goes back at
    the push's background priority, behind everything else, and is sometimes lost while the end of the
    query gets through, before or after perception has swapped (tests/netns/test_bench_link.py)."""
    from common import keys as K
    from common.messages import ModelReply, ModelRequest
    from common.node import QueryError, query

    end = time.monotonic() + timeout
    while True:
        try:
            reply = query(session, keys(K.PERCEPTION_MODEL), ModelRequest(action="get", client="push-check"),
                          ModelReply, timeout=max(1.0, min(10.0, end - time.monotonic())))
            active = reply.active
            if reply.ok and active and active.name == name and _canonical(active.card) == _canonical(card):
                return reply
        except QueryError:
            pass
        if time.monotonic() + 2.0 > end:
            return None
        time.sleep(2.0)


def _canonical(card: dict) -> str:
    return json.dumps(json.loads(json.dumps(card, default=str)), sort_keys=True)


def cmd_snapshot(args: argparse.Namespace) -> int:
    """Wait for one map, pair it with the camera frame it came from when that frame is seen too."""
    import threading

    from common import keys as K
    from common.codec import DecodeError, decode
    from common.messages import RgbdFrame, TraversabilityMap
    from services.perception.plots import save_map_png

    session, keys, _ = open_client(args)
    frames: dict[float, object] = {}
    got: list[TraversabilityMap] = []
    done = threading.Event()

    def on_frame(sample) -> None:
        try:
            f = decode(sample.payload.to_bytes(), RgbdFrame, str(sample.encoding))
        except DecodeError:
            return
        frames[f.stamp] = f.rgb
        for old in sorted(frames)[:-20]:
            frames.pop(old, None)

    def on_map(sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), TraversabilityMap, str(sample.encoding))
        except DecodeError:
            return
        if m.source_stamp in frames or not frames or time.monotonic() > give_up_pairing:
            got.append(m)
            done.set()

    give_up_pairing = time.monotonic() + min(3.0, args.timeout / 2)
    subs = [session.declare_subscriber(keys(K.RGBD), on_frame), session.declare_subscriber(keys(K.TRAVERSABILITY), on_map)]
    try:
        if not done.wait(args.timeout):
            print(f"no traversability map on {keys(K.TRAVERSABILITY)} within {args.timeout:.0f} s", file=sys.stderr)
            return 2
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
    m = got[0]
    rgb = frames.get(m.source_stamp)
    save_map_png(args.out, m.mu, rgb, f"{m.model_id} at t={m.source_stamp:.2f} ({m.inference_ms:.0f} ms)")
    print(f"wrote {args.out} ({m.model_id}, mu mean {float(m.mu.mean()):.2f})")
    return 0
