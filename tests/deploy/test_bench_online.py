"""`wayfast bench online`: what counts as a class the shipped model knew, and a short run of the whole bench."""
import json
import subprocess
import sys

import pytest

from deploy.bench_online import summary


def test_the_classes_it_knew_include_obstacles_and_leave_out_the_new_one():
    figures = {"mae": {"deepsnow": 0.3, "snow": 0.03, "grass": 0.04, "rock": 0.07, "tree": 0.26, "robot": 0.5},
               "mu": {"deepsnow": 0.3}}
    got = summary(figures, "deepsnow", {"success_rate": 1.0, "time_s": 30.0})
    assert got["mae_new_class"] == 0.3 and got["mu_new_class"] == 0.3
    assert got["mae_known"] == {"snow": 0.03, "grass": 0.04, "rock": 0.07, "tree": 0.26}
    assert got["success_rate"] == 1.0


@pytest.mark.slow
def test_a_short_run_drives_with_the_learner_and_reports(tmp_path):
    """The bench's own loop, in its own stack: the learner on while collect's teleop drives (it broke
    once when collect's driving changed and nothing ran it)."""
    argv = [sys.executable, "-m", "deploy.cli", "bench", "online", "--minutes", "0.25", "--missions", "0",
            "--frames", "2", "--out", str(tmp_path / "online"), "--json", str(tmp_path / "online.json")]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "online.json").read_text())
    assert report["minutes"] >= 0.25 and report["new_class"] == "crustedmud"
    assert report["labelled"] > 0  # the learner labelled what the drive recorded
    assert report["before"]["success_rate"] is None and report["before"]["mae_known"]
    assert list((tmp_path / "online" / "recordings").glob("*.mcap"))
    assert (tmp_path / "online" / "online_mae.png").stat().st_size > 5_000


def test_a_negative_mission_count_is_refused():
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "online", "--missions", "-1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "--missions must be >= 0" in proc.stderr
