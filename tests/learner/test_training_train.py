"""Training on a tiny generated dataset: LDS weights, masked loss, the loss going down, resume."""
import numpy as np
import pytest
import torch

from common.traversability import checkpoint as ckpt
from services.learner import dataset
from services.learner.settings import DatasetSettings, LabelSettings, TrainSettings
from services.learner.train import (FrameDataset, lds_weights, masked_l1, split_by_recording, train, validate)

from training_synthetic import Box, Scene, write_recording


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    scene = Scene(width=64, height=48, boxes=[Box((2.6, -1.0, 0.0), (2.8, 1.0, 0.5))])
    paths = []
    for i, patch in enumerate([(1.0, 1.8), (1.4, 2.2), (0.8, 1.6)]):
        def mu_of_x(x, lo=patch[0], hi=patch[1]):
            if x >= 2.6 - 0.29:
                return 0.0
            return 0.3 if lo <= x < hi else 1.0

        path = root / f"run-{i}.mcap"
        write_recording(path, scene, mu_of_x, duration=6.0, frame_hz=4.0)
        paths.append(path)
    # the synthetic tracks' mu is what the robot felt at each pose: an estimate with no lag
    settings = DatasetSettings(min_labeled_pixels=5, preview_frames=0, labels=LabelSettings(mu_lag_s=0.0))
    dataset.build(paths, root / "data", settings, progress=False)
    return root / "data"


def test_lds_weights_on_a_known_histogram():
    w = lds_weights([10, 0, 30, 0, 60], 5)
    np.testing.assert_allclose(w, [(1 - 0.1) / 4, 1 / 4, (1 - 0.3) / 4, 1 / 4, (1 - 0.6) / 4])
    assert w.sum() == pytest.approx(1.0)  # (n - sum P) / (n - 1)
    with pytest.raises(ValueError):
        lds_weights([1, 2, 3], 5)


def test_masked_loss_ignores_unlabeled_pixels():
    torch.manual_seed(0)
    target = torch.rand(2, 1, 8, 8)
    mask = torch.zeros(2, 1, 8, 8)
    mask[:, :, :4] = 1
    pred = target.clone()
    pred[:, :, 4:] = 1 - pred[:, :, 4:]  # wrong only where unlabeled
    assert float(masked_l1(pred, target, mask)) == pytest.approx(0.0, abs=1e-7)
    pred2 = target + 0.1 * mask  # 0.1 off on every labeled pixel
    assert float(masked_l1(pred2, target, mask)) == pytest.approx(0.1, rel=1e-5)  # normalized by labeled pixels
    weights = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5])
    target3 = torch.full((1, 1, 2, 2), 0.95)  # bin 4
    got = masked_l1(torch.zeros_like(target3), target3, torch.ones_like(target3), weights)
    assert float(got) == pytest.approx(0.95 * 0.5, rel=1e-5)


def test_split_keeps_recordings_apart(tiny_data):
    manifest = dataset.load_manifest(tiny_data)
    tr, va = split_by_recording(manifest, 0.2, seed=0)
    assert va and tr
    assert not ({e["recording"] for e in tr} & {e["recording"] for e in va})


def test_augmentation_flips_label_mask_and_depth_together(tiny_data):
    entries = dataset.load_manifest(tiny_data)["frames"][:1]
    plain = FrameDataset(tiny_data, entries, 64, 48)[0]
    flipped = FrameDataset(tiny_data, entries, 64, 48, augment=True, flip_p=1.0, jitter=0.0)[0]
    for a, b in zip(plain, flipped):
        torch.testing.assert_close(a.flip(-1), b)


def test_training_lowers_the_loss_and_writes_a_checkpoint(tiny_data, tmp_path):
    out = tmp_path / "model.pt"
    s = TrainSettings(epochs=5, batch_size=4, width=64, height=48, lr=1e-3, flip_p=0.0, jitter=0.0, half=True)
    result = train(tiny_data, out, s, device="cpu", max_steps=1, progress=False, threads=1)
    losses = [h["train_loss"] for h in result["history"]]
    assert losses[-1] < losses[0]
    net, card = ckpt.load(out)
    assert card["dtype"] == "float16" and card["training_data"]["frames"] > 0
    assert "masked_mae" in card["validation"]
    assert (tmp_path / "model_curves.png").stat().st_size > 1000
    with torch.no_grad():  # the checkpoint runs at the network's resolution
        y = net(torch.rand(1, 3, 240, 424), torch.rand(1, 1, 240, 424) * 4)
    assert y.shape == (1, 1, 240, 424)


def test_the_checkpoint_keeps_the_epoch_with_the_lowest_validation_error(tiny_data, tmp_path):
    """At lr 1e-3 on the tiny set the validation error is lowest after the fifth of six epochs (0.121,
    against 0.165 after the sixth): the checkpoint holds that epoch's weights and validation, and a
    resumed run keeps them."""
    out = tmp_path / "model.pt"
    s = TrainSettings(epochs=6, batch_size=4, width=64, height=48, val_width=64, val_height=48, lr=1e-3, flip_p=0.0,
                      jitter=0.0, half=False)
    result = train(tiny_data, out, s, device="cpu", max_steps=3, progress=False, threads=1)
    maes = [h["val_masked_mae"] for h in result["history"]]
    best = int(np.argmin(maes))
    assert best < len(maes) - 1  # else this would not tell the best epoch from the last
    net, card = ckpt.load(out)
    assert card["training_data"]["selected_epoch"] == best + 1 and card["training_data"]["epochs"] == 6
    assert card["validation"]["masked_mae"] == pytest.approx(maes[best]) == result["validation"]["masked_mae"]
    _, val_entries = split_by_recording(dataset.load_manifest(tiny_data), s.val_fraction, s.seed)
    loader = torch.utils.data.DataLoader(FrameDataset(tiny_data, val_entries, s.val_width, s.val_height), batch_size=4)
    again = validate(net, loader, torch.device("cpu"), s, torch.full((s.n_bins,), 1.0 / s.n_bins))
    assert again["masked_mae"] == pytest.approx(maes[best], rel=1e-4)  # the weights are that epoch's
    train(tiny_data, out, s.model_copy(update={"epochs": 7}), resume=True, device="cpu", max_steps=1,
          progress=False, threads=1)
    _, card = ckpt.load(out)
    assert card["validation"]["masked_mae"] <= maes[best]


def test_validation_is_at_the_served_resolution_whatever_the_training_size(tiny_data, tmp_path):
    """Trained at 48x32, the checkpoint's validation (and so the epoch it keeps) is the error at the 424x240
    perception serves it at, not at the training size."""
    out = tmp_path / "model.pt"
    s = TrainSettings(epochs=4, batch_size=4, width=48, height=32, lr=1e-3, flip_p=0.0, jitter=0.0, half=False)
    train(tiny_data, out, s, device="cpu", max_steps=3, progress=False, threads=1)
    net, card = ckpt.load(out)
    assert card["training_data"]["resolution"] == [48, 32]
    assert card["training_data"]["val_resolution"] == [424, 240]
    _, val_entries = split_by_recording(dataset.load_manifest(tiny_data), s.val_fraction, s.seed)
    weights = torch.full((s.n_bins,), 1.0 / s.n_bins)

    def mae_at(width, height):
        loader = torch.utils.data.DataLoader(FrameDataset(tiny_data, val_entries, width, height), batch_size=4)
        return validate(net, loader, torch.device("cpu"), s, weights)["masked_mae"]

    served, trained = mae_at(424, 240), mae_at(48, 32)
    assert abs(served - trained) > 1e-3  # else this would not tell the two apart
    assert card["validation"]["masked_mae"] == pytest.approx(served, rel=1e-4)


def test_resume_continues_from_the_saved_epoch(tiny_data, tmp_path):
    out = tmp_path / "model.pt"
    s = TrainSettings(epochs=2, batch_size=4, width=64, height=48, flip_p=0.0, jitter=0.0)
    first = train(tiny_data, out, s, device="cpu", max_steps=1, progress=False, threads=1)
    assert [h["epoch"] for h in first["history"]] == [1, 2]
    second = train(tiny_data, out, s.model_copy(update={"epochs": 3}), resume=True, device="cpu", max_steps=1,
                   progress=False, threads=1)
    assert [h["epoch"] for h in second["history"]] == [1, 2, 3]
    assert second["history"][:2] == first["history"]
    _, card = ckpt.load(out)
    assert card["training_data"]["epochs"] == 3


def test_fine_tuning_starts_from_the_checkpoint_it_names(tiny_data, tmp_path):
    base = tmp_path / "base.pt"
    s = TrainSettings(epochs=1, batch_size=4, width=64, height=48, flip_p=0.0, jitter=0.0, half=False)
    train(tiny_data, base, s, device="cpu", max_steps=1, progress=False, threads=1)
    tuned = tmp_path / "tuned.pt"
    train(tiny_data, tuned, s.model_copy(update={"init": str(base), "lr": 1e-12}), device="cpu", max_steps=1,
          progress=False, threads=1)
    (before, _), (after, card) = ckpt.load(base), ckpt.load(tuned)
    # A fresh start (seeded as `base` was) would sit one Adam step (~lr = 1e-4) away from it; BatchNorm
    # statistics move in any case, so only the weights are compared.
    for name, weight in before.named_parameters():
        assert torch.allclose(dict(after.named_parameters())[name], weight, atol=1e-6), name
    assert card["training_data"]["init"] == str(base)
    with pytest.raises(ValueError, match="rgbd TravNet"):
        train(tiny_data, tmp_path / "rgb.pt", s.model_copy(update={"init": str(base), "variant": "rgb"}),
              device="cpu", max_steps=1, progress=False, threads=1)


def test_a_fine_tune_no_better_than_its_start_keeps_the_start_model(tiny_data, tmp_path):
    """At lr 0.5 every epoch of the fine-tune is worse than the model it started from: the checkpoint holds
    the start model's weights and validation, and its card says no epoch was kept."""
    base = tmp_path / "base.pt"
    s = TrainSettings(epochs=4, batch_size=4, width=64, height=48, val_width=64, val_height=48, lr=1e-3,
                      flip_p=0.0, jitter=0.0, half=False)
    train(tiny_data, base, s, device="cpu", max_steps=3, progress=False, threads=1)
    tuned = tmp_path / "tuned.pt"
    result = train(tiny_data, tuned, s.model_copy(update={"init": str(base), "lr": 0.5, "epochs": 2}), device="cpu",
                   max_steps=3, progress=False, threads=1)
    start = result["training_data"]["start_validation"]["masked_mae"]
    assert min(h["val_masked_mae"] for h in result["history"]) > start  # else this would not test the rule
    (before, base_card), (after, card) = ckpt.load(base), ckpt.load(tuned)
    assert card["training_data"]["selected_epoch"] == 0
    assert card["validation"]["masked_mae"] == pytest.approx(start) == pytest.approx(base_card["validation"]["masked_mae"])
    for name, weight in before.state_dict().items():
        assert torch.equal(after.state_dict()[name], weight), name


@pytest.mark.slow
def test_torchrun_two_processes_train_with_ddp(tiny_data, tmp_path):
    import subprocess
    import sys

    from common.testing import free_port

    out = tmp_path / "ddp.pt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(free_port()),
           "-m", "deploy.cli", "train", str(tiny_data), "-o", str(out), "--epochs", "1", "--batch-size", "2",
           "--width", "64", "--height", "48", "--threads", "1", "--device", "cpu", "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.count("checkpoint ") == 1
    _, card = ckpt.load(out)
    assert card["training_data"]["epochs"] == 1


def test_the_weighted_mae_counts_rare_labels_as_the_loss_does():
    """95 pixels labelled 0.9 and 5 labelled 0.1, all predicted 0.9: the plain MAE hardly sees the rare
    ones, the weighted one counts each label bin by its LDS weight."""
    class Constant(torch.nn.Module):
        def forward(self, rgb, depth):
            return torch.full((rgb.shape[0], 1, *rgb.shape[2:]), 0.9)

    target = torch.full((1, 1, 10, 10), 0.9)
    target[0, 0, 0, :5] = 0.1
    mask = torch.ones_like(target)
    batch = [(torch.zeros(1, 3, 10, 10), torch.zeros(1, 1, 10, 10), target, mask)]
    weights = torch.tensor(lds_weights([5, 0, 0, 0, 95], 5), dtype=torch.float32)
    scores = validate(Constant(), batch, torch.device("cpu"), TrainSettings(outputs=1), weights)
    assert scores["masked_mae"] == pytest.approx(0.04)
    # (5 x 0.2375 x 0.8) / (95 x 0.0125 + 5 x 0.2375)
    assert scores["weighted_mae"] == pytest.approx(0.4)
