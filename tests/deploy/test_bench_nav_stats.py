import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from common.messages import TraversabilityMap
from deploy.bench_nav import METHOD_RTF, parse_rtf, summarize, wilson
from deploy.mission import MissionResult, plot_missions


def _result(outcome, t=20.0, path=22.0, straight=20.0, collisions=0, stuck=False, final=0.5):
    return MissionResult(outcome=outcome, scenario="s", seed=0, model="m", start=(0, 0, 0), goal=(20, 0), time_s=t,
                         path_length_m=path, straight_m=straight, final_distance_m=final, collisions=collisions,
                         stuck=stuck, mean_true_mu=0.8, realtime_factor=1.0, wall_s=t,
                         trajectory=np.zeros((2, 3)))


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


def _world(fill: float) -> TraversabilityMap:
    return TraversabilityMap(kind="bev", mu=np.full((12, 25), fill, np.float32), origin_x=-2.0, origin_y=-6.0,
                             resolution=1.0)


def test_plot_draws_each_world_under_its_own_episodes(tmp_path):
    line = np.stack([np.linspace(0, 2, 200), np.zeros(200), np.zeros(200)], -1)
    results = []
    for seed, fill in ((0, 0.2), (1, 0.9)):
        for model in ("wayfast", "geometric"):
            r = _result("reached")
            r.seed, r.model, r.trajectory, r.world = seed, model, line, _world(fill)
            results.append(r)
    path = tmp_path / "nav.png"
    plot_missions(results, path, "two worlds")
    image = plt.imread(path)
    assert image.shape[1] > 1.5 * image.shape[0]  # two panels side by side
    left, right = image[:, : image.shape[1] // 2, :3], image[:, image.shape[1] // 2:, :3]
    # a low-traction world is drawn red, a high-traction one green: each panel shows its own world
    assert left[..., 0].mean() - left[..., 1].mean() > right[..., 0].mean() - right[..., 1].mean() + 0.05


def test_summary_keeps_a_thinned_trajectory():
    r = _result("reached")
    r.trajectory = np.stack([np.linspace(0, 2, 2001), np.zeros(2001), np.zeros(2001)], -1)
    trail = np.array(r.summary()["trajectory"])
    assert 20 <= len(trail) <= 22 and trail[0, 0] == 0.0 and trail[-1, 0] == 2.0


def test_rtf_is_one_factor_or_one_per_method():
    methods = ["wayfast", "geometric", "oracle"]
    assert parse_rtf("0.8", methods) == {"wayfast": 0.8, "geometric": 0.8, "oracle": 0.8}
    assert parse_rtf("geometric=2", methods) == {"wayfast": METHOD_RTF["wayfast"], "geometric": 2.0,
                                                  "oracle": METHOD_RTF["oracle"]}
    for bad in ("0", "fast", "wayfast=0.5,moon=1", "wayfast", "wayfast=-1", "geometric=1e9"):
        with pytest.raises(SystemExit):
            parse_rtf(bad, methods)
