"""The wire contract over real Zenoh sessions on loopback: two processes, the node base."""
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from hypothesis import Phase, find, settings

from common import keys as K
from common import messages as m
from common.codec import decode, encode, encoding_for
from common.config import ServiceSettings, ZenohSettings
from common.node import Node, QueryError
from common.session import open_session
from common.testing import connect_zenoh, free_port, listen_zenoh
from tests.common.message_examples import STRATEGIES, assert_same


def test_two_processes_exchange_every_message_type():
    # One example per type, drawn before the peer starts (shrinking them takes long on a loaded machine).
    quick = settings(database=None, derandomize=True, phases=[Phase.generate])
    examples = {cls: find(strategy, lambda x: True, settings=quick) for cls, strategy in STRATEGIES.items()}
    port = free_port()
    session = open_session(ZenohSettings(**listen_zenoh(port)))
    inbox: "queue.Queue[zenoh.Sample]" = queue.Queue()
    sub = session.declare_subscriber("wayfast/test/out/*", lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes(), str(s.encoding))))
    peer = subprocess.Popen([sys.executable, "-m", "tests.common.echo_peer", str(port)])
    try:
        key, _, _ = inbox.get(timeout=30)
        assert key.endswith("ready")
        time.sleep(0.3)
        sent = {}
        for cls, msg in examples.items():
            sent[cls.__name__] = msg
            session.put(f"wayfast/test/in/{cls.__name__}", encode(msg), encoding=zenoh.Encoding(encoding_for(cls)),
                        congestion_control=zenoh.CongestionControl.BLOCK)  # the default drops under load
        session.put("wayfast/test/in/garbage", b"\x00\x01", encoding=zenoh.Encoding(encoding_for(m.State)),
                    congestion_control=zenoh.CongestionControl.BLOCK)
        got = {}
        while len(got) < len(sent) + 1:
            key, payload, encoding = inbox.get(timeout=30)
            got[key.rsplit("/", 1)[-1]] = (payload, encoding)
        assert got["garbage"][0].startswith(b"rejected")
        for name, msg in sent.items():
            payload, encoding = got[name]
            assert encoding == encoding_for(type(msg))
            assert_same(decode(payload, type(msg), encoding), msg)
    finally:
        session.put("wayfast/test/in/quit", b"")
        peer.wait(timeout=20)
        sub.undeclare()
        session.close()
    assert peer.returncode == 0


@pytest.fixture
def two_nodes():
    port = free_port()
    a = Node("alpha", ServiceSettings(robot="t1", zenoh=listen_zenoh(port), diagnostics_period_s=0.3))
    b = Node("beta", ServiceSettings(robot="t1", zenoh=connect_zenoh(port), diagnostics_period_s=0.3))
    time.sleep(0.5)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def _wait(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_bad_payloads_are_counted_and_never_reach_the_callback(two_nodes):
    a, b = two_nodes
    got = []
    b.subscribe(K.CMD_VEL, m.CmdVel, got.append)
    time.sleep(0.3)
    key = a.keys(K.CMD_VEL)
    a.session.put(key, b"garbage", encoding=zenoh.Encoding(encoding_for(m.CmdVel)))
    a.session.put(key, encode(m.State(pose=m.Pose3(), covariance=np.eye(6))), encoding=zenoh.Encoding(encoding_for(m.State)))
    a.session.put(key, encode(m.CmdVel(v=1.0, omega=0.0))[:-3], encoding=zenoh.Encoding(encoding_for(m.CmdVel)))
    a.session.put(key, b"\x82", encoding=zenoh.Encoding("text/plain"))
    pub = a.publisher(K.CMD_VEL, m.CmdVel)
    time.sleep(0.3)
    pub.put(m.CmdVel(v=0.5, omega=0.1))
    assert _wait(lambda: len(got) == 1)
    assert got[0].v == 0.5 and got[0].header.seq == 1 and got[0].header.frame_id == "alpha"
    assert _wait(lambda: b.stats.counters.get("rejected/cmd_vel") == 4)


def test_failing_callback_is_counted_and_the_node_keeps_serving(two_nodes):
    a, b = two_nodes
    seen = []

    def explode(msg):
        seen.append(msg)
        raise RuntimeError("algorithm bug")

    b.subscribe(K.ESTOP, m.Estop, explode)
    latest = b.latest(K.STATE, m.State)
    time.sleep(0.3)
    a.publisher(K.ESTOP, m.Estop).put(m.Estop(engaged=True))
    pub = a.publisher(K.STATE, m.State)
    time.sleep(0.3)
    for x in (1.0, 2.0, 3.0):
        pub.put(m.State(pose=m.Pose3(x=x), covariance=np.eye(6)))
    assert _wait(lambda: latest.get() is not None and latest.get().pose.x == 3.0)
    assert latest.take(0.1).pose.x == 3.0 and latest.take(0.05) is None  # only the newest, once
    assert latest.age() < 5.0
    assert _wait(lambda: b.stats.counters.get("errors/estop") == 1)


def test_queryable_replies_and_rejects(two_nodes):
    a, b = two_nodes
    b.queryable(K.GOAL, m.GoalRequest, lambda r: m.GoalReply(accepted=r.x is not None, reason="ok"))
    time.sleep(0.3)
    reply = a.query(K.GOAL, m.GoalRequest(action="set", x=1.0, y=2.0), m.GoalReply)
    assert reply.accepted
    with pytest.raises(QueryError, match="rejected"):
        a.query(K.GOAL, m.CmdVel(v=0.0, omega=0.0), m.GoalReply, timeout=3)
    with pytest.raises(QueryError, match="no reply"):
        a.query("nobody/home", m.GoalRequest(action="get"), m.GoalReply, timeout=0.5)


def test_diagnostics_and_liveliness(two_nodes):
    a, b = two_nodes
    diags = []
    a.subscribe(K.diagnostics("beta"), m.Diagnostics, diags.append)
    b.stats.count("rejected/x", 3)
    assert _wait(lambda: any(d.counters.get("rejected/x") == 3 for d in diags))
    alive = [str(r.ok.key_expr) for r in a.session.liveliness().get(a.keys.health("*"), timeout=2) if r.ok]
    assert "wayfast/t1/health/beta" in alive and "wayfast/t1/health/alpha" in alive
    gone = threading.Event()

    def on_token(sample):
        if sample.kind == zenoh.SampleKind.DELETE and str(sample.key_expr).endswith("beta"):
            gone.set()

    sub = a.session.liveliness().declare_subscriber(a.keys.health("*"), on_token)
    b.close()
    assert gone.wait(5)
    sub.undeclare()


BUILDING_SERVICE = """
import pathlib, sys, time
from common.config import ServiceSettings
from common.node import run_service
from common.testing import listen_zenoh

port, gate = int(sys.argv[1]), pathlib.Path(sys.argv[2])

def build(node):  # as a controller compiling its kernel or perception loading its models: until told
    while not gate.exists():
        time.sleep(0.05)

run_service("probe", ServiceSettings(robot="t1", zenoh=listen_zenoh(port), diagnostics_period_s=0.2), build)
"""


def test_a_service_is_up_on_the_network_only_once_it_is_built(tmp_path):
    port, gate = free_port(), tmp_path / "built"
    proc = subprocess.Popen([sys.executable, "-c", BUILDING_SERVICE, str(port), str(gate)])
    watcher = Node("watcher", ServiceSettings(robot="t1", zenoh=connect_zenoh(port)))

    def alive() -> list[str]:
        return [str(r.ok.key_expr) for r in watcher.session.liveliness().get(watcher.keys.health("probe"), timeout=1.0)
                if r.ok]
    try:
        diags = []
        watcher.subscribe(K.diagnostics("probe"), m.Diagnostics, diags.append)
        assert _wait(lambda: diags, timeout=30)  # its session is on the network, its build still running
        assert alive() == []
        gate.touch()
        assert _wait(lambda: alive() == ["wayfast/t1/health/probe"], timeout=10)
        proc.terminate()
        assert proc.wait(timeout=20) == 0
        assert _wait(lambda: alive() == [], timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        watcher.close()


def test_status_transitions_are_logged_once_each(two_nodes, caplog):
    _, b = two_nodes
    with caplog.at_level("INFO", logger="wayfast.beta"):
        for _ in range(3):
            b.set_status("degraded", reason="map stale")
        b.set_status("ok", reason="tracking")
        b.set_status("ok", reason="tracking")
    lines = [r.getMessage() for r in caplog.records if r.name == "wayfast.beta"]
    assert lines == ["status ok -> degraded {'reason': 'map stale'}", "status degraded -> ok {'reason': 'tracking'}"]
    assert [r.levelname for r in caplog.records if r.name == "wayfast.beta"] == ["WARNING", "INFO"]


def test_timers_run_and_stop_cleanly(two_nodes):
    a, _ = two_nodes
    ticks = []
    a.every(0.02, lambda: ticks.append(time.monotonic()), name="tick")
    time.sleep(0.5)
    a.close()
    n = len(ticks)
    assert 10 <= n <= 30
    time.sleep(0.1)
    assert len(ticks) == n
    assert not [t for t in threading.enumerate() if t.name.startswith("alpha:")]


def test_timers_on_the_sim_clock_survive_a_reset_to_an_earlier_time():
    port = free_port()
    sim = Node("simclock", ServiceSettings(robot="t2", zenoh=listen_zenoh(port)))
    svc = Node("svc", ServiceSettings(robot="t2", clock="sim", zenoh=connect_zenoh(port)))
    ticks = []
    try:
        svc.every(0.1, lambda: ticks.append(svc.clock.now()), name="tick")
        clock = sim.publisher(K.CLOCK, m.Clock)
        time.sleep(0.5)

        def run(t0, seconds):
            t = t0
            while t < t0 + seconds:
                clock.put(m.Clock(time=t), stamp=t)
                t += 0.01
                time.sleep(0.002)

        run(100.0, 2.0)
        before = len(ticks)
        assert before >= 5
        run(0.0, 2.0)  # the sim was reset: time starts again from 0
        after = [t for t in ticks[before:] if t < 50]
        assert len(after) >= 5, ticks[before:]
    finally:
        svc.close()
        sim.close()


def test_a_restarted_publisher_of_frames_leaves_no_shared_memory_behind_in_its_subscriber():
    """Zenoh's shared-memory transport is off by default: a subscriber of frame-sized samples from a peer
    process that dies and comes back (a service the launcher restarts) maps none of the peers' pools, which
    Zenoh 1.10 would keep mapped after the peer died (eclipse-zenoh/zenoh#2787)."""
    port = free_port()
    session = open_session(ZenohSettings(**listen_zenoh(port)))
    frames = queue.Queue()
    sub = session.declare_subscriber("wayfast/test/frame", lambda s: frames.put(len(s.payload.to_bytes())))
    before = rss_shmem_kb()
    try:
        for _ in range(2):
            peer = subprocess.Popen([sys.executable, "-m", "tests.common.frame_peer", str(port)])
            try:
                assert frames.get(timeout=30) == 700_000
                for _ in range(30):  # 21 MB: more than a 16 MB pool, so each of its pages is read once
                    assert frames.get(timeout=10) == 700_000
            finally:
                peer.kill()
                peer.wait(timeout=10)
        assert rss_shmem_kb() - before < 1024
    finally:
        sub.undeclare()
        session.close()


def rss_shmem_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("RssShmem"))
