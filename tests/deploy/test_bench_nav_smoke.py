"""`wayfast bench nav` end to end, one short episode: every service its own process, the sim in the loop."""
import json
import subprocess
import sys

import pytest

from common.testing import free_port
from deploy.launcher import profile_on_port

pytestmark = pytest.mark.slow


def test_one_episode_runs_the_whole_stack_and_reports(tmp_path):
    profile = profile_on_port("sim", free_port(), tmp_path / "sim.yaml", perception={"model": "geometric"})
    out = tmp_path / "bench"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "nav", "--profile", str(profile),
                           "--scenarios", "forest", "--methods", "geometric", "--episodes", "1",
                           "--time-limit", "20", "--out", str(out), "--json", str(tmp_path / "nav.json")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "nav.json").read_text())
    row = report["scenarios"]["forest"]["geometric"]
    assert row["episodes"] == 1 and 0.0 <= row["success_rate"] <= 1.0
    assert set(row) >= {"success_rate", "episodes", "time_to_goal_s", "path_ratio", "collisions", "stuck"}
    episode = report["episodes"][0]
    assert episode["time_s"] > 5.0 and episode["path_length_m"] > 0.5  # it really drove
    assert (out / "nav_forest.png").stat().st_size > 10_000
