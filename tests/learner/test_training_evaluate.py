"""Evaluation: AUROC against a brute-force count, masked MAE per bin, dataset and sim-world runs."""
import json

import numpy as np
import pytest

from common.traversability.models import builtin
from services.learner import dataset
from services.learner.evaluate import Accumulator, auroc, evaluate_dataset, evaluate_sim
from services.learner.settings import DatasetSettings

from training_synthetic import Box, Scene, write_recording


def brute_auroc(scores, positive):
    pos, neg = scores[positive], scores[~positive]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return wins / (len(pos) * len(neg))


def test_auroc_matches_the_pairwise_definition():
    rng = np.random.default_rng(0)
    scores = np.round(rng.random(300), 1)  # many ties
    positive = rng.random(300) < scores * 0.8
    assert auroc(scores, positive) == pytest.approx(brute_auroc(scores, positive))
    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([False, False, True, True])) == 1.0
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), np.array([False, False, True, True])) == 0.0
    assert np.isnan(auroc(np.array([0.1, 0.2]), np.array([True, True])))


def test_accumulator_per_bin_and_perfect_prediction():
    label = np.array([[0.05, 0.3, 0.5, 0.95]], np.float32)
    mask = np.array([[True, True, True, False]])
    acc = Accumulator()
    acc.add(label.copy(), label, mask)
    r = acc.result()
    assert r["masked_mae"] == 0.0 and r["auroc_mu_lt_0_5"] == 1.0 and r["pixels"] == 3
    acc = Accumulator()
    acc.add(label + 0.1, label, mask)
    r = acc.result()
    assert r["masked_mae"] == pytest.approx(0.1, abs=1e-6)
    assert r["masked_mae_by_bin"]["0.0-0.2"] == pytest.approx(0.1, abs=1e-6)
    assert r["masked_mae_by_bin"]["0.8-1.0"] is None  # masked out


@pytest.fixture(scope="module")
def eval_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaldata")
    scene = Scene(width=96, height=64, boxes=[Box((2.6, -1.0, 0.0), (2.8, 1.0, 0.5))])
    paths = []
    for i in range(2):
        path = root / f"run-{i}.mcap"
        write_recording(path, scene, lambda x: 0.0 if x >= 2.3 else 1.0, duration=6.0, frame_hz=4.0)
        paths.append(path)
    dataset.build(paths, root / "data", DatasetSettings(min_labeled_pixels=5, preview_frames=0), progress=False)
    return root / "data"


def test_baselines_on_dataset_labels(eval_data):
    models = {"geometric": builtin("geometric"), "blind": builtin("blind")}
    results, examples = evaluate_dataset(models, eval_data, split="all", progress=False)
    for name in models:
        assert results[name]["pixels"] > 0 and 0 <= results[name]["masked_mae"] <= 1
    # The wall in front of the robot: blind calls it free (mu 1) where the label says stuck.
    assert results["blind"]["masked_mae_by_bin"]["0.0-0.2"] > 0.5
    assert results["geometric"]["masked_mae"] < results["blind"]["masked_mae"]
    assert examples


def test_eval_cli_writes_json_and_report(eval_data, tmp_path):
    from deploy.cli import main

    out = tmp_path / "eval.json"
    rc = main(["eval", "geometric", "--data", str(eval_data), "--split", "all", "--json", str(out),
               "--report", str(tmp_path / "report"), "--quiet"])
    assert rc == 0
    got = json.loads(out.read_text())
    assert set(got) >= {"masked_mae", "auroc_mu_lt_0_5", "baselines"}
    assert "blind" in got["baselines"] and "masked_mae" in got["baselines"]["blind"]
    assert (tmp_path / "report" / "report.md").read_text().startswith("# TravNet evaluation")
    assert (tmp_path / "report" / "examples_dataset.png").exists()


def test_mean_mu_per_terrain_class_on_a_sim_world():
    pytest.importorskip("services.sim.world")
    from deploy.learn import sim_frames

    result, examples = evaluate_sim({"blind": builtin("blind")}, sim_frames("mixed", 100, 2), progress=False)
    means = result["means"]["blind"]
    assert means and all(0.0 <= v <= 1.0 for v in means.values())
    assert "grass" in means or "dirt" in means
    assert len(examples) == 2


def test_per_class_error_against_the_sims_true_mu():
    """Blind pursuit predicts 1 where the ray meets the ground in range and 0 elsewhere: on a class of
    true mu t a share p of ones has error p (1 - t) + (1 - p) t, which for deep snow (t = 0) is its mean."""
    pytest.importorskip("services.sim.world")
    from deploy.learn import sim_frames
    from services.sim.terrain import NOMINAL_MU

    result, _ = evaluate_sim({"blind": builtin("blind")}, sim_frames("drifts", 103, 3), progress=False,
                             examples=0, true_mu=NOMINAL_MU)
    mae, means = result["mae"]["blind"], result["means"]["blind"]
    assert {"deepsnow", "snow", "grass"} <= set(mae)
    for cls, error in mae.items():
        t, p = NOMINAL_MU[cls], means[cls]
        assert error == pytest.approx(p * (1 - t) + (1 - p) * t, abs=2e-4), cls
    assert mae["deepsnow"] == pytest.approx(means["deepsnow"], abs=2e-4)
