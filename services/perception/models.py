"""Perception models behind one interface, at the network resolution (424x240).

    prediction = model.predict(rgb uint8 [H, W, 3], depth_m float32 [H, W], camera, T_base_camera)
    prediction.mu float32 [240, 424] in [0, 1], prediction.nu (or None), prediction.camera

Inputs of another size are resized to 424x240 (RGB by area averaging, depth by nearest
neighbour so holes stay 0 and edges are not smeared) and the intrinsics rescaled to match.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Protocol

import cv2
import numpy as np
import torch

from common.geometry import PinholeCamera, camera_mount
from services.perception import checkpoint as ckpt
from services.perception.geometric import GeometricParams, blind_mu, geometric_mu
from services.perception.travnet import INPUT_HEIGHT, INPUT_WIDTH, TravNet, inference_copy

BUILTINS = ("geometric", "blind")

# The TravNet the project ships, made by its own pipeline (`wayfast learn --preset quick --ship`).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "travnet_default.pt"


def checkpoint_path(name: str) -> Path:
    """A checkpoint file by path, or `default` for the shipped one."""
    return DEFAULT_CHECKPOINT if name == "default" else Path(name)


@dataclass
class Prediction:
    mu: np.ndarray
    nu: Optional[np.ndarray]
    camera: PinholeCamera


class Model(Protocol):
    name: str
    kind: str  # "builtin" or "checkpoint"
    card: dict

    def predict(self, rgb: np.ndarray, depth_m: np.ndarray, camera: PinholeCamera,
                T_base_camera: np.ndarray) -> Prediction: ...


def to_network_size(rgb: np.ndarray, depth_m: np.ndarray, camera: PinholeCamera,
                    width: int = INPUT_WIDTH, height: int = INPUT_HEIGHT):
    """(rgb, depth, camera) resampled to width x height, pixel centres aligned as PinholeCamera.scaled."""
    h, w = depth_m.shape
    if rgb.shape[:2] != (h, w) or (camera.width, camera.height) != (w, h):
        raise ValueError(f"rgb {rgb.shape[:2]}, depth {depth_m.shape} and camera {camera.width}x{camera.height} disagree")
    if (w, h) == (width, height):
        return rgb, depth_m, camera
    interpolation = cv2.INTER_AREA if w > width else cv2.INTER_LINEAR
    rgb_out = cv2.resize(np.ascontiguousarray(rgb), (width, height), interpolation=interpolation)
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(int), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(int), w - 1)
    return rgb_out, depth_m[np.ix_(rows, cols)], camera.scaled(width, height)


class GeometricModel:
    kind = "builtin"

    def __init__(self, params: GeometricParams = GeometricParams(), name: str = "geometric"):
        self.name, self.params = name, params
        self.card = {"description": "depth-only: ground plane (RANSAC), step height and depth discontinuities",
                     "params": params.__dict__.copy()}

    def predict(self, rgb, depth_m, camera, T_base_camera) -> Prediction:
        _, depth, cam = to_network_size(rgb, depth_m, camera)
        mu, _plane = geometric_mu(depth, cam, T_base_camera, self.params)
        return Prediction(mu, None, cam)


class BlindModel:
    kind = "builtin"

    def __init__(self, max_range: float = 5.0, name: str = "blind"):
        self.name, self.max_range = name, max_range
        self.card = {"description": "blind pursuit: mu = 1 wherever the camera ray meets the ground in range",
                     "max_range": max_range}
        self._cache: dict[bytes, np.ndarray] = {}

    def predict(self, rgb, depth_m, camera, T_base_camera) -> Prediction:
        cam = camera.scaled(INPUT_WIDTH, INPUT_HEIGHT)
        key = repr(cam).encode() + np.asarray(T_base_camera, np.float64).tobytes()
        if key not in self._cache:  # the answer depends only on the camera and its mounting
            self._cache = {key: blind_mu(cam, np.asarray(T_base_camera, np.float64), self.max_range)}
        return Prediction(self._cache[key].copy(), None, cam)


class TravNetModel:
    kind = "checkpoint"

    def __init__(self, net: TravNet, card: dict, name: str = "travnet", device: str = "cpu",
                 optimize: bool = True):
        self.name, self.card, self.device = name, card, torch.device(device)
        self.variant = net.variant
        self.memory_format = torch.channels_last if optimize else torch.contiguous_format
        self.net = inference_copy(net, self.device, fuse=optimize, channels_last=optimize)

    @staticmethod
    def from_bytes(data: bytes, name: Optional[str] = None, device: str = "cpu") -> "TravNetModel":
        net, card = ckpt.load_bytes(data, "cpu")
        return TravNetModel(net, card, name or f"travnet-{hashlib.sha256(data).hexdigest()[:8]}", device)

    def tensors(self, rgb: np.ndarray, depth: np.ndarray):
        # Arrays from the wire are read-only views; torch wants its own writable memory.
        x = torch.from_numpy(np.array(rgb, np.uint8)).to(self.device).permute(2, 0, 1)[None].float().div_(255.0)
        d = torch.from_numpy(np.array(depth, np.float32)).to(self.device)[None, None]
        return x.contiguous(memory_format=self.memory_format), d.contiguous(memory_format=self.memory_format)

    def predict(self, rgb, depth_m, camera, T_base_camera) -> Prediction:
        rgb, depth, cam = to_network_size(rgb, depth_m, camera)
        x, d = self.tensors(rgb, depth)
        with torch.inference_mode():
            out = self.net(x, d if self.variant == "rgbd" else None)[0].float().cpu().numpy()
        return Prediction(np.ascontiguousarray(out[0]), np.ascontiguousarray(out[1]) if len(out) > 1 else None, cam)


def probe_frame(seed: int = 0):
    """A synthetic frame (textured flat ground seen by a tilted camera) for checking a model before use."""
    camera = PinholeCamera.from_hfov(INPUT_WIDTH, INPUT_HEIGHT, np.radians(87.0))
    T_base_camera = camera_mount(0.2, 0.5, np.radians(15.0))
    rays = camera.rays() @ T_base_camera[:3, :3].T
    with np.errstate(divide="ignore"):
        depth = np.where(rays[..., 2] < -1e-3, -T_base_camera[2, 3] / rays[..., 2], 0.0)
    depth = np.where(depth < 10.0, depth, 0.0).astype(np.float32)
    rgb = np.random.default_rng(seed).integers(0, 256, (INPUT_HEIGHT, INPUT_WIDTH, 3), dtype=np.uint8)
    return rgb, depth, camera, T_base_camera


class ModelCheckError(ValueError):
    pass


def check_model(model: Model) -> float:
    """Run the probe frame; raise ModelCheckError unless mu (and nu) are finite, in [0, 1], 424x240. Returns ms."""
    rgb, depth, camera, T = probe_frame()
    t0 = time.perf_counter()
    try:
        pred = model.predict(rgb, depth, camera, T)
    except Exception as exc:
        raise ModelCheckError(f"test forward pass failed: {type(exc).__name__}: {exc}") from exc
    ms = 1e3 * (time.perf_counter() - t0)
    for label, out in (("mu", pred.mu), ("nu", pred.nu)):
        if out is None:
            continue
        if out.shape != (INPUT_HEIGHT, INPUT_WIDTH):
            raise ModelCheckError(f"{label} has shape {out.shape}, expected {(INPUT_HEIGHT, INPUT_WIDTH)}")
        if not np.isfinite(out).all():
            raise ModelCheckError(f"{label} holds NaN or inf on the test frame")
        if out.min() < 0 or out.max() > 1:
            raise ModelCheckError(f"{label} leaves [0, 1] on the test frame ({out.min():.3g}..{out.max():.3g})")
    return ms


def builtin(name: str, params: GeometricParams = GeometricParams()) -> Model:
    if name == "geometric":
        return GeometricModel(params)
    if name == "blind":
        return BlindModel(params.max_range)
    raise KeyError(f"no built-in model {name!r} (built-ins: {', '.join(BUILTINS)})")
