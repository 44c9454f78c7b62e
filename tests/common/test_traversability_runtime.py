"""TravNet through ONNX Runtime: same maps as torch, the export cache, provider choice, bad input refused."""
import hashlib
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from perception_scenes import CAMERA, T_BASE_CAMERA, load_orfd, orfd_stamps, render_box_scene

from common.traversability import checkpoint as ckpt
from common.traversability import runtime
from common.traversability.checkpoint import CheckpointError
from common.traversability.models import DEFAULT_CHECKPOINT, TorchForward, TravNetModel, check_model
from common.traversability.runtime import CPU, CUDA, TENSORRT, cache_file, travnet_model
from common.traversability.travnet import TravNet


def box_frame():
    depth, on_box = render_box_scene()
    rgb = np.full((240, 424, 3), 90, np.uint8)
    rgb[on_box] = (200, 40, 40)
    return rgb, depth, CAMERA, T_BASE_CAMERA


def scenes():
    frames = [box_frame()]
    frames += [load_orfd(stamp) for stamp in orfd_stamps()[:2]]  # real frames, resized to 424x240 on the way
    return frames


def served(data, name, cache_dir, int8=False):
    """float32 unless asked: these tests hold the export to torch's outputs (int8: tests/learner/test_training_quantize.py)."""
    return travnet_model(data, name, "cpu", "auto", cache_dir, 2, int8=int8)


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint")
    data = ckpt.read(DEFAULT_CHECKPOINT)
    cache = tmp_path_factory.mktemp("onnx")
    return data, cache, served(data, "default", cache)


def test_served_maps_equal_torch_on_real_looking_frames(shipped):
    data, _, served = shipped
    reference = TravNetModel(*ckpt.load_bytes(data), name="default")
    assert served.forward.runtime == "onnxruntime" and reference.forward.runtime == "torch"
    for rgb, depth, camera, T in scenes():
        expected, got = reference.predict(rgb, depth, camera, T), served.predict(rgb, depth, camera, T)
        assert got.mu.shape == (240, 424) and got.mu.dtype == np.float32 and got.nu is None
        assert float(np.abs(got.mu - expected.mu).max()) < 1e-4
        assert got.camera == expected.camera
    assert check_model(served) > 0


def test_the_shipped_checkpoint_serves_its_int8_model_by_default(shipped):
    data, cache, _ = shipped
    model = served(data, "default", cache, int8=True)
    assert model.forward.runtime == "onnxruntime-int8" and model.card["int8"]["mae_delta"] <= 0.01
    assert check_model(model) > 0


def test_an_rgb_network_with_two_outputs_serves_mu_and_nu_as_torch(tmp_path):
    torch.manual_seed(3)
    data = ckpt.to_bytes(TravNet("rgb", 2))
    model, reference = served(data, "rgb", tmp_path), TravNetModel(*ckpt.load_bytes(data))
    rgb, depth, camera, T = box_frame()
    got, expected = model.predict(rgb, depth, camera, T), reference.predict(rgb, depth, camera, T)
    assert model.forward.runtime == "onnxruntime" and got.nu is not None
    assert max(np.abs(got.mu - expected.mu).max(), np.abs(got.nu - expected.nu).max()) < 1e-4


def test_the_export_is_cached_by_checkpoint_hash_and_reused(shipped, monkeypatch):
    data, cache, _ = shipped
    path = cache_file(cache, hashlib.sha256(data).hexdigest())
    assert path.is_file() and "424x240" in path.name and f"opset{runtime.OPSET}" in path.name
    assert [p.name for p in cache.iterdir()] == [path.name]  # no temporary file left behind
    monkeypatch.setattr(runtime, "export_onnx", lambda *a: pytest.fail("exported again despite the cache"))
    assert served(data, "again", cache).forward.runtime == "onnxruntime"


@pytest.fixture(scope="module")
def small_checkpoint():
    torch.manual_seed(1)
    return ckpt.to_bytes(TravNet("rgbd"), half=True)


@pytest.mark.parametrize("damage", ["truncated", "another checkpoint's export"])
def test_a_bad_cache_entry_is_exported_again_not_served(tmp_path, shipped, small_checkpoint, damage):
    path = cache_file(tmp_path, hashlib.sha256(small_checkpoint).hexdigest())
    data, cache, _ = shipped
    other = cache_file(cache, hashlib.sha256(data).hexdigest()).read_bytes()  # opens fine, other outputs
    path.write_bytes(other[: len(other) // 2] if damage == "truncated" else other)
    model = served(small_checkpoint, "t", tmp_path)
    assert path.read_bytes() != other[: len(other) // 2] and path.read_bytes() != other
    reference = TravNetModel(*ckpt.load_bytes(small_checkpoint))
    rgb, depth, camera, T = box_frame()
    assert np.abs(model.predict(rgb, depth, camera, T).mu - reference.predict(rgb, depth, camera, T).mu).max() < 1e-4


def test_a_corrupt_checkpoint_is_refused_with_its_reason_before_any_export(tmp_path, small_checkpoint):
    with pytest.raises(CheckpointError, match="bad.pt: not a readable checkpoint"):
        travnet_model(small_checkpoint[: len(small_checkpoint) // 2], "bad", "cpu", "onnxruntime", tmp_path, 2,
                      source="bad.pt")
    assert not any(tmp_path.iterdir())


def test_runtime_torch_serves_torch(tmp_path, small_checkpoint):
    model = travnet_model(small_checkpoint, "t", "cpu", "torch", tmp_path, 2)
    assert isinstance(model.forward, TorchForward) and not any(tmp_path.iterdir())


def test_runtime_and_provider_choice():
    assert runtime.resolve_runtime("auto", "cpu", [CPU]) == "onnxruntime"
    assert runtime.resolve_runtime("auto", "cuda", [CUDA, CPU]) == "torch"
    assert runtime.resolve_runtime("auto", "cuda", [TENSORRT, CUDA, CPU]) == "onnxruntime"  # a Jetson
    assert runtime.resolve_runtime("torch", "cpu", [CPU]) == "torch"
    assert runtime.execution_providers("cpu", Path("/c"), [TENSORRT, CUDA, CPU]) == [CPU]
    trt, cuda, cpu = runtime.execution_providers("cuda", Path("/c"), [TENSORRT, CUDA, CPU])
    assert trt[0] == TENSORRT and trt[1]["trt_engine_cache_path"] == "/c/tensorrt" and (cuda, cpu) == (CUDA, CPU)
    assert runtime.execution_providers("cuda", Path("/c"), [CUDA, CPU]) == [CUDA, CPU]


def test_an_export_that_does_not_reproduce_torch_is_refused(tmp_path, shipped, small_checkpoint, monkeypatch):
    data, cache, _ = shipped
    wrong = cache_file(cache, hashlib.sha256(data).hexdigest())  # stands in for an exporter that got it wrong
    monkeypatch.setattr(runtime, "export_onnx", lambda net, path: wrong)
    with pytest.raises(RuntimeError, match="cannot serve: differs from torch by"):
        served(small_checkpoint, "t", tmp_path)


def test_the_export_cache_stays_within_its_bound_dropping_the_least_recently_used(tmp_path):
    checkpoints = []
    for seed in range(3):
        torch.manual_seed(10 + seed)
        checkpoints.append(ckpt.to_bytes(TravNet("rgb"), half=True))
    paths = [cache_file(tmp_path, hashlib.sha256(c).hexdigest()) for c in checkpoints]
    travnet_model(checkpoints[0], "a", "cpu", "auto", tmp_path, 1, cache_max_bytes=None)
    size = paths[0].stat().st_size
    bound = int(2.5 * size)  # room for two exports
    travnet_model(checkpoints[1], "b", "cpu", "auto", tmp_path, 1, cache_max_bytes=bound)
    old = paths[0].stat().st_mtime - 60
    os.utime(paths[0], (old, old))
    os.utime(paths[1], (old - 60, old - 60))  # b is older than a ...
    travnet_model(checkpoints[0], "a again", "cpu", "auto", tmp_path, 1, cache_max_bytes=bound)  # ... until a is used
    travnet_model(checkpoints[2], "c", "cpu", "auto", tmp_path, 1, cache_max_bytes=bound)
    assert [p.is_file() for p in paths] == [True, False, True]
    assert sum(p.stat().st_size for p in tmp_path.glob("*.onnx")) <= bound


def test_the_export_about_to_serve_is_kept_even_past_the_bound(tmp_path, small_checkpoint):
    travnet_model(small_checkpoint, "t", "cpu", "auto", tmp_path, 1, cache_max_bytes=0)
    assert cache_file(tmp_path, hashlib.sha256(small_checkpoint).hexdigest()).is_file()
