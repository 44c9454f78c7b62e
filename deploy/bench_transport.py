"""`wayfast bench transport`: what the codec costs on the wire, against plain Zenoh bytes.

A child process (spawned, not forked) publishes; this process receives. Latency is
publish-to-receive on one host's clock: the sender stamps just before encoding, the
receiver measures after decoding, so encode + transfer + decode + validation are all in.
The baseline puts the same raw array bytes (prefixed with the send time) with no codec.
Messages are paced so the figures are latency, not queueing; throughput is measured
separately by sending back to back. Each side also times its own work per message (the sender's
encode or byte concatenation, the receiver's decode and validation or frombuffer), which splits
the codec's cost from the transfer's.

Camera frames (an RgbdFrame of 424x240, 0.5 MB) are also sent at the camera's 15 Hz through TCP on
loopback (`frame`, the default: ZenohSettings.shared_memory off) and through Zenoh's shared memory
(`frame_shm`), with each side's CPU time per frame (process time, every thread of the process).
"""
from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from common.codec import decode, encode, encoding_for
from common.messages import CameraInfo, CmdVel, Pose3, RgbdFrame, State, TraversabilityMap
from common.session import open_session
from common.config import ZenohSettings
from common.testing import connect_zenoh, free_port, listen_zenoh

KEY = "wayfast/bench/transport"
DONE_KEY = KEY + "/done"  # carries the sender's own timings
KINDS = ("map", "raw_map", "state", "cmd_vel", "frame")
FRAME_HZ = 15.0
FRAMES = 150  # at most, per run: 10 s of camera


def make_message(kind: str, rng: np.random.Generator):
    if kind in ("map", "raw_map"):
        return TraversabilityMap(kind="image", mu=rng.random((240, 424), dtype=np.float32),
                                 camera=CameraInfo(fx=308.0, fy=308.0, cx=211.5, cy=119.5, width=424, height=240),
                                 T_base_camera=np.eye(4), pose=Pose3(x=1.0, y=2.0, yaw=0.3), model_id="bench")
    if kind == "frame":
        return RgbdFrame(rgb=rng.integers(0, 256, (240, 424, 3), dtype=np.uint8),
                         depth=rng.integers(0, 8000, (240, 424), dtype=np.uint16),
                         camera=CameraInfo(fx=308.0, fy=308.0, cx=211.5, cy=119.5, width=424, height=240),
                         T_base_camera=np.eye(4))
    if kind == "state":
        return State(pose=Pose3(x=1.0, y=2.0, yaw=0.3), v=0.8, mu=0.7, nu=0.9, covariance=np.eye(6) * 0.01)
    return CmdVel(v=0.8, omega=0.1)


def publisher(port: int, kind: str, count: int, period: float, shared_memory: bool) -> None:
    """Child process: publish `count` messages of `kind`, every `period` s (0: back to back)."""
    session = open_session(ZenohSettings(**connect_zenoh(port), shared_memory=shared_memory))
    try:
        rng = np.random.default_rng(0)
        msg = make_message(kind, rng)
        cls = type(msg)
        enc = zenoh.Encoding("application/octet-stream") if kind == "raw_map" else zenoh.Encoding(encoding_for(cls))
        pub = session.declare_publisher(KEY, encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK)
        raw = msg.mu.tobytes() if kind == "raw_map" else b""
        time.sleep(1.0)  # let the subscription propagate
        encode_us = []
        start, cpu_start = time.perf_counter(), time.process_time()
        for i in range(count):
            began = time.perf_counter()
            if kind == "raw_map":
                payload = struct.pack("<d", time.time()) + raw
            else:
                msg.header.stamp = time.time()
                payload = encode(msg)
            encode_us.append((time.perf_counter() - began) * 1e6)
            pub.put(payload)
            if period:
                target = start + (i + 1) * period
                while time.perf_counter() < target:
                    time.sleep(max(0.0, min(0.001, target - time.perf_counter())))
        session.put(DONE_KEY, json.dumps({"encode_us": encode_us, "cpu_s": time.process_time() - cpu_start}))
        time.sleep(0.5)
    finally:
        session.close()


def measure(kind: str, count: int, period: float, shared_memory: bool = False) -> dict:
    port = free_port()
    session = open_session(ZenohSettings(**listen_zenoh(port), shared_memory=shared_memory))
    latencies: list[float] = []
    decode_us: list[float] = []
    sender: dict = {}
    nbytes = [0]
    done = threading.Event()
    cls = type(make_message(kind, np.random.default_rng(0)))
    first, cpu_first = [None], [0.0]

    def on_done(sample: zenoh.Sample) -> None:
        sender.update(json.loads(sample.payload.to_bytes()))
        done.set()

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if first[0] is None:
            first[0], cpu_first[0] = time.perf_counter(), time.process_time()
        began = time.perf_counter()
        if kind == "raw_map":
            (sent,) = struct.unpack_from("<d", payload)
            arr = np.frombuffer(payload, dtype=np.float32, offset=8).reshape(240, 424)
            assert arr.shape == (240, 424)
        else:
            sent = decode(payload, cls, str(sample.encoding)).header.stamp
        decode_us.append((time.perf_counter() - began) * 1e6)
        latencies.append(time.time() - sent)
        nbytes[0] += len(payload)

    sub = session.declare_subscriber(KEY, on_sample)
    done_sub = session.declare_subscriber(DONE_KEY, on_done)
    child = subprocess.Popen([sys.executable, "-m", "deploy.bench_transport", "--child", str(port), kind,
                              str(count), str(period), str(int(shared_memory))])
    try:
        done.wait(60 + count * max(period, 0.01))
        last, cpu_last = time.perf_counter(), time.process_time()
    finally:
        child.wait(timeout=30)
        sub.undeclare()
        done_sub.undeclare()
        session.close()
    lat_us = np.array(latencies) * 1e6
    elapsed = max(last - (first[0] or last), 1e-9)
    return {"received": len(latencies), "sent": count, "p50_us": float(np.median(lat_us)) if len(lat_us) else None,
            "p99_us": float(np.percentile(lat_us, 99)) if len(lat_us) else None,
            "msgs_per_s": len(latencies) / elapsed, "mb_per_s": nbytes[0] / elapsed / 1e6,
            "encode_p50_us": float(np.median(sender["encode_us"])) if sender.get("encode_us") else None,
            "decode_p50_us": float(np.median(decode_us)) if decode_us else None,
            "sender_cpu_ms_per_msg": 1e3 * sender["cpu_s"] / count if "cpu_s" in sender else None,
            "receiver_cpu_ms_per_msg": 1e3 * (cpu_last - cpu_first[0]) / len(latencies) if latencies else None}


def run(args: argparse.Namespace) -> int:
    count = args.count
    results = {}
    plan = [("map", 0.02), ("raw_map", 0.02), ("state", 0.005), ("cmd_vel", 0.005)]
    for kind, period in plan:
        print(f"latency {kind:8s} ({count} msgs, one every {period * 1e3:.0f} ms) ...", flush=True)
        results[kind] = measure(kind, count, period)
    frames = min(count, FRAMES)
    for name, shared_memory in (("frame", False), ("frame_shm", True)):
        print(f"latency {name:9s} ({frames} camera frames at {FRAME_HZ:.0f} Hz, shared memory "
              f"{'on' if shared_memory else 'off'}) ...", flush=True)
        results[name] = measure("frame", frames, 1.0 / FRAME_HZ, shared_memory)
    for kind in ("map", "raw_map", "state"):
        print(f"throughput {kind:8s} (back to back) ...", flush=True)
        results[kind]["throughput"] = measure(kind, count, 0.0)
    ratio = results["map"]["p50_us"] / results["raw_map"]["p50_us"]
    print()
    nan = float("nan")
    print(f"{'message':10} {'p50 us':>9} {'p99 us':>9} {'thru msg/s':>11} {'thru MB/s':>10} {'lost':>5}"
          f" {'enc us':>7} {'dec us':>7} {'enc b2b':>8} {'dec b2b':>8}")
    for kind, r in results.items():
        t = r.get("throughput", {})
        print(f"{kind:10} {r['p50_us']:9.0f} {r['p99_us']:9.0f} {t.get('msgs_per_s', nan):11.0f} "
              f"{t.get('mb_per_s', nan):10.1f} {r['sent'] - r['received']:5d} {r['encode_p50_us']:7.0f}"
              f" {r['decode_p50_us']:7.0f} {t.get('encode_p50_us', nan):8.0f} {t.get('decode_p50_us', nan):8.0f}")
    codec, raw = results["map"], results["raw_map"]
    work = codec["encode_p50_us"] + codec["decode_p50_us"] - raw["encode_p50_us"] - raw["decode_p50_us"]
    for name in ("frame", "frame_shm"):
        r = results[name]
        print(f"{name:10} CPU per frame: sender {r['sender_cpu_ms_per_msg']:.2f} ms, "
              f"receiver {r['receiver_cpu_ms_per_msg']:.2f} ms")
    print(f"\nmap codec over raw bytes: ratio {ratio:.2f} (target <= 1.2); "
          f"of the {codec['p50_us'] - raw['p50_us']:.0f} us difference, {work:.0f} us is encode + decode work "
          f"(enc/dec: per message when paced; b2b: back to back, with warm caches)")
    summary = {
        "map": {"codec_p50_us": results["map"]["p50_us"], "raw_p50_us": results["raw_map"]["p50_us"], "ratio": ratio},
        "state": {"p50_us": results["state"]["p50_us"], "p99_us": results["state"]["p99_us"]},
        "cmd_vel": {"p50_us": results["cmd_vel"]["p50_us"], "p99_us": results["cmd_vel"]["p99_us"]},
        **{name: {"p50_us": results[name]["p50_us"], "p99_us": results[name]["p99_us"],
                  "cpu_ms_per_frame": results[name]["sender_cpu_ms_per_msg"] + results[name]["receiver_cpu_ms_per_msg"]}
           for name in ("frame", "frame_shm")},
        "details": results,
    }
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump(summary, f, indent=2)
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 7 and sys.argv[1] == "--child":
        publisher(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), float(sys.argv[5]), sys.argv[6] == "1")
