"""The learning loop on the real stack (router, sim, estimator, perception as processes, on a free port):
collect by teleop -> dataset -> train -> evaluate on a fresh sim world."""
import json

import pytest

from common.testing import free_port
from deploy.collect import collect
from deploy.learn import sim_frames
from services.learner import dataset
from services.learner.evaluate import evaluate
from services.learner.settings import CollectSettings, DatasetSettings, TrainSettings
from services.learner.train import train
from services.learner import recording

pytestmark = pytest.mark.slow


@pytest.fixture
def profile(tmp_path):
    from common.config import PROFILE_DIR

    port = free_port()
    text = (PROFILE_DIR / "sim.yaml").read_text().replace("7447", str(port))
    path = tmp_path / "sim-test.yaml"
    path.write_text(text)
    return path


def test_collect_build_train_eval(tmp_path, profile):
    settings = CollectSettings(minutes=0.4, driver="teleop", episode_s=12.0, seeds=[3], explore_fraction=1.0)
    paths = collect(settings, tmp_path / "runs", log_dir=str(tmp_path / "logs"), profile=str(profile))
    assert paths
    for p in paths:
        frames, states = recording.load(p)
        assert frames and states
        assert all(s.key in ("sensors/rgbd", "state", "cmd_vel") for s in recording.read(p, ("sensors/rgbd", "state", "cmd_vel")))
    manifest = dataset.build(paths, tmp_path / "data", DatasetSettings(min_labeled_pixels=20), progress=False)
    assert manifest["frames"], manifest["skipped"]
    assert (tmp_path / "data" / "preview.png").exists()
    out = tmp_path / "model.pt"
    train(tmp_path / "data", out, TrainSettings(epochs=1, batch_size=4, width=106, height=60, val_fraction=0.0),
          device="cpu", max_steps=1, progress=False, threads=1)
    result = evaluate(str(out), str(tmp_path / "data"), sim_frames("mixed", 101, 2), split="all",
                      report_dir=str(tmp_path / "report"), progress=False)
    assert result["mean_mu_by_terrain"] and "geometric" in result["baselines"]
    json.dumps(result)
