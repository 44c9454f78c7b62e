import numpy as np

from deploy.bench_nav import summarize, wilson
from deploy.mission import MissionResult


def _result(outcome, t=20.0, path=22.0, straight=20.0, collisions=0, stuck=False, final=0.5):
    return MissionResult(outcome=outcome, scenario="s", seed=0, model="m", start=(0, 0, 0), goal=(20, 0), time_s=t,
                         path_length_m=path, straight_m=straight, final_distance_m=final, collisions=collisions,
                         stuck=stuck, mean_true_mu=0.8, trajectory=np.zeros((2, 3)))


def test_wilson_interval_known_values():
    lo, hi = wilson(4, 5)
    assert abs(lo - 0.376) < 0.005 and abs(hi - 0.964) < 0.005
    assert wilson(0, 5)[0] == 0.0 and wilson(5, 5)[1] == 1.0


def test_summary_counts_only_clean_arrivals_as_success():
    rs = [_result("reached"), _result("reached", collisions=1), _result("stuck", stuck=True), _result("timeout")]
    s = summarize(rs)
    assert s["episodes"] == 4 and s["success_rate"] == 0.25
    assert s["collisions"] == 1 and s["stuck"] == 1
    assert abs(s["path_ratio"] - 1.1) < 1e-9 and s["time_to_goal_s"] == 20.0
