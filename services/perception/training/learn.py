"""`wayfast learn`: collect -> dataset -> train -> evaluate -> push, in one command.

Both presets drive in mixed worlds (every ground class, trees and rocks) and, for a quarter of the
time, in urban ones (walls and buildings, which mixed worlds lack). Presets (all other settings as in
the paper):
- paper: 60 + 20 sim minutes of driving, TravNet trained at 424x240 for 50 epochs, batch 16.
- quick: fits a 2-core CPU in one to two hours: 12 + 4 sim minutes of driving (16-35 wall minutes with
  sim and estimator on 2 cores; at most 1920 frames at 2 fps), training at 212x120 (half the resolution
  each way: 8.8 instead of 34 GFLOP per image and step) for 10 epochs with lr 5e-4 instead of 1e-4
  (few steps from scratch: no ImageNet weights offline), evaluation on 30 frames of each of two sim
  worlds whose seeds were not driven in. The checkpoint still runs at 424x240 (fully convolutional).
  It drives by teleop (straight at each goal): MPPI with 2048 samples on 2 shared cores moves the
  robot too slowly to gather much experience per sim minute.
`--init` fine-tunes a checkpoint instead of starting from scratch: after more driving is appended to
the dataset (`wayfast dataset build --append`), `--from train --init default` and a few epochs at a
lower `--lr`.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from services.perception.training.settings import CollectSettings, DatasetSettings, TrainSettings


@dataclass(frozen=True)
class Drive:
    """One collect run: a share of the driving, in worlds of one scenario."""

    scenario: str
    share: float  # of the preset's minutes
    seeds: tuple[int, ...]


DRIVES = (Drive("mixed", 0.75, (1, 2, 3, 4, 5)), Drive("urban", 0.25, (1, 2, 3, 4)))


@dataclass(frozen=True)
class Preset:
    minutes: float
    epochs: int
    width: int
    height: int
    eval_frames: int
    lr: float = 1e-4
    driver: str = "auto"
    eval_seeds: tuple[int, ...] = (101, 102)
    drives: tuple[Drive, ...] = DRIVES


PRESETS = {
    "quick": Preset(minutes=16.0, epochs=10, width=212, height=120, eval_frames=30, lr=5e-4, driver="teleop"),
    "paper": Preset(minutes=80.0, epochs=50, width=424, height=240, eval_frames=100),
}
EVAL_SCENARIO = "mixed"


def push_model(path: Path, profile: str = "sim", name: Optional[str] = None, timeout: float = 60.0) -> str:
    """Send the checkpoint to the running perception service (ModelRequest swap); returns the active name."""
    from common.cli_options import client_settings
    from services.perception.training.collect import router_listening

    settings = client_settings(argparse.Namespace(profile=profile, connect=None, robot=None), "learn")
    if not router_listening(settings.zenoh.connect):
        raise RuntimeError("no stack is running")
    return push_bytes(settings, path.read_bytes(), name or path.stem, timeout)


def push_bytes(settings, data: bytes, name: str, timeout: float = 60.0) -> str:
    from common import keys as K
    from common.messages import ModelReply, ModelRequest
    from common.node import query
    from common.session import open_session

    session = open_session(settings.zenoh)
    try:
        keys = K.Keys(settings.robot)
        request = ModelRequest(action="swap", name=name, checkpoint=data, client="learn")
        reply = query(session, keys(K.PERCEPTION_MODEL), request, ModelReply, timeout=timeout)
    finally:
        session.close()
    if not reply.ok:
        raise RuntimeError(f"perception refused the model: {reply.error}")
    return reply.active.name if reply.active else name


STAGES = ("collect", "dataset", "train", "eval")


def learn(preset: str = "quick", work: str | Path = "learn", minutes: Optional[float] = None,
          epochs: Optional[int] = None, start: str = "collect", push: bool = True, ship: bool = False,
          profile: str = "sim", driver: Optional[str] = None, init: Optional[str] = None,
          lr: Optional[float] = None) -> int:
    """The whole pipeline in `work`; `start` resumes a run at a stage, reusing what the earlier ones left."""
    from services.perception.training.cli import _json_safe, print_summary
    from services.perception.training.collect import collect
    from services.perception.training.dataset import build
    from services.perception.training.evaluate import DEFAULT_CHECKPOINT, evaluate
    from services.perception.training.train import train

    p = PRESETS[preset]
    work = Path(work)
    runs, data, model = work / "runs", work / "data", work / "model.pt"
    todo = set(STAGES[STAGES.index(start):])
    summary_path = work / "learn.json"
    timings = json.loads(summary_path.read_text()).get("timings", {}) if summary_path.exists() else {}
    t0 = time.time()
    if "collect" in todo:
        for drive in p.drives:
            settings = CollectSettings(scenario=drive.scenario, minutes=(minutes or p.minutes) * drive.share,
                                       seeds=list(drive.seeds), driver=driver or p.driver)
            collect(settings, runs, log_dir=str(work / "logs"), profile=profile)
        timings["collect_s"] = round(time.time() - t0)
    if "dataset" in todo:
        recordings = sorted(runs.glob("*.mcap"))
        if not recordings:
            print(f"no recordings in {runs}")
            return 1
        t0 = time.time()
        manifest = build(recordings, data, DatasetSettings())
        timings["dataset_s"] = round(time.time() - t0)
        print(f"dataset: {len(manifest['frames'])} frames, mu histogram {manifest['mu_histogram']}")
        for name, reason in manifest["unreadable"].items():
            print(f"  left out {name}: {reason}")
    if "train" in todo:
        t0 = time.time()
        train(data, model, TrainSettings(epochs=epochs or p.epochs, width=p.width, height=p.height, lr=lr or p.lr,
                                         init=init))
        timings["train_s"] = round(time.time() - t0)
    recipe = {"preset": preset, "init": init, "lr": lr or p.lr, "epochs": epochs or p.epochs}
    summary_path.write_text(json.dumps({**recipe, "timings": timings}, indent=2))  # a resume keeps them
    t0 = time.time()
    results = {}
    for i, seed in enumerate(p.eval_seeds):
        results[seed] = evaluate(str(model), str(data) if i == 0 else None, EVAL_SCENARIO, seed, p.eval_frames,
                                 str(work / f"report-seed{seed}"))
        print(f"-- sim world {EVAL_SCENARIO} seed {seed} (not driven in)")
        print_summary(results[seed])
    timings["eval_s"] = round(time.time() - t0)
    summary = {**recipe, "timings": timings, "eval": results}
    (work / "learn.json").write_text(json.dumps(_json_safe(summary), indent=2, default=str))
    if ship:
        DEFAULT_CHECKPOINT.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(model, DEFAULT_CHECKPOINT)
        shutil.copyfile(work / "learn.json", DEFAULT_CHECKPOINT.with_suffix(".eval.json"))
        print(f"shipped {DEFAULT_CHECKPOINT}")
    if push:
        try:
            print(f"pushed: perception now runs {push_model(model, profile)}")
        except Exception as exc:  # the stack may not be up: learning still succeeded
            print(f"not pushed ({exc}); with the stack up (`wayfast up`): `wayfast model push {model}`")
    print(f"timings: {timings}")
    return 0
