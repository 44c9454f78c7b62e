"""`wayfast bench gateway`: does the web side keep up with the camera? Camera frames and state published
over loopback Zenoh reach (a) a plain Zenoh subscriber, the baseline, and (b) a browser-like websocket
client of the gateway, in the same run; the table gives rates, latencies and their ratio."""
from __future__ import annotations

import asyncio
import json
import statistics
import threading
import time

import numpy as np


def _frame(rng, w=424, h=240):
    from common.messages import CameraInfo, RgbdFrame

    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 255 // (w + h)], axis=-1)
    rgb = np.clip(base + rng.integers(-20, 20, base.shape), 0, 255).astype(np.uint8)
    return RgbdFrame(rgb=rgb, depth=np.full((h, w), 3000, np.uint16),
                     camera=CameraInfo(fx=300, fy=300, cx=w / 2 - 0.5, cy=h / 2 - 0.5, width=w, height=h),
                     T_base_camera=np.eye(4))


def run(args) -> int:
    from common import keys as K
    from common.codec import decode
    from common.config import ServiceSettings
    from common.messages import Pose3, RgbdFrame, State
    from common.node import Node
    from common.session import open_session
    from common.testing import connect_zenoh, free_port, listen_zenoh
    from services.gateway.node import Gateway, camera_jpeg
    from services.gateway.settings import GatewaySettings

    import aiohttp

    rng = np.random.default_rng(0)
    frames = [_frame(rng) for _ in range(8)]
    port = free_port()
    source = Node("bench-source", ServiceSettings(zenoh=listen_zenoh(port)))
    baseline_session = open_session(ServiceSettings(zenoh=connect_zenoh(port)).zenoh)
    token = "bench"
    gw_settings = GatewaySettings(zenoh=connect_zenoh(port), port=0, token=token, token_file="/dev/null",
                                  push_rate_hz=args.push_rate)
    gw_node = Node("gateway", gw_settings)
    gateway = Gateway(gw_node, gw_settings)
    baseline: list[float] = []
    stop = threading.Event()
    try:
        def on_baseline(sample):
            msg = decode(sample.payload.to_bytes(), RgbdFrame, str(sample.encoding))
            baseline.append(time.time() - msg.header.stamp)

        sub = baseline_session.declare_subscriber(source.keys.rgbd, on_baseline)
        rgbd_pub = source.publisher(K.RGBD, RgbdFrame)
        state_pub = source.publisher(K.STATE, State)
        deadline = time.monotonic() + 5
        while not (rgbd_pub._pub.matching_status.matching and time.monotonic() > deadline - 4.5):
            time.sleep(0.05)

        def publish():
            period, i = 1.0 / args.camera_rate, 0
            next_t = time.monotonic()
            while not stop.is_set():
                rgbd_pub.put(frames[i % len(frames)], stamp=time.time())
                for _ in range(max(1, round(50 / args.camera_rate))):
                    state_pub.put(State(pose=Pose3(x=0.01 * i), covariance=np.eye(6)), stamp=time.time())
                i += 1
                next_t += period
                stop.wait(max(0.0, next_t - time.monotonic()))

        async def browse() -> tuple[list[float], int, float]:
            latencies, states = [], 0
            async with aiohttp.ClientSession(headers={"Authorization": f"Bearer {token}"}) as http:
                async with http.ws_connect(f"http://127.0.0.1:{gateway.port}/ws", max_msg_size=0) as ws:
                    started = time.monotonic()
                    while time.monotonic() - started < args.seconds:
                        try:
                            msg = await ws.receive(timeout=1.0)
                        except asyncio.TimeoutError:
                            continue
                        if msg.type == aiohttp.WSMsgType.BINARY:
                            n = int.from_bytes(msg.data[:4], "big")
                            header = json.loads(msg.data[4:4 + n])
                            if header["type"] == "camera":
                                latencies.append(time.time() - header["stamp"])
                        elif msg.type == aiohttp.WSMsgType.TEXT and '"type": "state"' in msg.data[:20]:
                            states += 1
                    return latencies, states, time.monotonic() - started

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        baseline.clear()
        ws_latency, ws_states, elapsed = asyncio.run(browse())
        baseline_count = len(baseline)
        stop.set()
        publisher.join()
        sub.undeclare()
        encode_ms = []
        for f in frames * 3:
            t = time.perf_counter()
            camera_jpeg(f.rgb, gw_settings.camera_max_width, gw_settings.jpeg_quality)
            encode_ms.append(1e3 * (time.perf_counter() - t))
    finally:
        stop.set()
        gateway.close()
        gw_node.close()
        baseline_session.close()
        source.close()

    med = lambda xs: 1e3 * statistics.median(xs) if xs else float("nan")  # noqa: E731
    p95 = lambda xs: 1e3 * sorted(xs)[int(0.95 * (len(xs) - 1))] if xs else float("nan")  # noqa: E731
    rows = [
        ("camera frames/s", baseline_count / elapsed, len(ws_latency) / elapsed),
        ("camera latency median (ms)", med(baseline[: baseline_count]), med(ws_latency)),
        ("camera latency p95 (ms)", p95(baseline[: baseline_count]), p95(ws_latency)),
    ]
    print(f"gateway bench: {args.camera_rate:.0f} Hz camera 424x240 + 50 Hz state for {elapsed:.1f} s, "
          f"push rate {args.push_rate:.0f} Hz")
    print(f"{'metric':<30}{'zenoh subscriber':>18}{'gateway websocket':>19}{'ratio':>8}")
    for name, base, ws in rows:
        print(f"{name:<30}{base:>18.1f}{ws:>19.1f}{ws / base if base else float('nan'):>8.2f}")
    print(f"{'state updates/s to browser':<30}{'':>18}{ws_states / elapsed:>19.1f}")
    print(f"{'JPEG encode median (ms)':<30}{'':>18}{statistics.median(encode_ms):>19.1f}")
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump({"camera_rate_hz": args.camera_rate, "push_rate_hz": args.push_rate, "seconds": elapsed,
                       "rows": [{"metric": n, "baseline": b, "gateway": w, "ratio": w / b if b else None} for n, b, w in rows],
                       "state_updates_per_s": ws_states / elapsed, "jpeg_encode_ms": statistics.median(encode_ms)}, f, indent=2)
    return 0


def register(benches) -> None:
    p = benches.add_parser("gateway", help="camera and state through the gateway's websocket vs a plain Zenoh subscriber")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--camera-rate", type=float, default=15.0)
    p.add_argument("--push-rate", type=float, default=15.0)
    p.add_argument("--json", dest="json_path")
    p.set_defaults(func=run)
