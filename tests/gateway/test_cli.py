"""`wayfast goal|estop` as separate processes, straight over Zenoh to a robot-side node."""
import subprocess
import sys
from pathlib import Path

import pytest

from common.testing import endpoint
from gateway_helpers import FakeRobot, wait_until

REPO = Path(__file__).resolve().parents[2]


def wayfast(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture
def robot(listen):
    r = FakeRobot(listen)
    yield r
    r.close()


def test_goal_set_get_cancel(robot, zenoh_port):
    where = ["--connect", endpoint(zenoh_port)]
    done = wayfast("goal", "3.5", "-1.25", "--tolerance", "0.4", *where)
    assert done.returncode == 0, done.stderr
    assert "accepted" in done.stdout and "status=active" in done.stdout
    req = robot.requests[-1]
    assert (req.action, req.x, req.y, req.tolerance) == ("set", 3.5, -1.25, 0.4) and "(cli)" in req.client

    far = wayfast("goal", "5000", "0", *where)
    assert far.returncode == 1 and "rejected: goal outside" in far.stdout

    assert "status=active goal=(3.50, -1.25)" in wayfast("goal", "get", *where).stdout
    cancel = wayfast("goal", "cancel", *where)
    assert cancel.returncode == 0 and "status=canceled" in cancel.stdout
    assert [r.action for r in robot.requests] == ["set", "set", "get", "cancel"]


def test_goal_bad_input_and_no_robot(zenoh_port):
    bad = wayfast("goal", "north", "2", "--connect", endpoint(zenoh_port))
    assert bad.returncode == 2 and "expected X Y" in bad.stderr
    nobody = wayfast("goal", "1", "2", "--connect", endpoint(zenoh_port), "--timeout", "1")
    assert nobody.returncode == 1 and "nothing serves wayfast/wf1/goal" in nobody.stderr


def test_estop_and_release(robot, zenoh_port):
    where = ["--connect", endpoint(zenoh_port)]
    engaged = wayfast("estop", "--reason", "test", *where)
    assert engaged.returncode == 0, engaged.stderr
    assert wait_until(lambda: len(robot.estops) == 1)
    released = wayfast("estop", "--release", *where)
    assert released.returncode == 0, released.stderr
    assert wait_until(lambda: len(robot.estops) == 2)
    assert [e.engaged for e in robot.estops] == [True, False]
    assert robot.estops[0].reason == "test" and "(cli)" in robot.estops[0].source


def test_robot_option_addresses_another_robot(robot, zenoh_port):
    other = wayfast("goal", "1", "1", "--robot", "wf2", "--connect", endpoint(zenoh_port), "--timeout", "1")
    assert other.returncode == 1 and "wayfast/wf2/goal" in other.stderr
    assert robot.requests == []


def test_replay_command_republishes_a_recording(tmp_path, listen, zenoh_port):
    from common.codec import encode, encoding_for
    from common.config import ServiceSettings
    from common.messages import State
    from common.session import open_session
    from gateway_helpers import make_state
    from services.gateway.mcap_log import McapLog

    path = tmp_path / "in.mcap"
    log = McapLog(path)
    for i in range(30):
        msg = make_state(x=float(i))
        msg.header.seq = i + 1
        log.add("wayfast/wf1/state", encoding_for(State), encode(msg), 1_000_000_000 + i * 20_000_000)
    log.close()
    received = []
    session = open_session(ServiceSettings(zenoh=listen).zenoh)
    try:
        session.declare_subscriber("wayfast/**", lambda s: received.append((str(s.key_expr), str(s.encoding))))
        done = wayfast("replay", str(path), "--rate", "3", "--to-robot", "wf7", "--quiet", "--connect", endpoint(zenoh_port))
        assert done.returncode == 0, done.stderr
        assert "replayed 30 of 30" in done.stdout
        assert wait_until(lambda: len(received) == 30)
    finally:
        session.close()
    assert set(received) == {("wayfast/wf7/state", encoding_for(State))}
