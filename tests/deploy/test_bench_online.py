"""`wayfast bench online`'s figures: what counts as a class the shipped model knew."""
from deploy.bench_online import summary


def test_the_classes_it_knew_include_obstacles_and_leave_out_the_new_one():
    figures = {"mae": {"deepsnow": 0.3, "snow": 0.03, "grass": 0.04, "rock": 0.07, "tree": 0.26, "robot": 0.5},
               "mu": {"deepsnow": 0.3}}
    got = summary(figures, "deepsnow", {"success_rate": 1.0, "time_s": 30.0})
    assert got["mae_new_class"] == 0.3 and got["mu_new_class"] == 0.3
    assert got["mae_known"] == {"snow": 0.03, "grass": 0.04, "rock": 0.07, "tree": 0.26}
    assert got["success_rate"] == 1.0
