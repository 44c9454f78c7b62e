"""`wayfast bench nav` end to end, one short episode: every service its own process, the sim in the loop."""
import json
import signal
import subprocess
import sys
import time

import psutil
import pytest

from common.testing import free_port
from deploy.launcher import profile_on_port

pytestmark = pytest.mark.slow


def _argv(tmp_path, methods: str, time_limit: float = 20) -> list[str]:
    profile = profile_on_port("sim", free_port(), tmp_path / "sim.yaml", perception={"model": "geometric"})
    return [sys.executable, "-m", "deploy.cli", "bench", "nav", "--profile", str(profile), "--scenarios", "forest",
            "--methods", methods, "--episodes", "1", "--time-limit", str(time_limit), "--out", str(tmp_path / "bench"),
            "--json", str(tmp_path / "nav.json")]


def _bench(tmp_path, methods: str) -> dict:
    proc = subprocess.run(_argv(tmp_path, methods), capture_output=True, text=True, timeout=600)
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


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_mission_stops_the_bench_and_its_whole_stack(tmp_path, sig):
    # Started as a shell starts a background job, with SIGINT ignored: the bench must still stop on it.
    background = ["sh", "-c", 'trap "" INT; exec "$@"', "sh"]
    proc = subprocess.Popen(background + _argv(tmp_path, "geometric", time_limit=120), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        sim_log = tmp_path / "bench" / "logs" / "sim.log"
        deadline = time.monotonic() + 180
        while "episode reset" not in (sim_log.read_text() if sim_log.exists() else ""):
            assert proc.poll() is None and time.monotonic() < deadline, "the mission never started"
            time.sleep(0.5)
        time.sleep(3.0)  # the robot is driving: the bench waits on the mission
        stack = psutil.Process(proc.pid).children(recursive=True)
        assert len(stack) >= 5
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 130, out[-2000:]
        assert "interrupted" in out
        time.sleep(0.2)
        assert not [p for p in stack if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in psutil.Process().children(recursive=True):
            p.kill()
