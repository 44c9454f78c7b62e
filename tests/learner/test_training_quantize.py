"""`wayfast quantize`: an int8 TravNet inside the checkpoint, calibrated, validated, served, refused when it is worse."""
import io

import numpy as np
import pytest
import torch

from common.traversability import checkpoint as ckpt
from common.traversability.checkpoint import CheckpointError
from common.traversability.models import DEFAULT_CHECKPOINT
from common.traversability.runtime import travnet_model
from services.learner import dataset
from services.learner.quantize import quantize
from services.learner.settings import DatasetSettings

from training_synthetic import Box, Scene, write_recording

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped checkpoint")


def synthetic_dataset(root, name, boxes):
    scene = Scene(width=212, height=120, boxes=boxes)
    path = root / f"{name}.mcap"
    write_recording(path, scene, lambda x: 0.2 if x >= 2.3 else 0.9, duration=4.0, frame_hz=4.0)
    dataset.build([path], root / name, DatasetSettings(min_labeled_pixels=5, preview_frames=0), progress=False)
    return root / name


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    root = tmp_path_factory.mktemp("quantize")
    calibration = synthetic_dataset(root, "train", [Box((2.6, -1.0, 0.0), (2.8, 1.0, 0.5))])
    validation = synthetic_dataset(root, "held-out", [Box((2.4, 0.2, 0.0), (2.6, 1.5, 0.4), (40, 90, 160))])
    out = root / "int8.pt"
    record = quantize(DEFAULT_CHECKPOINT, calibration, validation, out, frames=4, progress=False)
    return root, calibration, validation, out, record


def test_the_int8_model_travels_in_the_checkpoint_with_its_figures(quantized):
    _, _, _, out, record = quantized
    data = out.read_bytes()
    net, card = ckpt.load_bytes(data)  # the float32 network is still there, unchanged
    assert card["int8"] == record and record["calibration"]["frames"] == 4
    assert record["mae_delta"] == pytest.approx(record["masked_mae_int8"] - record["masked_mae_float32"])
    assert record["mae_delta"] <= 0.01 and record["validation"]["frames"] > 0
    assert ckpt.int8_onnx(data) is not None


def test_the_int8_model_serves_close_to_float32_unless_switched_off(quantized, tmp_path):
    _, _, validation, out, _ = quantized
    data = out.read_bytes()
    int8 = travnet_model(data, "q", "cpu", "auto", tmp_path, 2)
    float32 = travnet_model(data, "f", "cpu", "auto", tmp_path, 2, int8=False)
    assert int8.forward.runtime == "onnxruntime-int8" and float32.forward.runtime == "onnxruntime"
    entry = dataset.load_manifest(validation)["frames"][0]
    sample = dataset.read_frame(validation, entry["id"])
    camera, T = dataset.frame_camera(entry)
    got = int8.predict(sample["rgb"], sample["depth_m"], camera, T).mu
    expected = float32.predict(sample["rgb"], sample["depth_m"], camera, T).mu
    assert got.shape == expected.shape and 0 < float(np.abs(got - expected).mean()) < 0.1


def test_int8_that_loses_more_than_allowed_is_refused_and_nothing_is_written(quantized):
    root, calibration, validation, _, _ = quantized
    out = root / "refused.pt"
    with pytest.raises(ValueError, match="more than -1"):
        quantize(DEFAULT_CHECKPOINT, calibration, validation, out, frames=2, max_delta=-1.0, progress=False)
    assert not out.exists() and not out.with_name(out.name + ".tmp").exists()


def _resaved(data: bytes, change) -> bytes:
    blob = torch.load(io.BytesIO(data), weights_only=True)
    change(blob)
    buffer = io.BytesIO()
    torch.save(blob, buffer)
    return buffer.getvalue()


def test_an_int8_model_that_does_not_load_leaves_float32_serving(quantized, tmp_path, caplog):
    _, _, _, out, record = quantized
    unloadable = ckpt.with_int8(out.read_bytes(), b"not an onnx model", record)
    served = travnet_model(unloadable, "bad", "cpu", "auto", tmp_path, 2)
    assert served.forward.runtime == "onnxruntime" and "does not serve" in caplog.text


def test_a_damaged_or_incomplete_int8_section_is_refused_with_its_reason(quantized, tmp_path):
    _, _, _, out, record = quantized
    data = out.read_bytes()
    flipped = _resaved(data, lambda blob: blob[ckpt.INT8_KEY].__setitem__(100, blob[ckpt.INT8_KEY][100] ^ 1))
    with pytest.raises(CheckpointError, match="sha256"):
        travnet_model(flipped, "damaged", "cpu", "auto", tmp_path, 2)
    with pytest.raises(CheckpointError, match="mae_delta"):
        ckpt.with_int8(data, b"x", {k: v for k, v in record.items() if k != "mae_delta"})
    orphan = _resaved(data, lambda blob: blob.pop(ckpt.INT8_KEY))
    with pytest.raises(CheckpointError, match="do not go together"):
        ckpt.int8_onnx(orphan)
