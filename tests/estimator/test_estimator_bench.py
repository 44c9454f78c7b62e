"""The bench's pieces: lane choice on a truth map, settle metric, and the `wayfast bench estimator` command."""
import json

import numpy as np
import pytest

from common.messages import TraversabilityMap
from services.estimator.bench import settle_times, solve_times
from services.estimator.sim_accuracy import choose_lane


def test_lane_crosses_soft_ground_and_avoids_obstacles():
    res = 0.1
    mu = np.full((200, 400), 0.97, np.float32)  # 20 m x 40 m of grass, origin (-20, -10)
    mu[:, 150:220] = 0.3  # a snow band 7 m wide, x in [-5, 2)
    mu[:, 260:300] = 0.25  # mud, x in [6, 10)
    mu[90:110, 100:110] = 0.0  # a rock across y in [-1, 1)
    grid = TraversabilityMap(kind="bev", mu=mu, origin_x=-20.0, origin_y=-10.0, resolution=res)
    score, y, x0, x1, segments = choose_lane(grid)
    assert score >= 3
    assert not (-1.0 - 0.7 <= y <= 1.0 + 0.7)  # clear of the rock with the clearance
    kinds = [k for k, _ in segments]
    assert "soft" in kinds and kinds[0] == "firm"
    assert x0 < -5.0 and x1 > 2.0


def test_settle_time_measures_the_last_excursion_before_the_next_change():
    t = np.arange(0, 10, 0.1)
    truth = np.where(t < 5.0, 0.9, 0.3)
    est = truth.copy()
    est[(t >= 5.0) & (t < 6.0)] = 0.6  # 1 s late after the change at 5 s
    assert settle_times(t, est, truth, [5.0]) == [pytest.approx(1.0, abs=0.11)]
    assert settle_times(t, truth, truth, [5.0]) == [0.0]


def test_settle_time_passes_over_one_noisy_fix_but_not_two():
    t = np.arange(0, 10, 0.02)  # states at 50 Hz, the estimate held 0.1 s between fixes
    truth = np.where(t < 5.0, 0.9, 0.3)
    est = truth.copy()
    est[(t >= 5.0) & (t < 5.5)] = 0.6
    one_fix = est.copy()
    one_fix[(t >= 8.0) & (t < 8.1)] += 0.2
    two_fixes = est.copy()
    two_fixes[(t >= 8.0) & (t < 8.2)] += 0.2
    assert settle_times(t, one_fix, truth, [5.0]) == [pytest.approx(0.5, abs=0.05)]
    assert settle_times(t, two_fixes, truth, [5.0]) == [pytest.approx(3.2, abs=0.1)]
    assert settle_times(t, one_fix, truth, [5.0], spike_s=0.0) == [pytest.approx(3.1, abs=0.05)]


def test_solve_times_compare_the_solvers_on_the_same_windows():
    r = solve_times(10, duration_s=3.0)
    assert len(r.gn_ms) == len(r.ipopt_ms) >= 25
    assert r.max_m_diff < 1e-5 and r.max_state_diff < 1e-5


def test_wayfast_bench_estimator_writes_the_json(tmp_path):
    from deploy.cli import main

    out = tmp_path / "est.json"
    assert main(["bench", "estimator", "--nodes", "10", "--duration", "2", "--accuracy", "synthetic",
                 "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert set(figures["solve_ms"]["10"]) == {"p50", "p99"}
    for key in ("mu_abs_err_p50", "settle_s", "dtheta_abs_err"):
        assert np.isfinite(figures[key])
    assert figures["mu_abs_err_p50"] < 0.1
