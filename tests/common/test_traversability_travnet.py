"""TravNet shapes and ranges, and checkpoints: round trip, half precision, rejection of bad files."""
import io

import numpy as np
import pytest
import torch

from common.traversability import checkpoint as ckpt
from common.traversability.checkpoint import CheckpointError
from common.traversability.models import TravNetModel, check_model, probe_frame
from common.traversability.travnet import Normalization, TravNet, inference_copy


def inputs(seed=0, size=(240, 424), n=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, *size, generator=g), 6 * torch.rand(n, 1, *size, generator=g)


SMALL = (120, 212)  # where the network's resolution does not matter, keep the CPU time low


@pytest.mark.parametrize("variant,channels", [("rgbd", 1), ("rgb", 1), ("rgbd", 2), ("rgb", 2)])
def test_output_shape_and_range(variant, channels):
    torch.manual_seed(0)
    net = TravNet(variant, channels).eval()
    rgb, depth = inputs(n=2 if channels == 2 else 1)
    depth[:, :, :40] = 0  # holes
    with torch.inference_mode():
        out = net(rgb, depth if variant == "rgbd" else None)
    assert out.shape == (len(rgb), channels, 240, 424)
    assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1


def test_depth_matters_only_to_the_rgbd_variant():
    torch.manual_seed(0)
    rgb, depth = inputs(size=SMALL)
    rgbd = TravNet("rgbd").eval()
    with torch.inference_mode():
        assert not torch.allclose(rgbd(rgb, depth), rgbd(rgb, depth * 0.5))
        with pytest.raises(ValueError, match="needs a depth"):
            rgbd(rgb)
    assert TravNet("rgb").depth is None


def test_inference_copy_matches_the_trained_network():
    torch.manual_seed(0)
    net = TravNet("rgbd")
    net.train()
    rgb, depth = inputs(size=SMALL, n=2)
    net(rgb, depth)  # move the BN running statistics away from their initial values
    net.eval()
    fast = inference_copy(net)
    with torch.inference_mode():
        ref = net(rgb, depth)
        out = fast(rgb.contiguous(memory_format=torch.channels_last), depth.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(ref, out, atol=1e-4)


def trained_like(variant="rgbd", channels=1, seed=0):
    torch.manual_seed(seed)
    return TravNet(variant, channels, Normalization(depth_mean=2.5, depth_std=1.5, max_depth=8.0)).eval()


def test_checkpoint_round_trip_keeps_weights_card_and_normalization(tmp_path):
    net = trained_like("rgb", 2)
    path = ckpt.save(net, tmp_path / "m.pt", training_data={"frames": 1200, "source": "sim"},
                     validation={"mae_mu": 0.08})
    loaded, card = ckpt.load(path)
    assert card["variant"] == "rgb" and card["outputs"] == ["mu", "nu"] and card["input_size"] == [424, 240]
    assert card["training_data"]["frames"] == 1200 and card["validation"]["mae_mu"] == 0.08
    assert card["normalization"]["max_depth"] == 8.0 and loaded.normalization == net.normalization
    assert card["created"] and card["format_version"] == ckpt.FORMAT_VERSION and card["dtype"] == "float32"
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


def test_half_precision_checkpoint_is_small_and_loads_as_float32():
    net = trained_like()
    full, half = ckpt.to_bytes(net), ckpt.to_bytes(net, half=True)
    assert len(half) < 0.55 * len(full)
    loaded, card = ckpt.load_bytes(half)
    assert card["dtype"] == "float16"
    assert all(v.dtype == torch.float32 for v in loaded.state_dict().values() if v.is_floating_point())
    rgb, depth = inputs(size=SMALL)
    with torch.inference_mode():
        assert torch.allclose(loaded(rgb, depth), net(rgb, depth), atol=2e-2)


def test_weights_beyond_float16_are_refused_at_save_time():
    net = trained_like()
    with torch.no_grad():
        net.head.bias.fill_(1e6)
    with pytest.raises(CheckpointError, match="head.bias is not finite in float16"):
        ckpt.to_bytes(net, half=True)
    assert ckpt.load_bytes(ckpt.to_bytes(net))[0].head.bias[0] == 1e6


@pytest.fixture(scope="module")
def good_bytes():
    return ckpt.to_bytes(trained_like(), half=True)


def rewrite(data: bytes, edit) -> bytes:
    blob = torch.load(io.BytesIO(data), weights_only=True)
    edit(blob)
    buf = io.BytesIO()
    torch.save(blob, buf)
    return buf.getvalue()


@pytest.mark.parametrize("name,make,reason", [
    ("empty", lambda b: b"", "empty"),
    ("truncated", lambda b: b[: len(b) // 2], "not a readable checkpoint"),
    ("garbage", lambda b: bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)), "not a readable"),
    ("bit flip in the archive", lambda b: b[:200] + bytes([b[200] ^ 0xFF]) + b[201:], "not a readable|not a wayfast"),
    ("plain state_dict", lambda b: rewrite(b, lambda d: (d.clear(), d.update({"w": torch.zeros(1)}))), "not a wayfast"),
    ("no card", lambda b: rewrite(b, lambda d: d.pop("card")), "card is missing"),
    ("card lacks validation", lambda b: rewrite(b, lambda d: d["card"].pop("validation")), "lacks 'validation'"),
    ("wrong architecture", lambda b: rewrite(b, lambda d: d["card"].update(architecture="unet")), "architecture"),
    ("wrong input size", lambda b: rewrite(b, lambda d: d["card"].update(input_size=[640, 480])), "input size"),
    ("bad normalization", lambda b: rewrite(b, lambda d: d["card"]["normalization"].update(depth_std=0.0)), "positive"),
    ("card says rgb", lambda b: rewrite(b, lambda d: d["card"].update(variant="rgb")), "unexpected.*depth"),
    ("missing weight", lambda b: rewrite(b, lambda d: d["state_dict"].pop("head.bias")), "missing.*head.bias"),
    ("wrong shape", lambda b: rewrite(b, lambda d: d["state_dict"].update({"head.bias": torch.zeros(3)})), "shape"),
    ("nan weight", lambda b: rewrite(b, lambda d: d["state_dict"]["decoder.0.conv.weight"].view(-1)[0].fill_(float("nan"))), "NaN"),
])
def test_bad_checkpoints_are_rejected_with_a_reason(good_bytes, name, make, reason):
    with pytest.raises(CheckpointError, match=reason):
        ckpt.load_bytes(make(good_bytes))


def test_a_pickle_that_would_run_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("ran code",))
    path = tmp_path / "evil.pt"
    torch.save({"format": ckpt.FORMAT, "payload": Evil()}, path)
    with pytest.raises(CheckpointError, match="evil.pt: not a readable checkpoint"):
        ckpt.load(path)
    with pytest.raises(CheckpointError, match="cannot read"):
        ckpt.load(tmp_path / "absent.pt")


def test_travnet_model_predicts_at_network_size_from_any_input_size(good_bytes):
    model = TravNetModel.from_bytes(good_bytes, name="t")
    assert check_model(model) > 0
    rgb, depth, camera, T = probe_frame()
    big_rgb = np.repeat(np.repeat(rgb, 3, 0), 3, 1)
    big_depth = np.repeat(np.repeat(depth, 3, 0), 3, 1)
    pred = model.predict(big_rgb, big_depth, camera.scaled(424 * 3, 240 * 3), T)
    assert pred.mu.shape == (240, 424) and pred.nu is None and pred.mu.dtype == np.float32
    assert (pred.camera.width, pred.camera.height) == (424, 240)
    assert np.isclose(pred.camera.fx, camera.fx) and np.isclose(pred.camera.cx, camera.cx)


def decoder_tuned(data: bytes) -> bytes:
    """`data` with only the decoder and head moved, as the online learner's rounds move them."""
    net, card = ckpt.load_bytes(data)
    with torch.no_grad():
        for p in [*net.decoder.parameters(), *net.head.parameters()]:
            p.add_(0.01)
    return ckpt.to_bytes(net, {"online": True}, {"masked_mae": 0.1}, half=card["dtype"] == "float16")


def test_a_patch_carries_only_the_weights_that_changed_and_rebuilds_the_file_exactly(good_bytes):
    new = decoder_tuned(good_bytes)
    patch, rebuilt = ckpt.make_patch(good_bytes, new)
    assert ckpt.apply_patch(good_bytes, patch) == rebuilt  # what the other side rebuilds, byte for byte
    (net, card), (want, want_card) = ckpt.load_bytes(rebuilt), ckpt.load_bytes(new)
    assert card == want_card and card["training_data"] == {"online": True}
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), want.state_dict().values()))
    decoder = sum(p.numel() for p in [*want.decoder.parameters(), *want.head.parameters()])
    assert len(patch) < 2 * decoder * 1.05 < len(new) / 4  # float16, a little container, compressed


@pytest.mark.parametrize("name,make,reason", [
    ("another base", lambda base, patch: (decoder_tuned(base), patch), "patch is for the checkpoint"),
    ("truncated", lambda base, patch: (base, patch[: len(patch) // 2]), "truncated"),
    ("garbage", lambda base, patch: (base, b"\xfd7zXZ\x00" + bytes(500)), "not a readable patch"),
    ("a checkpoint, not a patch", lambda base, patch: (base, __import__("lzma").compress(base)), "not a wayfast.travnet-patch"),
    ("a bomb", lambda base, patch: (base, __import__("lzma").compress(bytes(3 * len(base) + 2**21))), "expands past"),
])
def test_a_patch_for_another_base_or_damaged_is_refused(good_bytes, name, make, reason):
    base, patch = make(good_bytes, ckpt.make_patch(good_bytes, decoder_tuned(good_bytes))[0])
    with pytest.raises(CheckpointError, match=reason):
        ckpt.apply_patch(base, patch)
