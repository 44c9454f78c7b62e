"""TravNet served through ONNX Runtime: exported from the checkpoint at load, cached by the checkpoint's hash.

Why: on a CPU ONNX Runtime's fused kernels do TravNet's forward pass with less work than torch
eager, with the same outputs to 1e-6 (see `wayfast bench perception`), and on a Jetson the same
export builds a TensorRT engine. Torch stays for training and is what `runtime: torch` serves.
OpenVINO, measured on the same export, was no faster than ONNX Runtime here, so only ORT serves.

Which runtime serves (setting `perception.runtime`):
- `torch`: torch eager (BN folded, channels-last), on `perception.device`.
- `onnxruntime`: ONNX Runtime, with the execution providers `execution_providers` picks: on CPU
  only the CPU provider; on CUDA TensorRT first when ORT lists it (onnxruntime-gpu built with
  TensorRT, as on a Jetson), then CUDA, then CPU for whatever the others do not take. TensorRT
  engines are cached in `<onnx_cache_dir>/tensorrt`, so only the first load after a new
  checkpoint spends the minutes TensorRT needs to build one.
- `auto`: ONNX Runtime on CPU; on CUDA, ONNX Runtime when it lists the TensorRT provider,
  otherwise torch (the CUDA path torch already had; ORT's CUDA provider has not been measured against it).
The TensorRT and CUDA paths are not exercised by the test suite (it runs on CPU machines).

int8 (setting `perception.int8`, on by default): where the checkpoint carries an int8 model
(`wayfast quantize`, statically quantized with calibration frames and validated against float32
on held-out frames, its figures in the card) and ONNX Runtime serves on the CPU, the int8 model
serves; it is checked on the probe frame against the difference from float32 it had when made.

The export cache (`perception.onnx_cache_dir`) holds one file per checkpoint, named by the
sha256 of the checkpoint's bytes, the input size and the opset, so a model swap still takes one
checkpoint file and a checkpoint seen before loads without exporting again. Files are written
to a temporary name and renamed into place, so two processes never read half a file. Every
session is checked against torch on the probe frame before it serves; a cache entry that does
not open or does not agree is exported again, never trusted. The cache is bounded
(`perception.onnx_cache_max_mb`): each export about 60 MB, a learner pushing all day would fill a
Jetson's disk, so after an export the least recently used exports go until the rest fit, never the
one about to serve (a use touches its file). TensorRT's engines are left to TensorRT.
"""
from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import warnings
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import onnxruntime as ort
import torch

from common.traversability import checkpoint as ckpt
from common.traversability.models import TravNetModel, probe_frame, to_network_size
from common.traversability.travnet import INPUT_HEIGHT, INPUT_WIDTH, TravNet, inference_copy

log = logging.getLogger("wayfast.perception")

Runtime = Literal["auto", "torch", "onnxruntime"]
OPSET = 17
TENSORRT, CUDA, CPU = "TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"
# Largest difference from torch allowed on the probe frame. CPU kernels agree to ~1e-6; GPU
# providers may use TF32 convolutions, which differ from float32 torch by ~1e-3.
AGREEMENT_ATOL = {CPU: 1e-4, CUDA: 1e-2, TENSORRT: 1e-2}
# The int8 model's mean difference from float32 torch on the probe frame may exceed what its card
# recorded when it was made (`probe_difference`) by this much: other CPUs' int8 kernels round
# differently, while a model of other weights differs by far more. The probe is no natural image,
# so the recorded difference itself can be large; accuracy was validated on real frames.
INT8_PROBE_SLACK = 0.01


class OnnxForward:
    """One TravNet forward pass in an ONNX Runtime session: (rgb [1,3,H,W], depth [1,1,H,W]) -> [C, H, W]."""

    def __init__(self, session: ort.InferenceSession, runtime: str = "onnxruntime"):
        self.session, self.runtime = session, runtime
        self.input_names = [i.name for i in session.get_inputs()]

    def __call__(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        feeds = {"rgb": rgb, "depth": depth}
        return self.session.run(None, {name: feeds[name] for name in self.input_names})[0][0]


def resolve_runtime(setting: Runtime, device: str, available: Optional[list[str]] = None) -> str:
    """`torch` or `onnxruntime` for a `perception.runtime` setting on a resolved device."""
    if setting != "auto":
        return setting
    if device == "cpu":
        return "onnxruntime"
    return "onnxruntime" if TENSORRT in (available or ort.get_available_providers()) else "torch"


def execution_providers(device: str, cache_dir: Path, available: Optional[list[str]] = None) -> list:
    """ORT providers in order of preference, with their options."""
    if device == "cpu":
        return [CPU]
    available = available or ort.get_available_providers()
    out: list = []
    if TENSORRT in available:
        out.append((TENSORRT, {"trt_engine_cache_enable": True, "trt_engine_cache_path": str(cache_dir / "tensorrt"),
                               "trt_timing_cache_enable": True}))
    if CUDA in available:
        out.append(CUDA)
    return [*out, CPU]


def session_options(threads: int) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # ORT's idle threads spin by default; on a CPU shared with the estimator and MPPI that steals
    # their cores, as OpenMP's did before OMP_WAIT_POLICY=PASSIVE (perception sets it before torch loads).
    # One knob for both: they spin only where OpenMP's threads are told to.
    spin = os.environ.get("OMP_WAIT_POLICY", "PASSIVE").upper() == "ACTIVE"
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    return options


def cache_file(cache_dir: Path, checkpoint_sha256: str) -> Path:
    return cache_dir / f"travnet-{checkpoint_sha256}-{INPUT_WIDTH}x{INPUT_HEIGHT}-opset{OPSET}.onnx"


def export_onnx(net: TravNet, path: Path) -> Path:
    """Export the inference form of `net` (BN folded) to `path`, atomically."""
    fused = inference_copy(net, "cpu", fuse=True, channels_last=False)
    rgb = torch.zeros(1, 3, INPUT_HEIGHT, INPUT_WIDTH)
    args = (rgb, torch.ones(1, 1, INPUT_HEIGHT, INPUT_WIDTH)) if net.variant == "rgbd" else (rgb,)
    names = ["rgb", "depth"][: len(args)]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings():
            # The TorchScript exporter is deprecated, but it needs no onnxscript and its output
            # is the same for the same weights; TravNet has no control flow it would miss.
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(fused, args, tmp, input_names=names, output_names=["out"], opset_version=OPSET,
                              dynamo=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def torch_reference(net: TravNet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, depth) network inputs of the probe frame and torch's output on them."""
    rgb, depth_m, camera, _ = probe_frame()
    rgb, depth_m, _ = to_network_size(rgb, depth_m, camera)
    x, d = TravNetModel.inputs(rgb, depth_m)
    with torch.inference_mode():
        out = net(torch.from_numpy(x), torch.from_numpy(d) if net.variant == "rgbd" else None)
    return x, d, out[0].numpy()


def agreeing_session(path: Path, providers: list, threads: int, reference) -> tuple[Optional[OnnxForward], str]:
    """(a session on `path` that agrees with torch on the probe frame, "") or (None, why not)."""
    try:
        forward = OnnxForward(ort.InferenceSession(str(path), session_options(threads), providers=providers))
        x, d, expected = reference
        difference = float(np.abs(forward(x, d) - expected).max())
    except Exception as exc:  # ORT raises its own exception types for a truncated or garbled model file
        return None, f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
    tolerance = AGREEMENT_ATOL[forward.session.get_providers()[0]]
    if difference > tolerance:
        return None, f"differs from torch by {difference:.2g} (more than {tolerance:g}) on the probe frame"
    return forward, ""


def prune_cache(cache_dir: Path, max_bytes: int, keep: Path) -> list[Path]:
    """Remove the least recently used exports until those left fit in `max_bytes`; never `keep`."""
    entries = []
    for path in cache_dir.glob("travnet-*.onnx"):
        try:
            st = path.stat()
        except FileNotFoundError:  # another process pruned it meanwhile
            continue
        entries.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in entries)
    removed = []
    for _, size, path in sorted(entries):
        if total <= max_bytes:
            break
        if path == keep:
            continue
        try:
            path.unlink(missing_ok=True)
        except OSError as exc:  # another user's file: the bound is kept as far as this process may
            log.warning("ONNX cache: cannot remove %s: %s", path, exc)
            continue
        total -= size
        removed.append(path)
    if removed:
        log.info("ONNX cache %s: removed %d least recently used exports to stay within %.0f MB", cache_dir,
                 len(removed), max_bytes / 2**20)
    return removed


def onnx_forward(net: TravNet, key: str, cache_dir: Path, device: str = "cpu", threads: int = 2,
                 cache_max_bytes: Optional[int] = None) -> OnnxForward:
    """The ONNX Runtime forward pass of `net` (eval mode), cached under `key` (its checkpoint's sha256) or exported now."""
    path = cache_file(cache_dir, key)
    providers = execution_providers(device, cache_dir)
    reference = torch_reference(net)
    if path.is_file():
        forward, _ = agreeing_session(path, providers, threads, reference)
        if forward is not None:
            try:
                os.utime(path)  # used now: the last to be pruned
            except OSError:  # a cache it may read but not write (another user's, read-only) still serves
                pass
            return forward
    forward, why = agreeing_session(export_onnx(net, path), providers, threads, reference)
    if forward is None:
        raise RuntimeError(f"the ONNX export of this checkpoint cannot serve: {why} ({path})")
    if cache_max_bytes is not None:
        prune_cache(cache_dir, cache_max_bytes, keep=path)
    return forward


def probe_difference(forward: OnnxForward, reference) -> float:
    """Mean |forward - torch| on the probe frame."""
    x, d, expected = reference
    return float(np.abs(forward(x, d) - expected).mean())


def int8_forward(onnx: bytes, threads: int, reference, recorded: float) -> tuple[Optional[OnnxForward], str]:
    """(the int8 model's CPU session, "") if it is as close to torch on the probe frame as when it was
    made (`recorded`), else (None, why not)."""
    try:
        forward = OnnxForward(ort.InferenceSession(onnx, session_options(threads), providers=[CPU]), "onnxruntime-int8")
        difference = probe_difference(forward, reference)
    except Exception as exc:  # ORT's own exception types, for a model it cannot load or run
        return None, f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
    if not difference <= recorded + INT8_PROBE_SLACK:
        return None, (f"differs from float32 by {difference:.3f} on the probe frame, where it differed by "
                      f"{recorded:.3f} when it was made")
    return forward, ""


def travnet_model(data: bytes, name: str, device: str, runtime: Runtime, cache_dir: str | os.PathLike,
                  threads: int, source: Optional[str] = None, int8: bool = True,
                  cache_max_bytes: Optional[int] = None) -> TravNetModel:
    """A served TravNet from checkpoint bytes, on the runtime the settings pick; CheckpointError if unusable."""
    net, card = ckpt.load_bytes(data, "cpu", source)
    if resolve_runtime(runtime, device) == "torch":
        return TravNetModel(net, card, name, device)
    onnx = ckpt.int8_onnx(data) if device == "cpu" else None
    if int8 and onnx is not None:
        forward, why = int8_forward(onnx, threads, torch_reference(net), card["int8"]["probe_difference"])
        if forward is not None:
            return TravNetModel(net, card, name, device, forward=forward)
        log.warning("%s: its int8 model does not serve (%s); float32 serves instead", source or name, why)
    forward = onnx_forward(net, hashlib.sha256(data).hexdigest(), Path(cache_dir).expanduser(), device, threads,
                           cache_max_bytes)
    return TravNetModel(net, card, name, device, forward=forward)
