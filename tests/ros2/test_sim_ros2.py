"""The stack drives the sim as a ROS 2 robot (sim-ros2), every sensor and command crossing rmw_zenoh.

The sim publishes only ROS 2 topics and drives only from /cmd_vel (Twist); the stack reaches it only
through services/ros2. Checked from each side's diagnostics: the sim published nothing on our
sensor keys and took its commands the ROS 2 way, the bridge published our sensor keys.
"""
from __future__ import annotations

import math
import time

import pytest

from common import keys as K
from common.codec import decode
from common.config import ZenohSettings
from common.messages import Diagnostics, GoalReply, GoalRequest, State, TruthPose
from common.node import query
from common.ros2 import rmw
from common.session import open_session
from common.testing import connect_zenoh, free_port
from deploy.launcher import Launcher, profile_on_port
from deploy.mission import run_mission, wait_for_services

pytestmark = pytest.mark.slow
SERVICES = ["sim", "ros2", "estimator", "perception", "controller"]


class Diag:
    def __init__(self, session, keys):
        self.latest: dict[str, Diagnostics] = {}
        self._sub = session.declare_subscriber(keys.diagnostics("*"), self._on)

    def _on(self, sample):
        msg = decode(sample.payload.to_bytes(), Diagnostics, str(sample.encoding))
        self.latest[msg.service] = msg

    def counters(self, service: str) -> dict:
        return self.latest[service].counters if service in self.latest else {}


def start(tmp_path, clock: str = "sim", **sections):
    port = free_port()
    profile = profile_on_port("sim-ros2", port, tmp_path / "sim-ros2.yaml", perception={"model": "geometric"},
                              **sections)
    profile.write_text(profile.read_text().replace("clock: sim", f"clock: {clock}", 1))
    launcher = Launcher(str(profile), services=["router", *SERVICES], log_dir=tmp_path / "logs",
                        console=open(tmp_path / "console.log", "w"))
    launcher.start()
    session = open_session(ZenohSettings(**connect_zenoh(port)))
    keys = K.Keys("wf1")
    deadline, missing = time.monotonic() + 180, SERVICES
    while missing and time.monotonic() < deadline:
        launcher.poll()
        missing = wait_for_services(session, keys, SERVICES, timeout=2.0)
    return launcher, session, keys, missing


def tails(tmp_path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted((tmp_path / "logs").glob("*.log")))


def test_a_mission_through_ros2_reaches_its_goal(tmp_path):
    launcher, session, keys, missing = start(tmp_path, sim={"realtime_factor": 1.0})
    diag = Diag(session, keys)
    try:
        assert not missing, tails(tmp_path)
        # What `ros2 node list` and `ros2 topic list` show. The graph is a liveliness query: on a loaded
        # machine one 2 s query came back empty (make test from a clean clone), so ask until it answers,
        # as a graph cache would.
        wanted = {("NN", "sim_robot", None), ("NN", "wayfast_bridge", None), ("MP", None, "/gnss/fix"),
                  ("MS", None, "/gnss/fix"), ("MP", None, "/cmd_vel"), ("MS", None, "/cmd_vel")}
        deadline, seen = time.monotonic() + 30.0, set()
        while not wanted <= seen and time.monotonic() < deadline:
            for e in rmw.graph(session):
                seen |= {(e.kind, e.node, None), (e.kind, None, e.topic)}
        assert wanted <= seen, wanted - seen

        result = run_mission(session, keys, "forest", 3, "geometric", time_limit_s=90, goal=(6.0, 0.0),
                             progress=lambda line: None)
        assert result.success, (result, tails(tmp_path))
        time.sleep(1.5)  # a diagnostics period after the mission
        sim, bridge = diag.counters("sim"), diag.counters("ros2")
        assert not [k for k in sim if k.startswith("published/sensors/")], sim  # the sim used no key of ours
        assert sim.get("ros2/cmd_vel", 0) > 100, sim  # and drove from ROS 2 Twists
        for key in (K.GNSS, K.IMU, K.RGBD):
            assert bridge.get(f"published/{key}", 0) > 0, bridge
        # Only the camera's first frames, before its CameraInfo and /tf_static arrived, may be refused.
        refused = {k: n for k, n in bridge.items() if k.startswith("rejected/")}
        assert all(k.rsplit("/", 1)[1] in ("no_camera_info", "no_transform") and n <= 3 for k, n in refused.items()), (refused, tails(tmp_path))
    finally:
        session.close()
        launcher.stop()


def test_wall_clock_header_stamps_drive_the_stack(tmp_path):
    """As on hardware: the robot stamps headers with the wall clock, publishes no /clock, and every
    service runs on `clock: wall`. On open grass: the point is the clock, not the terrain (in the
    profile's mixed world the 3 m ahead of the start end in tall grass, which the geometric model
    reads as an obstacle)."""
    launcher, session, keys, missing = start(
        tmp_path, "wall", sim={"realtime_factor": 1.0, "scenario": "uniform:grass",
                               "ros2": {"enabled": True, "stamp": "wall"}},
        ros2={"follow_clock": False, "topics": {"joint_states": "/joint_states"}})
    poses: list[TruthPose] = []
    states: list[tuple[float, State]] = []
    subs = [session.declare_subscriber(keys(K.TRUTH_POSE), lambda s: poses.append(
                decode(s.payload.to_bytes(), TruthPose, str(s.encoding)))),
            session.declare_subscriber(keys.state, lambda s: states.append(
                (time.time(), decode(s.payload.to_bytes(), State, str(s.encoding)))))]
    try:
        assert not missing, tails(tmp_path)
        deadline = time.monotonic() + 60
        while not states and time.monotonic() < deadline:
            time.sleep(0.2)
        assert states, tails(tmp_path)
        received, state = states[-1]
        assert abs(received - state.stamp) < 0.5  # the state is stamped on the wall clock
        start_pose = poses[-1].pose
        goal = (start_pose.x + 3.0 * math.cos(start_pose.yaw), start_pose.y + 3.0 * math.sin(start_pose.yaw))
        start_distance = math.hypot(start_pose.x - goal[0], start_pose.y - goal[1])
        reply = query(session, keys.goal, GoalRequest(action="set", x=goal[0], y=goal[1]), GoalReply)
        assert reply.accepted, reply.reason
        # 30 s of the sim's own time (truth is stamped with it), however slowly a loaded machine runs it
        sim_start, deadline = poses[-1].stamp, time.monotonic() + 180
        while poses[-1].stamp - sim_start < 30.0 and time.monotonic() < deadline:
            p = poses[-1].pose
            if math.hypot(p.x - goal[0], p.y - goal[1]) < 1.5:
                break
            time.sleep(0.2)
        p = poses[-1].pose
        # driven toward the goal: the point is the wall-clock pipeline, which a loaded machine (a sim
        # slower than real time, so the robot seems to crawl) slows but does not break
        assert math.hypot(p.x - goal[0], p.y - goal[1]) < start_distance - 1.5, (p, goal, tails(tmp_path))
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
        launcher.stop()
