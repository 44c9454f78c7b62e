"""The sim service over real Zenoh on loopback: rates in sim time, episodes, stale commands."""
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
import zenoh

from common import keys as K
from common.codec import decode, encode, encoding_for
from common.config import ZenohSettings
from common.messages import (Clock, CmdVel, EpisodeReply, EpisodeRequest, GnssFix, Imu, Pose3, RgbdFrame, SimFault,
                             SimFaultReply, TraversabilityMap, TruthPose, TruthTerrain, TruthTraction, WheelSpeeds)
from common.node import Node, QueryError, query
from common.session import open_session
from common.testing import connect_zenoh, free_port, listen_zenoh
from services.sim.node import SimService
from services.sim.settings import SimSettings

ROBOT = "simtest"


@pytest.fixture
def sim():
    started = []

    def start(**overrides):
        port = free_port()
        settings = SimSettings(robot=ROBOT, zenoh=listen_zenoh(port), **overrides)
        node = Node("sim", settings)
        service = SimService(node)
        client = open_session(ZenohSettings(**connect_zenoh(port)))
        started.append((node, client))
        assert service.ready.wait(30), "the sim did not start"
        return service, client

    yield start
    for node, client in started:
        node.close()
        client.close()


class Recorder:
    """Stamps of every message on a few keys, decoded as their schema."""

    def __init__(self, session, classes: dict[str, type]):
        self.stamps = defaultdict(list)
        self.last = {}
        self._subs = []
        keys = K.Keys(ROBOT)
        for rel, cls in classes.items():
            self._subs.append(session.declare_subscriber(keys(rel), self._handler(rel, cls)))

    def _handler(self, rel, cls):
        def on_sample(sample):
            msg = decode(sample.payload.to_bytes(), cls, str(sample.encoding))
            self.stamps[rel].append(msg.header.stamp)
            self.last[rel] = msg
        return on_sample

    def close(self):
        for s in self._subs:
            s.undeclare()


def wait_for(predicate, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_sensor_rates_in_sim_time(sim):
    service, client = sim(fast=True, clock="sim", scenario="snowfield", seed=1)
    s = service.settings
    rec = Recorder(client, {K.CLOCK: Clock, K.IMU: Imu, K.GNSS: GnssFix, K.RGBD: RgbdFrame, K.WHEELS: WheelSpeeds,
                            K.TRUTH_POSE: TruthPose, K.TRUTH_TRACTION: TruthTraction})
    try:
        t0 = max(service.world.time, 0.0) + 0.5
        t1 = t0 + 2.0
        assert wait_for(lambda: rec.stamps[K.CLOCK] and rec.stamps[K.CLOCK][-1] > t1 + 0.2, timeout=60)
        expected = {K.CLOCK: s.clock_hz, K.IMU: s.imu_hz, K.GNSS: s.gnss_hz, K.RGBD: s.rgbd_hz, K.WHEELS: s.wheels_hz,
                    K.TRUTH_POSE: s.truth_hz, K.TRUTH_TRACTION: s.truth_hz}
        for rel, hz in expected.items():
            stamps = np.array(rec.stamps[rel])
            rate = ((stamps >= t0) & (stamps < t1)).sum() / (t1 - t0)
            assert rate == pytest.approx(hz, rel=0.1), rel
        frame = rec.last[K.RGBD]
        assert frame.rgb.shape == (240, 424, 3) and frame.camera.width == 424
    finally:
        rec.close()


def test_episode_reset_through_the_queryable(sim):
    service, client = sim(fast=True, render=False, scenario="mixed", seed=0)
    keys = K.Keys(ROBOT)
    rec = Recorder(client, {K.TRUTH_POSE: TruthPose, K.TRUTH_MAP: TraversabilityMap})
    try:
        status = query(client, keys(K.SIM_EPISODE), EpisodeRequest(action="status"), EpisodeReply)
        assert status.ok and status.scenario == "mixed" and status.world_size >= 40
        start = Pose3(x=1.0, y=2.0, yaw=0.5)
        reply = query(client, keys(K.SIM_EPISODE),
                      EpisodeRequest(action="reset", scenario="uniform:sand", seed=4, start=start, goal_x=10.0, goal_y=-3.0),
                      EpisodeReply, timeout=30)
        assert reply.ok, reply.error
        assert reply.scenario == "uniform:sand" and reply.seed == 4
        assert reply.goal_x == 10.0 and reply.goal_y == -3.0 and reply.collisions == 0 and not reply.stuck
        assert reply.sim_time < 0.1
        assert wait_for(lambda: K.TRUTH_POSE in rec.last and rec.stamps[K.TRUTH_POSE][-1] < 5.0
                        and abs(rec.last[K.TRUTH_POSE].pose.x - 1.0) < 0.05)
        pose = rec.last[K.TRUTH_POSE].pose
        assert pose.y == pytest.approx(2.0, abs=0.05) and pose.yaw == pytest.approx(0.5, abs=0.02)
        assert wait_for(lambda: K.TRUTH_MAP in rec.last and np.allclose(rec.last[K.TRUTH_MAP].mu, rec.last[K.TRUTH_MAP].mu[0, 0]))
        assert rec.last[K.TRUTH_MAP].kind == "bev"
        bad = query(client, keys(K.SIM_EPISODE), EpisodeRequest(action="reset", scenario="moon"), EpisodeReply, timeout=30)
        assert not bad.ok and "unknown scenario" in bad.error
        outside = query(client, keys(K.SIM_EPISODE), EpisodeRequest(action="reset", start=Pose3(x=500.0)),
                        EpisodeReply, timeout=30)
        assert not outside.ok and "outside" in outside.error
    finally:
        rec.close()


def test_an_episode_runs_at_the_pace_its_request_names(sim):
    service, client = sim(render=False, scenario="uniform:grass", realtime_factor=1.0)
    keys = K.Keys(ROBOT)

    def pace(realtime_factor):
        reply = query(client, keys(K.SIM_EPISODE), EpisodeRequest(action="reset", realtime_factor=realtime_factor),
                      EpisodeReply, timeout=30)
        assert reply.ok, reply.error
        time.sleep(0.3)  # pacing restarts at the reset
        sim0, wall0 = service.world.time, time.monotonic()
        time.sleep(1.5)
        return reply.realtime_factor, (service.world.time - sim0) / (time.monotonic() - wall0)

    asked, fast = pace(4.0)
    assert asked == 4.0
    configured, normal = pace(None)  # an episode that names no pace runs at the configured one
    assert configured == 1.0
    assert normal == pytest.approx(1.0, rel=0.3) and fast > 2.0 * normal, (fast, normal)
    with pytest.raises(ValueError):
        EpisodeRequest(action="reset", realtime_factor=0.0)


def test_stale_command_stops_the_robot(sim):
    service, client = sim(render=False, scenario="uniform:grass", realtime_factor=1.0)
    keys = K.Keys(ROBOT)
    rec = Recorder(client, {K.TRUTH_POSE: TruthPose, K.TRUTH_TRACTION: TruthTraction})
    pub = client.declare_publisher(keys(K.CMD_VEL), encoding=zenoh.Encoding(encoding_for(CmdVel)))
    try:
        driving = threading.Event()
        driving.set()

        def drive():
            while driving.is_set():
                pub.put(encode(CmdVel(v=0.8, omega=0.0)))
                time.sleep(0.05)

        t = threading.Thread(target=drive, daemon=True)
        t.start()
        assert wait_for(lambda: K.TRUTH_POSE in rec.last and rec.last[K.TRUTH_POSE].v > 0.7, timeout=10)
        assert rec.last[K.TRUTH_TRACTION].commanded_v == pytest.approx(0.8)
        driving.clear()
        t.join()
        stop_at = service.world.time
        assert wait_for(lambda: rec.stamps[K.TRUTH_POSE][-1] > stop_at + service.settings.cmd_timeout + 1.0, timeout=10)
        assert abs(rec.last[K.TRUTH_POSE].v) < 0.05
        assert rec.last[K.TRUTH_TRACTION].commanded_v == 0.0
        # garbage on cmd_vel is counted and never moves the robot
        pub.put(b"\x00garbage")
        assert wait_for(lambda: service.node.stats.counters.get(f"rejected/{K.CMD_VEL}", 0) >= 1, timeout=5)
    finally:
        pub.undeclare()
        rec.close()


def test_faults_through_the_queryable_reach_what_the_sim_publishes(sim):
    service, client = sim(render=False, scenario="uniform:grass", realtime_factor=2.0)
    keys = K.Keys(ROBOT)
    rec = Recorder(client, {K.GNSS: GnssFix, K.CLOCK: Clock, K.TRUTH_POSE: TruthPose})
    try:
        assert wait_for(lambda: rec.stamps[K.GNSS] and rec.stamps[K.CLOCK])
        reply = query(client, keys(K.SIM_FAULT), SimFault(kind="gnss_loss", duration_s=2.0), SimFaultReply)
        assert reply.ok and reply.active == ["gnss_loss"]
        t0 = rec.stamps[K.CLOCK][-1]
        assert wait_for(lambda: rec.stamps[K.CLOCK][-1] > t0 + 1.5)
        assert not [t for t in rec.stamps[K.GNSS] if t0 + 0.3 < t < t0 + 1.5]  # lost
        assert wait_for(lambda: rec.stamps[K.GNSS][-1] > t0 + 2.5)  # and back

        before = rec.stamps[K.CLOCK][-1]
        step = query(client, keys(K.SIM_FAULT), SimFault(kind="clock_back", magnitude=2.0), SimFaultReply)
        assert step.ok and step.clock_offset == -2.0
        n = len(rec.stamps[K.CLOCK])
        assert wait_for(lambda: len(rec.stamps[K.CLOCK]) > n + 5)
        after = rec.stamps[K.CLOCK][n + 5]
        assert before - 2.0 < after < before  # every stamp stepped back, the clock's too
        assert rec.stamps[K.TRUTH_POSE][-1] < before

        with pytest.raises(QueryError):  # a kind the schema does not know: refused at decoding
            query(client, keys(K.SIM_FAULT), SimFault.model_construct(kind="meteor", duration_s=1.0,
                                                                        magnitude=None), SimFaultReply)
    finally:
        rec.close()


def test_truth_and_the_episode_say_when_the_robot_is_trapped(sim):
    """Driven into deep snow, the robot high-centres: truth/terrain carries its sinkage and `trapped`,
    and the episode's status keeps that it was trapped."""
    service, client = sim(fast=True, render=False, scenario="uniform:deepsnow", seed=0)
    keys = K.Keys(ROBOT)
    rec = Recorder(client, {K.TRUTH_TERRAIN: TruthTerrain})
    pub = client.declare_publisher(keys(K.CMD_VEL), encoding=zenoh.Encoding(encoding_for(CmdVel)))
    try:
        assert wait_for(lambda: K.TRUTH_TERRAIN in rec.last)
        first = rec.last[K.TRUTH_TERRAIN]
        assert first.terrain == "deepsnow" and not first.trapped
        assert not query(client, keys(K.SIM_EPISODE), EpisodeRequest(action="status"), EpisodeReply).trapped

        def trapped():
            pub.put(encode(CmdVel(v=1.0, omega=0.0)))
            return rec.last[K.TRUTH_TERRAIN].trapped
        assert wait_for(trapped, timeout=20)
        assert rec.last[K.TRUTH_TERRAIN].sinkage > 0.06
        assert query(client, keys(K.SIM_EPISODE), EpisodeRequest(action="status"), EpisodeReply).trapped
    finally:
        pub.undeclare()
        rec.close()
