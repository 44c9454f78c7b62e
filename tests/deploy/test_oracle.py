"""The benchmark's oracle: truth/map around the robot, relayed on `traversability` at a steady sim-time rate."""
import threading
import time

import numpy as np
import pytest

from common import keys as K
from common.config import ServiceSettings, ZenohSettings
from common.messages import Clock, Pose3, TraversabilityMap, TruthPose
from common.node import Node
from common.session import open_session
from common.testing import connect_zenoh, free_port, listen_zenoh
from deploy.oracle import MODEL_ID, OracleMap, window

RES = 0.1
ORIGIN = -4.95  # a 10 m world, [-5, 5] in x and y, cell centres from -4.95


def _truth() -> TraversabilityMap:
    mu = np.random.default_rng(0).random((100, 100)).astype(np.float32)
    return TraversabilityMap(kind="bev", mu=mu, origin_x=ORIGIN, origin_y=ORIGIN, resolution=RES, model_id="truth")


def _robot(x: float, y: float, stamp: float = 0.0) -> TruthPose:
    robot = TruthPose(pose=Pose3(x=x, y=y))
    robot.header.stamp = stamp
    return robot


def test_window_is_the_truth_around_the_robot():
    truth = _truth()
    m = window(truth, _robot(1.02, -1.98, stamp=3.0), size_m=2.0)
    assert m.kind == "bev" and m.model_id == MODEL_ID and m.resolution == RES
    assert np.array_equal(m.mu, truth.mu[20:41, 50:71])  # 10 cells each side of cell (row 30, col 60)
    assert m.origin_x == pytest.approx(ORIGIN + 50 * RES) and m.origin_y == pytest.approx(ORIGIN + 20 * RES)
    assert m.source_stamp == 3.0 and (m.pose.x, m.pose.y) == (1.02, -1.98)


def test_window_is_clipped_at_the_edge_and_none_off_the_world():
    truth = _truth()
    corner = window(truth, _robot(-4.9, 4.9), size_m=2.0)
    assert corner.mu.shape == (11, 11) and np.array_equal(corner.mu, truth.mu[89:, :11])
    assert corner.origin_x == pytest.approx(ORIGIN) and corner.origin_y == pytest.approx(ORIGIN + 89 * RES)
    assert window(truth, _robot(20.0, 0.0), size_m=2.0) is None


def test_relay_publishes_fresh_maps_at_its_sim_rate_only_while_open():
    port = free_port()
    sim = Node("sim", ServiceSettings(robot="t1", zenoh=listen_zenoh(port)))
    session = open_session(ZenohSettings(**connect_zenoh(port)))
    maps: list[tuple[TraversabilityMap, float]] = []  # (map, sim time when it arrived)
    sim_time = [0.0]
    sim.subscribe(K.TRAVERSABILITY, TraversabilityMap, lambda m: maps.append((m, sim_time[0])))
    clock = sim.publisher(K.CLOCK, Clock)
    stop = threading.Event()

    def tick():  # the sim's clock at real time, 100 Hz
        while not stop.wait(0.01):
            sim_time[0] += 0.01
            clock.put(Clock(time=sim_time[0]), stamp=sim_time[0])

    ticker = threading.Thread(target=tick, daemon=True)
    ticker.start()
    relay = OracleMap(session, ServiceSettings(robot="t1", clock="sim", zenoh=connect_zenoh(port)), period_s=0.1,
                      window_m=2.0)
    try:
        time.sleep(1.0)
        assert not maps, "no map before the truth arrives"
        sim.publisher(K.TRUTH_POSE, TruthPose).put(_robot(1.02, -1.98), stamp=sim_time[0])
        sim.publisher(K.TRUTH_MAP, TraversabilityMap).put(_truth(), stamp=sim_time[0])
        time.sleep(1.5)
        relay.close()
        got = len(maps)
        time.sleep(0.5)
        assert len(maps) == got, "maps after close"
    finally:
        relay.close()
        stop.set()
        ticker.join()
        session.close()
        sim.close()
    assert got >= 8  # 10 Hz of sim time for about 1.5 s, with slack for a loaded machine
    stamps = np.array([m.header.stamp for m, _ in maps])
    assert np.all(np.diff(stamps) > 0.05)  # a steady rate, no bursts
    assert all(arrived - m.header.stamp < 0.25 for m, arrived in maps)  # stamped when sent: well inside stale_after_s
    m = maps[-1][0]
    assert m.model_id == MODEL_ID and m.kind == "bev" and np.array_equal(m.mu, _truth().mu[20:41, 50:71])
