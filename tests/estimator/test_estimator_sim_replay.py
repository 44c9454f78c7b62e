"""The estimator core against the sim's physics in one process (deploy/estimator_replay.py):
deterministic for a noise seed, so it pins the estimator's quality where the service-level test
(test_estimator_sim.py) draws new noise and timing every run."""
from services.estimator.settings import EstimatorSettings
from deploy.estimator_replay import replay_accuracy


def test_one_noise_draw_meets_the_targets_on_both_lanes():
    figures = replay_accuracy(EstimatorSettings(), range(1))
    (draw,) = figures["per_seed"]
    assert len(draw["settle_s_each"]) >= 8, draw  # mixed: grass, mud, tall grass, dirt, mud; snowfield: snow twice
    assert draw["mu_abs_err_p50"] <= 0.05, draw  # 0.015 measured; the target is 0.1
    assert draw["settle_s"] <= 1.5, draw  # 1.04 measured
    assert draw["settle_s_strict"] <= 1.5, draw  # 1.12: not one fix off by 0.1 after settling, for this draw
    assert draw["dtheta_abs_err_max"] <= 0.02, draw  # 0.008 measured; the target is 0.05
    assert draw["pos_rmse_m"] <= 1.5 * 0.02, draw
