"""`wayfast bench nav` end to end, one short episode: every service its own process, the sim in the loop."""
import json
import subprocess
import sys

import pytest

from common.testing import free_port
from deploy.launcher import profile_on_port

pytestmark = pytest.mark.slow


def _bench(tmp_path, methods: str) -> dict:
    profile = profile_on_port("sim", free_port(), tmp_path / "sim.yaml", perception={"model": "geometric"})
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "nav", "--profile", str(profile),
                           "--scenarios", "forest", "--methods", methods, "--episodes", "1",
                           "--time-limit", "20", "--out", str(tmp_path / "bench"),
                           "--json", str(tmp_path / "nav.json")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((tmp_path / "nav.json").read_text())


def test_one_episode_runs_the_whole_stack_and_reports(tmp_path):
    report = _bench(tmp_path, "geometric")
    row = report["scenarios"]["forest"]["geometric"]
    assert row["episodes"] == 1 and 0.0 <= row["success_rate"] <= 1.0
    assert set(row) >= {"success_rate", "episodes", "time_to_goal_s", "path_ratio", "collisions", "stuck"}
    episode = report["episodes"][0]
    assert episode["time_s"] > 5.0 and episode["path_length_m"] > 0.5  # it really drove
    assert (tmp_path / "bench" / "nav_forest.png").stat().st_size > 10_000


def test_oracle_drives_on_the_true_map_and_perception_comes_back(tmp_path):
    # Perception is stopped for oracle and started again for geometric, whose mission waits for a
    # geometric map before its goal: a report at all says perception came back.
    report = _bench(tmp_path, "oracle,geometric")
    assert set(report["scenarios"]["forest"]) == {"oracle", "geometric"}
    assert report["scenarios"]["forest"]["oracle"]["episodes"] == 1
    oracle, geometric = report["episodes"]
    assert (oracle["model"], geometric["model"]) == ("oracle", "geometric") and geometric["time_s"] > 5.0
    assert oracle["time_s"] > 5.0 and oracle["path_length_m"] > 0.5, oracle  # it really drove on the truth
