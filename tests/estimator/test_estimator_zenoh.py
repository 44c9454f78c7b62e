"""The estimator node over real Zenoh on loopback: bad inputs are rejected and counted, state never NaN."""
import math
import os
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from common import keys as K
from common.codec import encode, encoding_for
from common.config import ServiceSettings
from common.messages import CmdVel, Diagnostics, GnssFix, Imu, State
from common.node import Node
from common.testing import connect_zenoh, free_port, listen_zenoh
from services.estimator.nmhe import Solution
from services.estimator.node import EstimatorApp
from services.estimator.settings import EstimatorSettings
from services.estimator.synthetic import Patch, drive

from estimator_helpers import publish_streams

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class StateRecorder:
    def __init__(self, node: Node):
        self.states: list[State] = []
        self.diagnostics: list[Diagnostics] = []
        self._lock = threading.Lock()
        node.subscribe(K.STATE, State, self._on_state)
        node.subscribe(K.diagnostics("estimator"), Diagnostics, self._on_diag)

    def _on_state(self, msg):
        with self._lock:
            self.states.append(msg)

    def _on_diag(self, msg):
        with self._lock:
            self.diagnostics.append(msg)

    def all_finite(self):
        for s in self.states:
            p = s.pose
            if not np.isfinite([p.x, p.y, p.yaw, p.roll, p.pitch, s.mu, s.nu, s.v, s.compass_offset]).all():
                return False
            if not np.isfinite(s.covariance).all():
                return False
        return True


def feeder_node(port):
    node = Node("feeder", ServiceSettings(zenoh=connect_zenoh(port)))
    pubs = {"cmd": node.publisher(K.CMD_VEL, CmdVel), "imu": node.publisher(K.IMU, Imu),
            "gnss": node.publisher(K.GNSS, GnssFix)}
    return node, pubs


def wait_for(predicate, timeout):
    end = time.time() + timeout
    while time.time() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def nan_payload(msg: Imu) -> bytes:
    """A wire payload whose roll is NaN: the codec must refuse it (a message object cannot hold NaN)."""
    msg.roll = 0.123456789
    raw = encode(msg)
    marker = struct.pack(">d", 0.123456789)
    assert marker in raw
    return raw.replace(marker, struct.pack(">d", math.nan))


def test_bad_inputs_are_counted_and_state_stays_finite():
    port = free_port()
    est_node = Node("estimator", EstimatorSettings(zenoh=listen_zenoh(port)))
    app = EstimatorApp(est_node)
    feeder, pubs = feeder_node(port)
    try:
        recorder = StateRecorder(feeder)
        assert wait_for(lambda: len(recorder.states) > 5, 5.0), "no state before any input"
        assert {s.status for s in recorder.states} == {"initializing"}
        streams = drive(6.0, [Patch(0.0, 0.7, 0.8)], dtheta=0.3, seed=7)
        imu_key, gnss_key = est_node.keys(K.IMU), est_node.keys(K.GNSS)
        sent = {"nan": 0, "dup": 0, "ooo": 0, "schema": 0}

        def inject(t, kind, msg):
            step = round(t * 100)
            if kind == "imu" and step % 50 == 7:
                feeder.session.put(imu_key, nan_payload(msg.model_copy(deep=True)),
                                   encoding=zenoh.Encoding(encoding_for(Imu)))
                sent["nan"] += 1
            if kind == "imu" and step % 50 == 21:
                sent["dup"] += 1
                return [("imu", msg.model_copy(deep=True), msg.header.stamp)]  # same stamp again
            if kind == "gnss" and step % 100 == 50:
                sent["ooo"] += 1
                return [("gnss", msg.model_copy(deep=True), msg.header.stamp - 0.35)]  # older than the last fix
            if kind == "gnss" and step % 100 == 70:
                feeder.session.put(gnss_key, encode(CmdVel(v=1.0, omega=0.0)),
                                   encoding=zenoh.Encoding(encoding_for(CmdVel)))
                sent["schema"] += 1
            return None

        publish_streams(pubs, streams, time.time() + 0.2, until_s=4.0, on_event=inject)

        # A solver that starts failing: the node holds the estimate, reports degraded, never NaN.
        problem = app.core.horizon.problem
        real_solve = problem.solve

        # The estimate as each failing solve begins. A good solve still in flight at the swap may land
        # during the first one, so the estimate is held from the second on.
        held_mu = []

        def failing_solve(window, w0, solver="gn"):
            held_mu.append(app.core.horizon.estimate.m[0])
            sol = real_solve(window, w0, solver)
            return Solution(states=np.full_like(sol.states, np.nan), m=np.full(3, np.nan), cost=math.inf,
                            iterations=sol.iterations, success=False, solve_ms=sol.solve_ms,
                            covariance=np.full((6, 6), np.nan), marginal_var=sol.marginal_var)

        problem.solve = failing_solve
        t_restart = time.time()
        tail = drive(2.0, [Patch(0.0, 0.7, 0.8)], dtheta=0.3, seed=8, start=streams.truth_at(4.0)[0])
        publish_streams(pubs, tail, t_restart - 0.0)

        def latest_diag():
            return recorder.diagnostics[-1] if recorder.diagnostics else None

        assert wait_for(lambda: latest_diag() is not None and latest_diag().status == "degraded"
                        and latest_diag().counters.get("nmhe/failed", 0) > 0 and len(held_mu) >= 3, 3.0)
        diag = latest_diag()
        counters = diag.counters
        assert counters.get("rejected/sensors/imu", 0) == sent["nan"] + sent["dup"] and sent["nan"] >= 5
        assert counters.get("rejected/sensors/gnss", 0) == sent["ooo"] + sent["schema"] and sent["ooo"] >= 2
        assert "nmhe" in diag.detail["estimator"]
        # the solve time against its budget, one node period of the window (the operator's page and `wayfast status`)
        assert diag.detail["latency_targets_ms"] == {"nmhe/solve": 1e3 / app.core.settings.nmhe.rate_hz}
        assert any("nmhe/solve" in d.latencies_ms for d in recorder.diagnostics)
        assert app.core.horizon.estimate.m[0] == held_mu[1] and set(held_mu[1:]) == {held_mu[1]}, held_mu
        assert recorder.all_finite()
        statuses = [s.status for s in recorder.states]
        assert "ok" in statuses and statuses[-1] == "degraded"
        mu_ok = [s.mu for s in recorder.states if s.status == "ok"]
        assert abs(np.median(mu_ok[-50:]) - 0.7) < 0.1
    finally:
        feeder.close()
        app_close = getattr(app, "close", None)
        if app_close:
            app_close()
        est_node.close()


@pytest.mark.slow
def test_node_end_to_end_as_a_process():
    """`python -m services.estimator` fed synthetic sensor streams over Zenoh publishes a good state."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.estimator", "zenoh.mode=peer", f'zenoh.listen=["tcp/127.0.0.1:{port}"]'],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    feeder = None
    try:
        time.sleep(0.5)
        feeder, pubs = feeder_node(port)
        recorder = StateRecorder(feeder)
        assert wait_for(lambda: len(recorder.states) > 10, 20.0), "estimator process published no state"
        patches = [Patch(0.0, 0.9, 0.85), Patch(5.0, 0.45, 0.6)]
        streams = drive(9.0, patches, dtheta=-1.2, seed=9)
        t0 = time.time() + 0.2
        n_before = len(recorder.states)
        publish_streams(pubs, streams, t0)
        time.sleep(0.3)
        states = recorder.states[n_before:]
        stamps = np.array([s.header.stamp for s in states])
        # the state rate: 50 Hz nominal; a loaded 2-core CI box may drop some, not most
        assert len(states) / (stamps[-1] - stamps[0]) > 35.0
        assert recorder.all_finite()
        late = [s for s in states if s.header.stamp > t0 + 7.0 and s.header.stamp < t0 + 9.0]
        assert late and {s.status for s in late} == {"ok"}
        assert abs(np.median([s.mu for s in late]) - 0.45) < 0.1
        assert abs(np.median([s.compass_offset for s in late]) + 1.2) < 0.05
        truth = streams.truth_at(8.5)[0]
        final = min(late, key=lambda s: abs(s.header.stamp - (t0 + 8.5)))
        assert math.hypot(final.pose.x - truth[0], final.pose.y - truth[1]) < 0.2
    finally:
        if feeder is not None:
            feeder.close()
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        assert proc.returncode == 0, out[-3000:]


def test_state_keeps_flowing_when_the_sim_clock_goes_back():
    """A sim episode reset sends the clock back: the state is still published, stamped in the new time."""
    from common.messages import Clock

    port = free_port()
    est_node = Node("estimator", EstimatorSettings(zenoh=listen_zenoh(port), clock="sim"))
    EstimatorApp(est_node)
    feeder = Node("feeder", ServiceSettings(zenoh=connect_zenoh(port)))
    try:
        clock = feeder.publisher(K.CLOCK, Clock)
        recorder = StateRecorder(feeder)
        time.sleep(0.5)

        def run_clock(t_from, seconds):
            for k in range(int(seconds * 100)):
                t = t_from + 0.01 * k
                clock.put(Clock(time=t), stamp=t)
                time.sleep(0.01)

        run_clock(10.0, 1.5)
        assert wait_for(lambda: len(recorder.states) > 20, 2.0)
        run_clock(0.5, 1.5)
        late = [s.header.stamp for s in recorder.states if s.header.stamp < 5.0]
        assert len(late) > 20, "no state after the clock went back"
        assert max(late) > 1.5
    finally:
        feeder.close()
        est_node.close()
