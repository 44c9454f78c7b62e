"""`wayfast bench faults`: the message faults it puts on the network, and a short run against the sim stack
(a killed estimator, a frozen camera: the robot stops within the staleness limit, then completes)."""
import argparse
import json
import time

import numpy as np
import pytest

from common import keys as K
from common.codec import decode
from common.config import ServiceSettings
from common.messages import Pose3, State
from common.node import Node
from common.testing import connect_zenoh, free_port, listen_zenoh
from deploy.bench_faults import FAULTS, Replayer, staleness_limits, stop_limit_ms


def test_every_fault_the_issue_names_has_a_mission():
    names = [f.name for f in FAULTS]
    assert len(names) == len(set(names)) == 19
    for service in ("perception", "estimator", "controller", "router", "gateway"):
        assert f"kill_{service}" in names
    for key in ("state", "traversability"):
        assert {f"{key}_duplicated", f"{key}_reordered", f"{key}_delayed"} <= set(names)
    limits = staleness_limits()
    kill_estimator = next(f for f in FAULTS if f.name == "kill_estimator")
    assert stop_limit_ms(kill_estimator, limits) == pytest.approx(1e3 * (limits["state"] + limits["control_period"]))
    assert stop_limit_ms(next(f for f in FAULTS if f.name == "kill_gateway"), limits) is None


@pytest.mark.parametrize("mode", ["duplicated", "reordered", "delayed"])
def test_copies_on_the_network_are_the_publishers_bytes_out_of_place(mode):
    port = free_port()
    publisher = Node("estimator", ServiceSettings(zenoh=listen_zenoh(port)))
    watcher = Node("watcher", ServiceSettings(zenoh=connect_zenoh(port)))
    seen: list[tuple[float, int, float]] = []  # (arrival, seq, stamp)
    watcher.session.declare_subscriber(watcher.keys(K.STATE), lambda s: seen.append(
        (time.monotonic(),) + (lambda m: (m.header.seq, m.header.stamp))(decode(s.payload.to_bytes(), State,
                                                                                 str(s.encoding)))))
    replayer = Replayer(watcher.session, watcher.keys(K.STATE), mode, delay_s=0.3)
    try:
        pub = publisher.publisher(K.STATE, State)
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:  # until the routes are up
            pub.put(State(pose=Pose3(), covariance=np.eye(6)), stamp=0.0)
            time.sleep(0.05)
        time.sleep(0.3)
        seen.clear()
        replayer.active = True
        for i in range(10):
            pub.put(State(pose=Pose3(x=float(i)), covariance=np.eye(6)), stamp=1.0 + 0.04 * i)
            time.sleep(0.04)
        time.sleep(0.6)
        seqs = [s for _, s, _ in seen]
        assert replayer.sent >= 9 and len(seqs) >= 19
        if mode == "duplicated":
            assert all(seqs.count(s) == 2 for s in set(seqs))
        elif mode == "reordered":
            assert any(b < a for a, b in zip(seqs, seqs[1:]))  # an older one after a newer
        else:
            first = {}
            for arrival, seq, _ in seen:
                first.setdefault(seq, arrival)
            late = [arrival - first[seq] for arrival, seq, _ in seen if arrival > first[seq]]
            assert len(late) >= 9 and min(late) > 0.25
    finally:
        replayer.close()
        watcher.close()
        publisher.close()


@pytest.mark.slow
def test_a_killed_estimator_and_a_frozen_camera_stop_the_robot_in_time(tmp_path):
    from deploy.bench_faults import run

    out = tmp_path / "faults.json"
    args = argparse.Namespace(profile="sim", scenario="uniform:grass", seed=0, model="geometric", rtf=1.0,
                              goal=(-2.0, 0.0), time_limit=60.0, only=["kill_estimator", "camera_frozen"],
                              out=str(tmp_path / "out"), json_path=str(out), overrides=[])
    assert run(args) == 0
    report = json.loads(out.read_text())
    assert report["missions"] == 2
    for name, r in report["faults"].items():
        assert r["injected"] and r["stop_ms"] is not None, (name, r)
        assert r["stopped_in_time"], (name, r)
        assert r["completed"] and not r["crashed"], (name, r)
    assert report["worst_stop_ms"] <= max(r["stop_limit_ms"] for r in report["faults"].values())
    # The frozen camera's map goes stale from the last map made before the fault, published after it.
    frozen, limits = report["faults"]["camera_frozen"], staleness_limits()
    assert frozen["map_latency_ms"] >= 0 and "map_latency_ms" not in report["faults"]["kill_estimator"]
    camera = next(f for f in FAULTS if f.name == "camera_frozen")
    assert frozen["stop_limit_ms"] == pytest.approx(stop_limit_ms(camera, limits) + frozen["map_latency_ms"], abs=0.2)
