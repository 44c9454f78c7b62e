"""One round of online fine-tuning: a few optimizer steps from the running model on the buffer's recent
frames, mixed with a replay of frames like those it was trained on so it does not forget them, then the
candidate and the running model scored on the same held-back recent frames. Plain torch, no Zenoh.

The loss and its label-distribution weights are training's (train.masked_l1, train.lds_weights). Every
`replay_val_every`-th replay frame is never trained on: candidate and running model are scored on those
too (plain masked MAE), so the learner can refuse a candidate that learnt the new ground by forgetting
the old (LearnerSettings.max_forgetting). The
score is a masked MAE of mu (train.validate), by default weighted as the loss is: the held-back frames
are mostly familiar ground, and weighted, what a candidate learnt on the rare ground counts as much as it
did in training. The candidate's model card keeps both MAEs and names its parent (name and
sha256) and the frames it saw, so any model the learner pushes can be traced back to what made it.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
from torch.utils.data import DataLoader

from common.traversability import checkpoint as ckpt
from services.learner.dataset import load_manifest
from services.learner.settings import OnlineTrainSettings, TrainSettings
from services.learner.train import FrameDataset, lds_weights, masked_l1, rebin, validate


@dataclass
class Round:
    checkpoint: bytes  # the candidate's file
    masked_mae: float  # the candidate's score (OnlineTrainSettings.score) on the held-back frames
    parent_masked_mae: float  # the running model's, on the same frames
    steps: int
    val_frames: int
    replay_mae: Optional[float] = None  # the candidate's masked MAE on the replay's held-back frames (None: no replay)
    parent_replay_mae: Optional[float] = None


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def finetune_round(parent: bytes, parent_name: str, folder: Path, entries: list[dict], s: OnlineTrainSettings,
                   replay: Optional[Path] = None, should_stop: Callable[[], bool] = lambda: False,
                   seed: int = 0) -> Optional[Round]:
    """A candidate from `parent` (checkpoint bytes), trained on the "train" entries of the dataset
    folder and scored on its "val" ones (online.FrameBuffer's splits), or None when told to stop midway."""
    net, card = ckpt.load_bytes(parent, source=parent_name)
    if len(card["outputs"]) != 1:
        raise ValueError(f"{parent_name}: online fine-tuning trains mu only; this model has outputs {card['outputs']}")
    variant = card["variant"]
    train_entries = [e for e in entries if e["split"] == "train"]
    val_entries = [e for e in entries if e["split"] == "val"]
    if not train_entries or not val_entries:
        raise ValueError("no training or no validation frames yet")
    train_set = FrameDataset(folder, train_entries, s.width, s.height, augment=True, seed=seed)
    val_set = FrameDataset(folder, val_entries, s.width, s.height)
    replay_set = replay_val = None
    histogram = rebin(np.sum([e["mu_histogram"] for e in train_entries], axis=0), s.n_bins)
    if replay is not None:
        manifest = load_manifest(replay)
        held, kept = [], []
        for i, e in enumerate(manifest["frames"]):
            (held if i % s.replay_val_every == s.replay_val_every - 1 else kept).append(e)
        replay_set = FrameDataset(replay, kept, s.width, s.height, augment=True, seed=seed)
        if held:
            replay_val = DataLoader(FrameDataset(replay, held, s.width, s.height), batch_size=s.batch_size)
        histogram = histogram + rebin(manifest["mu_histogram"], s.n_bins)
    weights = lds_weights(histogram, s.n_bins)
    if float(weights @ histogram) <= 0:
        weights = np.full(s.n_bins, 1.0 / s.n_bins)
    bin_weights = torch.tensor(weights, dtype=torch.float32)
    scoring = TrainSettings(variant=variant, outputs=1, width=s.width, height=s.height, n_bins=s.n_bins)
    val_loader = DataLoader(val_set, batch_size=s.batch_size)
    cpu = torch.device("cpu")
    parent_scores = validate(net, val_loader, cpu, scoring, bin_weights)
    parent_replay = validate(net, replay_val, cpu, scoring, bin_weights)["masked_mae"] if replay_val else None

    rng = np.random.default_rng(seed)
    n_replay = int(round(s.batch_size * s.replay_share)) if replay_set is not None and len(replay_set) else 0
    trained = [p for name, part in net.named_children() if name in s.trainable for p in part.parameters()]
    for p in net.parameters():
        p.requires_grad_(False)
    for p in trained:
        p.requires_grad_(True)
    optimizer = torch.optim.Adam(trained, lr=s.lr, weight_decay=s.weight_decay)
    net.train()
    for module in net.modules():  # a few small batches would pull the normalization statistics off the model's
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.eval()
    for step in range(s.steps):
        if should_stop():
            return None
        train_set.epoch = step
        items = [train_set[int(i)] for i in rng.integers(0, len(train_set), s.batch_size - n_replay)]
        if n_replay:
            replay_set.epoch = step
            items += [replay_set[int(i)] for i in rng.integers(0, len(replay_set), n_replay)]
        rgb, depth, target, mask = (torch.stack(parts) for parts in zip(*items))
        pred = net(rgb, depth if variant == "rgbd" else None)
        loss = masked_l1(pred, target[:, :1], mask, bin_weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    scores = validate(net, val_loader, cpu, scoring, bin_weights)
    replay_mae = validate(net, replay_val, cpu, scoring, bin_weights)["masked_mae"] if replay_val else None
    training_data = {
        "online": True, "parent": {"name": parent_name, "sha256": sha256(parent)},
        "frames": len(train_set), "frame_ids": [train_entries[0]["id"], train_entries[-1]["id"]],
        "replay": {"dataset": str(replay), "frames": len(replay_set),
                   "held_back": len(replay_val.dataset) if replay_val else 0} if replay_set is not None else None,
        "trained": list(s.trainable), "steps": s.steps, "batch_size": s.batch_size, "replay_per_batch": n_replay, "lr": s.lr,
        "resolution": [s.width, s.height], "lds_weights": [round(float(w), 4) for w in weights],
    }
    parent_data = card.get("training_data", {})
    training_data["origin"] = parent_data.get("origin") if parent_data.get("online") else training_data["parent"]
    training_data["generation"] = int(parent_data.get("generation", 0)) + 1 if parent_data.get("online") else 1
    validation = {"masked_mae": scores["masked_mae"], "parent_masked_mae": parent_scores["masked_mae"],
                  "weighted_mae": scores["weighted_mae"], "parent_weighted_mae": parent_scores["weighted_mae"],
                  "replay_masked_mae": replay_mae, "parent_replay_masked_mae": parent_replay,
                  "score": s.score, "val_frames": len(val_set),
                  "held_back": "every frame of the buffer's validation split (recent frames, never trained on)"}
    data = ckpt.to_bytes(net.eval(), training_data, validation, half=s.half)
    return Round(data, scores[s.score], parent_scores[s.score], s.steps, len(val_set), replay_mae, parent_replay)
