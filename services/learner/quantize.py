"""`wayfast quantize`: TravNet in int8, calibrated on training frames, shipped only where it keeps its accuracy.

Static quantization with ONNX Runtime's own tooling (onnxruntime.quantization): the float32 export
(common.traversability.runtime, BN folded) is pre-processed, its activation ranges calibrated on
frames of the training data, and every convolution quantized (QDQ; weights int8 per output
channel, activations uint8; the u8s8 kernels ORT runs fastest on x86 without VNNI: 102 ms against
123 ms for QOperator and 171 ms for u8u8 on this machine's 2 threads, float32 143 ms).

The int8 model is then run beside the float32 one on held-out frames (the validation dataset's
recordings the checkpoint never trained on), masked MAE against their labels as `wayfast eval`
computes it. Only when int8 loses at most `max_delta` (0.01) does it go into the checkpoint
(common.traversability.checkpoint.with_int8), with both figures and the frames it saw in the card;
otherwise the command fails and writes nothing.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import onnxruntime as ort
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process
from tqdm import tqdm

from common.traversability import checkpoint as ckpt
from common.traversability.models import TravNetModel, to_network_size
from common.traversability.runtime import CPU, OnnxForward, export_onnx, probe_difference, session_options, torch_reference
from services.learner.dataset import frame_camera, load_manifest, read_frame
from services.learner.evaluate import evaluate_dataset

QUANTIZATION = "onnxruntime static QDQ, weights int8 per channel, activations uint8, MinMax calibration"
MAX_DELTA = 0.01


def network_inputs(data: str | os.PathLike, entries: list[dict]) -> Iterator[dict[str, np.ndarray]]:
    """ORT feeds (rgb, depth at the network's size) of dataset frames."""
    for entry in entries:
        sample = read_frame(data, entry["id"])
        camera, _ = frame_camera(entry)
        rgb, depth, _ = to_network_size(sample["rgb"], sample["depth_m"], camera)
        x, d = TravNetModel.inputs(rgb, depth)
        yield {"rgb": x, "depth": d}


class _Frames(CalibrationDataReader):
    def __init__(self, feeds: Iterator[dict[str, np.ndarray]], names: set[str], progress: tqdm):
        self.feeds, self.names, self.progress = feeds, names, progress

    def get_next(self) -> Optional[dict[str, np.ndarray]]:
        feed = next(self.feeds, None)
        if feed is None:
            return None
        self.progress.update()
        return {k: v for k, v in feed.items() if k in self.names}


def calibration_entries(data: str | os.PathLike, frames: int, seed: int = 0) -> list[dict]:
    entries = load_manifest(data)["frames"]
    if len(entries) > frames:
        idx = np.random.default_rng(seed).choice(len(entries), frames, replace=False)
        entries = [entries[i] for i in sorted(idx)]
    return entries


def quantize_export(float_onnx: Path, data: str | os.PathLike, entries: list[dict], out: Path,
                    progress: bool = True) -> Path:
    """The int8 model of `float_onnx`, its activations calibrated on `entries` of dataset `data`."""
    names = {i.name for i in ort.InferenceSession(str(float_onnx), providers=[CPU]).get_inputs()}
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(float_onnx), str(prepared))
        with tqdm(total=len(entries), desc="calibration frames", unit="frame", disable=not progress) as bar:
            quantize_static(str(prepared), str(out), _Frames(network_inputs(data, entries), names, bar),
                            quant_format=QuantFormat.QDQ, per_channel=True, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8)
    return out


def quantize(model: str | os.PathLike, calibration: str | os.PathLike, validation: str | os.PathLike,
             out: str | os.PathLike, frames: int = 64, max_frames: Optional[int] = None, threads: int = 2,
             max_delta: float = MAX_DELTA, progress: bool = True) -> dict:
    """Write `out`: checkpoint `model` with its int8 model inside, if int8 keeps masked MAE on the
    validation frames within `max_delta` of float32. Returns the card's int8 section; ValueError
    (nothing written) when int8 loses more."""
    data = ckpt.read(model)
    net, card = ckpt.load_bytes(data, "cpu", Path(model).name)
    entries = calibration_entries(calibration, frames)
    with tempfile.TemporaryDirectory() as tmp:
        float_onnx = export_onnx(net, Path(tmp) / "float32.onnx")
        int8_onnx = quantize_export(float_onnx, calibration, entries, Path(tmp) / "int8.onnx", progress)
        onnx = int8_onnx.read_bytes()
        models = {precision: TravNetModel(net, card, precision, forward=OnnxForward(
                      ort.InferenceSession(str(path), session_options(threads), providers=[CPU])))
                  for precision, path in (("float32", float_onnx), ("int8", int8_onnx))}
        metrics, _ = evaluate_dataset(models, validation, "val", max_frames, progress=progress, examples=0)
        probe = probe_difference(models["int8"].forward, torch_reference(net))
    mae32, mae8 = metrics["float32"]["masked_mae"], metrics["int8"]["masked_mae"]
    record = {
        "masked_mae_float32": float(mae32), "masked_mae_int8": float(mae8), "mae_delta": float(mae8 - mae32),
        "probe_difference": probe,
        "calibration": {"dataset": str(calibration), "frames": len(entries),
                        "recordings": sorted({e["recording"] for e in entries})},
        "validation": {"dataset": str(validation), "frames": int(metrics["int8"]["frames"]),
                       "pixels": int(metrics["int8"]["pixels"])},
        "quantization": QUANTIZATION,
        "onnxruntime": ort.__version__,
        "float32_checkpoint_sha256": hashlib.sha256(data).hexdigest(),
    }
    if mae8 - mae32 > max_delta:
        raise ValueError(f"int8 masked MAE {mae8:.4f} against float32 {mae32:.4f} on {record['validation']['frames']} "
                         f"validation frames: it loses {mae8 - mae32:.4f}, more than {max_delta}; nothing written")
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(ckpt.with_int8(data, onnx, record))
    os.replace(tmp, out)
    return ckpt.load_bytes(out.read_bytes())[1]["int8"]
