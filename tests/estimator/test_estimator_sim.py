"""The estimator against the MuJoCo sim's physics: both as processes on loopback Zenoh (slow, ~4.5 min: the sim at half real time)."""
import pytest

from services.estimator.settings import EstimatorSettings
from services.estimator.sim_accuracy import sim_accuracy


@pytest.mark.slow
def test_traction_estimate_in_the_sim_meets_the_targets(tmp_path):
    """Issue targets: median |mu - truth| <= 0.1 on steady patches, settled within 1.5 s of a new patch
    (within 0.1 of the truth from then on, one noisy fix aside: bench.settle_times), dtheta within
    0.05 rad after 10 s of driving, position RMSE <= 1.5 GNSS sigma. On level ground: over relief a slipping
    robot also slides sideways, which the paper's model does not have (test_estimator_sim_replay.py)."""
    figures = sim_accuracy(EstimatorSettings(), timeout_s=600.0, plot=tmp_path / "sim_accuracy.png", max_slope_deg=0.0)
    assert (tmp_path / "sim_accuracy.png").is_file()
    assert len(figures["settle_s_each"]) >= 3, figures["terrain_sequence"]
    assert any(t in ("snow", "mud") for t in figures["terrain_sequence"])
    assert figures["mu_abs_err_p50"] <= 0.1, figures
    assert figures["settle_s"] <= 1.5, figures
    assert figures["dtheta_abs_err_max"] <= 0.05, figures
    assert figures["pos_rmse_m"] <= 1.5 * figures["gnss_sigma"], figures
    assert figures["statuses"] == ["ok"]
