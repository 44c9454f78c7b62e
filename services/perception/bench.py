"""`wayfast bench perception`: per-model inference time at 424x240 and frame-to-map latency through Zenoh.

Every figure is the median of timed runs after warm-up. The baseline, measured in the same run,
is the bare ResNet-18 encoder (eager, float32, no BN folding): ratios to it stay meaningful when
the CPU is shared with other work and absolute times are not. `travnet_rgbd` is torch eager,
`travnet_rgbd_runtime` the same network as the service serves it where `runtime: auto` picks
ONNX Runtime (common/traversability/runtime.py), timed in the same round-robin, and, where the
shipped checkpoint carries one (`wayfast quantize`), `travnet_rgbd_int8` its int8 model, with
`int8_mae_delta` the masked-MAE difference to float32 its card records.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
from tqdm import tqdm

from common.traversability import checkpoint as ckpt
from common.traversability.models import DEFAULT_CHECKPOINT, GeometricModel, TravNetModel, probe_frame
from common.traversability.runtime import int8_forward, onnx_forward, resolve_runtime, torch_reference
from common.traversability.travnet import TravNet


def interleaved_ms(runs: dict[str, Callable[[], object]], iterations: int, warmup: int = 2,
                   sync: Callable[[], None] = lambda: None, label: str = "") -> dict[str, float]:
    """Median ms of each callable, run round-robin so a load spike from elsewhere hits all of them alike."""
    times: dict[str, list[float]] = {name: [] for name in runs}
    for i in tqdm(range(warmup + iterations), desc=label, leave=False, file=sys.stderr):
        for name, fn in runs.items():
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            if i >= warmup:
                times[name].append(1e3 * (time.perf_counter() - t0))
    return {name: float(np.median(t)) for name, t in times.items()}


def inference_figures(device: str, iterations: int, threads: int) -> dict[str, dict]:
    torch.manual_seed(0)
    rgb, depth, camera, T = probe_frame()
    encoder = TravNet("rgb").encoder.eval().to(device)
    x = (torch.from_numpy(rgb).to(device).permute(2, 0, 1)[None].float() / 255).contiguous()
    rgbd, rgb_only = TravNet("rgbd").eval(), TravNet("rgb").eval()
    models = {
        "travnet_rgbd_unoptimized": TravNetModel(rgbd, {}, "plain", device, optimize=False),
        "travnet_rgbd": TravNetModel(rgbd, {}, "rgbd", device),
        "travnet_rgb": TravNetModel(rgb_only, {}, "rgb", device),
    }
    if resolve_runtime("auto", device) == "onnxruntime":
        with tempfile.TemporaryDirectory() as cache:  # a session holds its model in memory once made
            forward = onnx_forward(rgbd, "bench", Path(cache), device, threads)
        models["travnet_rgbd_runtime"] = TravNetModel(rgbd, {}, "runtime", device, forward=forward)
        int8 = shipped_int8(threads) if device == "cpu" else None
        if int8 is not None:
            models["travnet_rgbd_int8"] = int8
    runs: dict[str, Callable[[], object]] = {"baseline_resnet18_eager": lambda: encoder.features(x)}
    runs.update({name: (lambda m=m: m.predict(rgb, depth, camera, T)) for name, m in models.items()})
    if device == "cpu":
        geo = GeometricModel()
        runs["geometric"] = lambda: geo.predict(rgb, depth, camera, T)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    with torch.inference_mode():
        ms = interleaved_ms(runs, iterations, sync=sync, label=device)
    base = ms["baseline_resnet18_eager"]
    return {name: {"ms_p50": round(v, 2), "hz": round(1e3 / v, 2), "ratio_to_baseline": round(v / base, 3)}
            for name, v in ms.items()}


def shipped_int8(threads: int) -> Optional[TravNetModel]:
    """The shipped checkpoint's int8 model as the service serves it, if it carries one."""
    if not DEFAULT_CHECKPOINT.is_file():
        return None
    data = ckpt.read(DEFAULT_CHECKPOINT)
    onnx = ckpt.int8_onnx(data)
    if onnx is None:
        return None
    net, card = ckpt.load_bytes(data)
    forward, why = int8_forward(onnx, threads, torch_reference(net), card["int8"]["probe_difference"])
    if forward is None:
        raise RuntimeError(f"the shipped int8 model does not serve: {why}")
    return TravNetModel(net, card, "int8", forward=forward)


def frame_to_map_ms(frames: int, threads: int) -> tuple[float, dict]:
    """Median time from publishing a frame to receiving its map, perception running as its own process."""
    from common import keys as K
    from common.config import ServiceSettings
    from common.messages import CameraInfo, ModelReply, ModelRequest, Pose3, RgbdFrame, State, TraversabilityMap
    from common.node import Node, QueryError
    from common.testing import connect_zenoh, endpoint, free_port

    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        torch.manual_seed(0)
        path = ckpt.save(TravNet("rgbd"), Path(tmp) / "bench.pt", half=True)
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        proc = subprocess.Popen([sys.executable, "-m", "services.perception", f"zenoh.listen=[{endpoint(port)}]",
                                 "zenoh.connect=[]", "model=travnet", f"checkpoint={path}", "device=cpu",
                                 f"onnx_cache_dir={Path(tmp) / 'onnx'}",
                                 f"torch_threads={threads}", "log_level=WARNING"], env=env)
        client = Node("bench", ServiceSettings(zenoh=connect_zenoh(port)))
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    active = client.query(K.PERCEPTION_MODEL, ModelRequest(action="get"), ModelReply, 2.0).active
                    break
                except QueryError:
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise RuntimeError("the perception process did not come up")
            rgb, depth, camera, T = probe_frame()
            cam = CameraInfo(fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy, width=424, height=240)
            frame = RgbdFrame(rgb=rgb, depth=np.round(depth * 1000).astype(np.uint16), camera=cam, T_base_camera=T)
            received: dict[float, float] = {}
            inference: list[float] = []
            arrived = threading.Event()

            def on_map(m: TraversabilityMap) -> None:
                received.setdefault(m.source_stamp, time.time())
                inference.append(m.inference_ms)
                arrived.set()

            client.subscribe(K.TRAVERSABILITY, TraversabilityMap, on_map)
            states, pub = client.publisher(K.STATE, State), client.publisher(K.RGBD, RgbdFrame)
            latencies = []
            for _ in tqdm(range(frames + 3), desc="frame->map", leave=False, file=sys.stderr):
                arrived.clear()
                stamp = time.time()
                states.put(State(pose=Pose3(), covariance=np.eye(6)), stamp=stamp)
                pub.put(frame, stamp=stamp)
                wait_until = time.monotonic() + 5.0
                while stamp not in received and time.monotonic() < wait_until:
                    arrived.wait(0.5)
                    arrived.clear()
                if stamp in received:
                    latencies.append(1e3 * (received[stamp] - stamp))
            latencies = latencies[3:]  # the first frames warm the process up
            if not latencies:
                raise RuntimeError("no maps came back")
            return float(np.median(latencies)), {"model": active.name, "frames": len(latencies),
                                                 "inference_ms_p50": round(float(np.median(inference[3:])), 2)}
        finally:
            client.close()
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


def measure_in_child(device: str, iterations: int, threads: int) -> dict[str, dict]:
    """Run inference_figures in a fresh process, so its OpenMP setup is the service's, not this CLI's."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    out = subprocess.run([sys.executable, "-m", "services.perception.bench", device, str(iterations), str(threads)],
                         env=env, stdout=subprocess.PIPE, check=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(args) -> int:
    report = {"threads": args.threads, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "PASSIVE"),
              "cpu": measure_in_child("cpu", args.iterations, args.threads),
              "cuda": measure_in_child("cuda", args.iterations, args.threads) if torch.cuda.is_available() else None}
    if "travnet_rgbd_int8" in report["cpu"]:
        report["int8_mae_delta"] = ckpt.load_bytes(ckpt.read(DEFAULT_CHECKPOINT))[1]["int8"]["mae_delta"]
    report["frame_to_map_ms_p50"], report["frame_to_map"] = frame_to_map_ms(args.frames, args.threads)
    print(f"perception at 424x240, {args.threads} CPU threads, OMP_WAIT_POLICY={report['omp_wait_policy']} "
          "(baseline: bare ResNet-18 encoder, eager)")
    print(f"{'device':<6} {'model':<26} {'ms p50':>8} {'Hz':>7} {'x baseline':>11}")
    for device in ("cpu", "cuda"):
        for name, f in (report[device] or {}).items():
            print(f"{device:<6} {name:<26} {f['ms_p50']:>8.1f} {f['hz']:>7.1f} {f['ratio_to_baseline']:>11.2f}")
    if "int8_mae_delta" in report:
        print(f"int8: masked MAE {report['int8_mae_delta']:+.4f} against float32 on its validation frames (model card)")
    print(f"frame-to-map through Zenoh ({report['frame_to_map']['model']}, own process): "
          f"{report['frame_to_map_ms_p50']:.1f} ms p50, of which inference "
          f"{report['frame_to_map']['inference_ms_p50']:.1f} ms")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":  # worker: python -m services.perception.bench DEVICE ITERATIONS THREADS -> JSON line
    torch.set_num_threads(int(sys.argv[3]))
    print(json.dumps(inference_figures(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))))
