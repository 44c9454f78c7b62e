"""`python -m services.sim` and `wayfast sim/bench sim` as a user runs them."""
import json
import signal
import subprocess
import sys
import time

import pytest

from common import keys as K
from common.codec import decode
from common.config import ZenohSettings
from common.messages import Clock, EpisodeReply, EpisodeRequest
from common.node import query
from common.session import open_session
from common.testing import connect_zenoh, endpoint, free_port


def test_service_process_publishes_clock_answers_episodes_and_stops_on_sigterm(tmp_path):
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.sim", "robot=proc", f"zenoh.listen=[{endpoint(port)}]", "fast=true",
         "render=false", "scenario=urban", "seed=2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    session = None
    try:
        session = open_session(ZenohSettings(**connect_zenoh(port)))
        clocks = []
        sub = session.declare_subscriber("wayfast/proc/clock",
                                         lambda s: clocks.append(decode(s.payload.to_bytes(), Clock, str(s.encoding)).time))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (len(clocks) < 50):
            time.sleep(0.1)
        assert len(clocks) >= 50, "no clock from the sim process"
        assert clocks == sorted(clocks)
        reply = query(session, K.Keys("proc")(K.SIM_EPISODE), EpisodeRequest(action="status"), EpisodeReply)
        assert reply.ok and reply.scenario == "urban" and reply.seed == 2
        sub.undeclare()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if session is not None:
            session.close()


def test_snapshot_command_writes_pngs(tmp_path):
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "sim", "--scenario", "snowfield", "--seed", "3",
                          "--snapshot", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for name in ("topdown.png", "camera_rgb.png", "camera_depth.png", "camera_depth_mm.png", "camera_classes.png"):
        assert (tmp_path / name).stat().st_size > 1000, name


@pytest.mark.slow
def test_bench_writes_its_json(tmp_path):
    path = tmp_path / "sim.json"
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "sim", "--sim-seconds", "2", "--json", str(path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    result = json.loads(path.read_text())
    grounds = {"grass", "dirt", "snow", "mud", "sand", "tallgrass", "deepsnow", "crustedmud"}
    assert set(result["traction"]) == grounds | {"tree"}
    assert result["traction"]["grass"] > 0.9 and result["traction"]["snow"] < 0.4 and result["traction"]["tree"] < 0.1
    assert set(result["trapped"]) == set(result["slope"]) == grounds
    assert result["trapped"]["deepsnow"] and not any(trapped for g, trapped in result["trapped"].items() if g != "deepsnow")
    assert result["slope"]["grass"]["10"] > 0.9 and result["slope"]["snow"]["10"] < 0.05
    assert result["rtf"] > 0
