"""Recorder and replay through real Zenoh sessions, and MCAP files cut short."""
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common import keys as K
from common.codec import decode, encoding_for
from common.config import ServiceSettings
from common.messages import Imu, State, TruthPose, Pose3
from common.node import Node
from common.session import open_session
from common.testing import endpoint
from services.gateway.mcap_log import McapLog, read_messages
from services.gateway.recorder import Recorder, replay
from gateway_helpers import make_imu, make_state, wait_until

REPO = Path(__file__).resolve().parents[2]


def test_torn_file_reads_back_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "full.mcap"
    state = make_state(x=1.0)
    state.header.stamp, state.header.seq = 3.25, 1
    from common.codec import encode

    log = McapLog(path, chunk_size=1024)
    for i in range(200):
        state.header.seq = i + 1
        log.add("wayfast/wf1/state", encoding_for(State), encode(state), 1_000 + i)
    log.close()
    full = list(read_messages(path))
    assert [r.sequence for r in full] == list(range(1, 201))
    assert full[0].publish_time_ns == 3_250_000_000 and full[0].encoding == encoding_for(State)

    data = path.read_bytes()
    counts = []
    for cut in range(0, len(data) + 1, max(1, len(data) // 60)):
        torn = tmp_path / "torn.mcap"
        torn.write_bytes(data[:cut])
        got = list(read_messages(torn))
        assert [r.sequence for r in got] == list(range(1, len(got) + 1))  # a prefix, never garbage
        counts.append(len(got))
    assert counts == sorted(counts) and counts[-1] == 200
    assert len({c for c in counts if 0 < c < 200}) > 5  # the tail is lost chunk by chunk


def test_record_then_replay_round_trip(tmp_path, listen, connect):
    path = tmp_path / "run.mcap"
    pub_node = Node("source", ServiceSettings(zenoh=listen))
    rec_session = open_session(ServiceSettings(zenoh=connect).zenoh)
    try:
        state_pub = pub_node.publisher(K.STATE, State)
        imu_pub = pub_node.publisher(K.IMU, Imu)
        truth_pub = pub_node.publisher(K.TRUTH_POSE, TruthPose)
        recorder = Recorder(rec_session, "wf1", str(path), chunk_size=4096)
        assert wait_until(lambda: state_pub._pub.matching_status.matching and imu_pub._pub.matching_status.matching)
        for i in range(40):
            state_pub.put(make_state(x=0.1 * i), stamp=100.0 + 0.025 * i)
            imu_pub.put(make_imu(), stamp=100.0 + 0.025 * i)
            truth_pub.put(TruthPose(pose=Pose3(x=0.1 * i)))
            time.sleep(0.025)
        assert wait_until(lambda: recorder.counts.get(pub_node.keys.state, 0) == 40)
        assert wait_until(lambda: recorder.counts.get(pub_node.keys.imu, 0) == 40)
        recorder.close()
    finally:
        rec_session.close()

    try:
        recorded = list(read_messages(path))
        by_key = {}
        for r in recorded:
            by_key.setdefault(r.key, []).append(r)
        assert set(by_key) >= {pub_node.keys.state, pub_node.keys.imu}
        assert not any("/truth/" in k for k in by_key), "truth is recorded only with --truth"
        states = by_key[pub_node.keys.state]
        assert [r.sequence for r in states] == list(range(1, 41))
        assert states[5].publish_time_ns == pytest.approx(100.125e9, abs=1e3)
        assert all(r.encoding == encoding_for(State) for r in states)
        assert [decode(r.payload, State, r.encoding).pose.x for r in states] == pytest.approx([0.1 * i for i in range(40)])
        span = (states[-1].log_time_ns - states[0].log_time_ns) / 1e9

        # Replay at 2x into a fresh listener: same payloads, same encodings, paced by log time.
        received: list[tuple[str, str, bytes, float]] = []
        listener = open_session(ServiceSettings(zenoh=connect).zenoh)
        player = open_session(ServiceSettings(zenoh=connect).zenoh)
        try:
            sub = listener.declare_subscriber(pub_node.keys("**"), lambda s: received.append(
                (str(s.key_expr), str(s.encoding), s.payload.to_bytes(), time.monotonic())))
            probe = player.declare_publisher(pub_node.keys.state)
            assert wait_until(lambda: probe.matching_status.matching)
            probe.undeclare()
            started = time.monotonic()
            sent = replay(player, str(path), rate=2.0, keys=["state", "sensors/**"])
            elapsed = time.monotonic() - started
            assert sent == 80
            assert wait_until(lambda: len(received) >= 80)
            sub.undeclare()
        finally:
            player.close()
            listener.close()
        replayed_states = [r for r in received if r[0] == pub_node.keys.state]
        assert [p for _, _, p, _ in replayed_states] == [r.payload for r in states]
        assert {e for _, e, _, _ in replayed_states} == {encoding_for(State)}
        assert elapsed >= 0.9 * span / 2.0  # paced, not dumped (a lower bound only: the machine may be slow)
        replay_span = replayed_states[-1][3] - replayed_states[0][3]
        assert replay_span >= 0.8 * span / 2.0
    finally:
        pub_node.close()


def test_record_with_truth_keeps_truth(tmp_path, listen, connect):
    path = tmp_path / "truth.mcap"
    pub_node = Node("source", ServiceSettings(zenoh=listen))
    rec_session = open_session(ServiceSettings(zenoh=connect).zenoh)
    try:
        truth_pub = pub_node.publisher(K.TRUTH_POSE, TruthPose)
        recorder = Recorder(rec_session, "wf1", str(path), keys=["truth/**"], truth=True)
        assert wait_until(lambda: truth_pub._pub.matching_status.matching)
        for i in range(5):
            truth_pub.put(TruthPose(pose=Pose3(x=float(i))))
        assert wait_until(lambda: recorder.messages == 5)
        recorder.close()
    finally:
        rec_session.close()
        pub_node.close()
    assert [r.key for r in read_messages(path)] == [pub_node.keys(K.TRUTH_POSE)] * 5


def test_killed_recorder_leaves_a_readable_file(tmp_path, listen, zenoh_port):
    path = tmp_path / "killed.mcap"
    pub_node = Node("source", ServiceSettings(zenoh=listen))
    proc = None
    stop = threading.Event()
    try:
        state_pub = pub_node.publisher(K.STATE, State)
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "record", "-o", str(path), "--keys", "state",
             "--connect", endpoint(zenoh_port), "--chunk-kb", "2", "--quiet"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        assert wait_until(lambda: state_pub._pub.matching_status.matching, timeout=20), "recorder never subscribed"

        def publish():
            x = 0.0
            while not stop.is_set():
                state_pub.put(make_state(x=x))
                x += 0.01
                time.sleep(0.005)

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        assert wait_until(lambda: path.exists() and path.stat().st_size > 20_000, timeout=20)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
        stop.set()
        publisher.join()
    finally:
        stop.set()
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        pub_node.close()

    got = list(read_messages(path))
    assert len(got) > 20
    seqs = [r.sequence for r in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for r in got:
        decode(r.payload, State, r.encoding)  # every message in a complete chunk is intact

    # The mcap library itself reads the torn file linearly up to its last complete chunk.
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    read = 0
    with open(path, "rb") as f:
        try:
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                read += 1
        except (McapError, EOFError, ValueError):
            pass
    assert read == len(got)


def test_interrupted_recorder_finishes_its_file(tmp_path, listen, zenoh_port):
    from mcap.reader import make_reader

    path = tmp_path / "stopped.mcap"
    pub_node = Node("source", ServiceSettings(zenoh=listen))
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "record", "-o", str(path), "--quiet",
                             "--connect", endpoint(zenoh_port)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        state_pub = pub_node.publisher(K.STATE, State)
        assert wait_until(lambda: state_pub._pub.matching_status.matching, timeout=20)
        for i in range(10):
            state_pub.put(make_state(x=float(i)))
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        pub_node.close()
    assert proc.returncode == 0, out
    assert "10  wayfast/wf1/state" in out
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()  # a finished file: summary, statistics, chunk index
    state_channel = next(c for c in summary.channels.values() if c.topic == "wayfast/wf1/state")
    assert summary.statistics.channel_message_counts[state_channel.id] == 10
    assert summary.schemas[state_channel.schema_id].name == "wayfast.State/1"
