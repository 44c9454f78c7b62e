"""`wayfast bench link`: the field link between robot and laptop, measured in network namespaces.

A FieldRig runs the robot profile (sim, estimator, perception, controller) and the laptop profile
(its router and the gateway) on two hosts joined only by the robot's link, with the generated
TLS, credentials and access control. The robot drives to a goal set with the operator CLI while
a probe on the laptop counts what arrives. Figures:
- goal_rtt_ms_p50: goal `get` round trips as the laptop's CLI makes them (through both routers);
- state_hz_at_laptop, image_hz_at_laptop, map_hz_at_laptop: state, operator view (camera) and operator
  map (the ground and route of the page's top-down view) samples per second at the laptop, and the
  bytes of each view and map;
- link_bytes_per_s: bytes per second both ways on the robot's link (interface counters);
- capped: the same with the link limited by tc tbf (`--cap`, 2 Mbit/s by default): the operator
  view, sent droppable and at low priority, gives way while state keeps flowing;
- learner_frames: still capped, a learner on the laptop subscribes to the small frames perception then
  sends (`sensors/rgbd/compressed`, low priority, droppable): their rate and size, and state's rate;
- push: on the capped link, the laptop pushes a model as the online learner does (`wayfast model push
  --on`): the shipped TravNet with every decoder weight moved, as a learner's round moves them, sent as a
  patch on what the robot serves; then (`--whole-push`) the same model as a whole file. Each: bytes sent,
  seconds until perception serves it (or the error), and meanwhile state's rate at the laptop and goal
  round trips.
Needs root (namespaces, tc).
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path

from deploy.field_rig import FieldRig, Probe

STATE, IMAGE, STATUS, MAP, FRAMES = "state", "operator/image", "goal/status", "operator/map", "sensors/rgbd/compressed"


def window(rig: FieldRig, probe: Probe, seconds: float) -> dict:
    """Rates seen by the laptop probe and bytes on the robot's link over `seconds`."""
    rx0, tx0 = rig.net.bytes("robot")
    first = probe.latest()
    time.sleep(seconds)
    rx1, tx1 = rig.net.bytes("robot")
    last = probe.latest()
    dt = last["t"] - first["t"]
    if dt <= 0:
        raise RuntimeError(f"the laptop probe sent nothing for {seconds:.0f} s (exit code {probe.proc.poll()})\n"
                           f"{rig.log_tails()}")
    rate = lambda key: (last["counts"][key] - first["counts"][key]) / dt
    size = lambda key: (last["bytes"][key] - first["bytes"][key]) / max(1, last["counts"][key] - first["counts"][key])
    out = {"state_hz_at_laptop": rate(STATE), "image_hz_at_laptop": rate(IMAGE), "goal_status_hz": rate(STATUS),
           "map_hz_at_laptop": rate(MAP), "link_bytes_per_s": (rx1 - rx0 + tx1 - tx0) / seconds,
           "image_bytes": size(IMAGE), "map_bytes": size(MAP)}
    if FRAMES in last["counts"]:
        out |= {"learner_frames_hz": rate(FRAMES), "learner_frame_bytes": size(FRAMES)}
    return out


def decoder_round(base: bytes) -> bytes:
    """`base` with every decoder and head weight moved by about a learner round's step."""
    import torch

    from common.traversability import checkpoint as ckpt

    net, card = ckpt.load_bytes(base)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in [*net.decoder.parameters(), *net.head.parameters()]:
            p.add_(1e-3 * p.abs().mean() * torch.randn(p.shape, generator=g))
    return ckpt.to_bytes(net, {"online": True, "bench": "link"}, half=card["dtype"] == "float16")


def model_pushes(rig: FieldRig, probe: Probe, out: Path, whole: bool, round_trips: int) -> dict:
    """{"patch": {...}, "whole": {...}}: a model pushed from the laptop as a patch on the shipped model
    the robot serves, then whole: bytes sent, seconds to serve it, and meanwhile state's rate at the
    laptop and goal round trips from it (the push goes at background priority, behind goals)."""
    import threading

    from common.traversability.models import DEFAULT_CHECKPOINT

    model = out / "rig" / "pushed.pt"
    model.write_bytes(decoder_round(DEFAULT_CHECKPOINT.read_bytes()))
    figures = {}
    rig.cli("laptop", "model", "use", "default", "--timeout", "120", timeout=150)  # the base the patch is made on
    for kind, extra in (("patch", ["--on", str(DEFAULT_CHECKPOINT)]), ("whole", []))[:2 if whole else 1]:
        print(f"pushing a model across the capped link ({kind}) ...", flush=True)
        first, started, done = probe.latest(), time.monotonic(), []
        reply_path = out / "rig" / f"push-{kind}.json"
        reply_path.unlink(missing_ok=True)
        push = threading.Thread(target=lambda: done.append(rig.cli(
            "laptop", "model", "push", str(model), "--name", f"pushed-{kind}", *extra, "--timeout", "600",
            "--json", str(reply_path), timeout=660)))
        push.start()
        time.sleep(1.0)  # the push is on the link
        rtts = rig.probe("laptop", "--goal-rtt", str(round_trips), "--seconds", "0").stop(timeout=240.0, let_finish=True)
        push.join()
        seconds, last = time.monotonic() - started, probe.latest()
        rtt_ms = next((r["goal_rtt_ms"] for r in rtts if "goal_rtt_ms" in r), [])
        reply = json.loads(reply_path.read_text()) if reply_path.is_file() else {}
        figures[kind] = {"bytes": reply.get("sent_bytes", float("nan")), "seconds": seconds,
                         "error": None if done[0].returncode == 0 else reply.get("error") or (done[0].stderr.strip().splitlines() or [""])[-1],
                         "reply_lost": bool(reply.get("reply_lost")),  # served, as a `get` then showed
                         "state_hz_at_laptop": (last["counts"][STATE] - first["counts"][STATE]) / max(last["t"] - first["t"], 1e-9),
                         "goal_rtt_ms_p50": statistics.median(rtt_ms) if rtt_ms else None,
                         "goal_rtt_ms_max": max(rtt_ms) if rtt_ms else None}
        rig.cli("laptop", "model", "use", "default", "--timeout", "120", timeout=150)
    return figures


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    shutil.rmtree(out / "rig", ignore_errors=True)
    robot = [f"sim.realtime_factor={args.rtf}", "sim.scenario=uniform:grass"]
    robot += [f"perception.model={args.model}"] if args.model else []
    robot += [f"perception.operator_view_hz={args.view_hz}"] if args.view_hz else []
    robot += [f"perception.operator_view_width={args.view_width}"] if args.view_width else []
    robot += [f"perception.operator_jpeg_quality={args.view_quality}"] if args.view_quality else []
    with FieldRig(out / "rig", robot_overrides=robot) as rig:
        print(f"robot {rig.net.address('robot')} and laptop {rig.net.address('laptop')} in namespaces; starting stacks ...",
              flush=True)
        rig.start_robot()
        rig.start_laptop()
        laptop = rig.probe("laptop")
        rig.wait_for(laptop, lambda r: r["counts"][STATE] and r["goal"], 240.0, "the laptop sees state and goal status")
        goal = rig.cli("laptop", "goal", "15", "0")
        if goal.returncode != 0:
            raise SystemExit(f"the goal was not accepted: {goal.stdout}{goal.stderr}")
        rig.wait_for(laptop, lambda r: r["state"] and r["state"]["v"] > 0.3, 60.0, "the robot drives")
        print("measuring goal round trips from the laptop ...", flush=True)
        rtt_probe = rig.probe("laptop", "--goal-rtt", str(args.round_trips), "--seconds", "0")
        rtts = rtt_probe.stop(timeout=60.0, let_finish=True)
        rtt_ms = next((r["goal_rtt_ms"] for r in rtts if "goal_rtt_ms" in r), [])
        print(f"measuring {args.seconds:.0f} s on the open link ...", flush=True)
        open_link = window(rig, laptop, args.seconds)
        print(f"capping the robot's link at {args.cap} (tc tbf) ...", flush=True)
        rig.net.cap("robot", args.cap)
        time.sleep(3.0)  # queues settle at the new rate
        capped = window(rig, laptop, args.seconds)
        print("a learner on the laptop takes the robot's small frames, still capped ...", flush=True)
        learner = rig.probe("laptop", "--learner-frames")
        rig.wait_for(learner, lambda r: r["counts"][FRAMES], 60.0, "the laptop gets the learner's frames")
        learning = window(rig, learner, args.seconds)
        learner.stop()
        pushes = model_pushes(rig, laptop, out, args.whole_push, args.round_trips)
        rig.net.cap("robot", None)
        laptop.stop()
    report = {
        "goal_rtt_ms_p50": statistics.median(rtt_ms) if rtt_ms else None,
        "goal_round_trips": len(rtt_ms),
        "state_hz_at_laptop": open_link["state_hz_at_laptop"],
        "image_hz_at_laptop": open_link["image_hz_at_laptop"],
        "map_hz_at_laptop": open_link["map_hz_at_laptop"],
        "link_bytes_per_s": open_link["link_bytes_per_s"],
        "capped": {"rate": args.cap, **capped},
        "learner_frames": learning,
        "push": pushes,
        "open": open_link,
    }
    print_table(report)
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    return 0


def print_table(r: dict) -> None:
    o, c = r["open"], r["capped"]
    print(f"\n{'':24} {'open link':>12} {'capped ' + c['rate']:>14}")
    for name, key, fmt in (("state at laptop (Hz)", "state_hz_at_laptop", ".1f"),
                           ("operator view (Hz)", "image_hz_at_laptop", ".2f"),
                           ("operator map (Hz)", "map_hz_at_laptop", ".2f"),
                           ("goal status (Hz)", "goal_status_hz", ".1f"),
                           ("link (kB/s, both ways)", "link_bytes_per_s", ".1f"),
                           ("view image (kB)", "image_bytes", ".1f"),
                           ("map (kB)", "map_bytes", ".1f")):
        scale = 1e-3 if "kB" in name else 1.0
        print(f"{name:24} {o[key] * scale:12{fmt}} {c[key] * scale:14{fmt}}")
    rtt = r["goal_rtt_ms_p50"]
    print(f"goal round trip from the laptop CLI: p50 {'-' if rtt is None else format(rtt, '.1f')} ms "
          f"over {r['goal_round_trips']}")
    print(f"link budget: {o['link_bytes_per_s'] / 1e6:.3f} MB/s on the open link (target < 2 MB/s)")
    f = r["learner_frames"]
    print(f"a learner's frames capped at {c['rate']}: {f['learner_frames_hz']:.2f} Hz of {f['learner_frame_bytes'] / 1e3:.1f} kB, "
          f"state {f['state_hz_at_laptop']:.1f} Hz, link {f['link_bytes_per_s'] / 1e3:.1f} kB/s")
    for kind, p in r["push"].items():
        if p["error"]:
            print(f"model push capped at {c['rate']}, {kind}: {p['bytes'] / 1e6:.2f} MB failed after "
                  f"{p['seconds']:.0f} s: {p['error']}")
            continue
        rtt = "-" if p["goal_rtt_ms_p50"] is None else f"{p['goal_rtt_ms_p50']:.1f} (max {p['goal_rtt_ms_max']:.0f})"
        lost = " (its reply lost: a `get` showed it served)" if p["reply_lost"] else ""
        print(f"model push capped at {c['rate']}, {kind}: {p['bytes'] / 1e6:.2f} MB in {p['seconds']:.1f} s{lost}; meanwhile "
              f"state {p['state_hz_at_laptop']:.1f} Hz at the laptop, goal round trip p50 {rtt} ms")


def register(benches) -> None:
    p = benches.add_parser("link", help="robot-laptop field link in network namespaces: goal RTT, rates, bytes/s, capped")
    p.add_argument("--cap", default="2mbit", help="tc tbf rate of the capped run")
    p.add_argument("--seconds", type=float, default=15.0, help="wall seconds per measured window")
    p.add_argument("--round-trips", type=int, default=20)
    p.add_argument("--rtf", type=float, default=0.5, help="sim real-time factor (both stacks share this machine)")
    p.add_argument("--model", help="perception model (default: the profile's)")
    p.add_argument("--view-hz", type=float, help="perception.operator_view_hz (default: the profile's)")
    p.add_argument("--view-width", type=int, help="perception.operator_view_width (default: the profile's)")
    p.add_argument("--view-quality", type=int, help="perception.operator_jpeg_quality (default: the profile's)")
    p.add_argument("--whole-push", action="store_true",
                   help="after the patch, push the same model as a whole file (31 MB; up to 10 minutes)")
    p.add_argument("--out", default="out/bench-link")
    p.add_argument("--json", dest="json_path")
    p.set_defaults(func=run)
