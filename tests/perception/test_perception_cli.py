"""The service as its own process, driven by `wayfast model ...` from another process over Zenoh."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import threading

import numpy as np
import pytest
import torch
from test_perception_node import make_frame

from common import keys as K
from common.config import ServiceSettings
from common.messages import Pose3, RgbdFrame, State
from common.node import Node
from common.testing import connect_zenoh

from common.testing import endpoint, free_port
from common.traversability import checkpoint as ckpt
from common.traversability.travnet import TravNet

REPO = Path(__file__).resolve().parents[2]


def wayfast(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture()
def service(tmp_path):
    port = free_port()
    torch.manual_seed(0)
    ckpt.save(TravNet("rgb"), tmp_path / "shipped.pt", validation={"mae": 0.1}, half=True)
    proc = subprocess.Popen([sys.executable, "-m", "services.perception", f"zenoh.listen=[{endpoint(port)}]",
                             "zenoh.connect=[]", f"model_dir={tmp_path}", "device=cpu", "log_level=WARNING",
                             f"onnx_cache_dir={tmp_path / 'onnx'}"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield port, tmp_path, proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


def test_model_commands_over_the_network(service):
    port, tmp_path, proc = service
    net = ["--connect", endpoint(port)]
    deadline = time.monotonic() + 60
    while (out := wayfast("model", "list", *net, "--timeout", "2")).returncode != 0:
        assert proc.poll() is None and time.monotonic() < deadline, out.stderr
    lines = out.stdout.splitlines()
    assert any(line.startswith("* geometric") for line in lines)
    assert {line.split()[-2] for line in lines} >= {"geometric", "blind", "shipped"}

    swap = [*net, "--timeout", "90"]  # a checkpoint's first use exports it to ONNX: seconds, more on a loaded CPU
    out = wayfast("model", "use", "shipped", *swap, timeout=120)
    assert out.returncode == 0 and "active: shipped" in out.stdout and "variant=rgb" in out.stdout, out.stderr

    torch.manual_seed(1)
    ckpt.save(TravNet("rgbd", 2), tmp_path / "new.ckpt")
    out = wayfast("model", "push", str(tmp_path / "new.ckpt"), *swap, timeout=120)
    assert out.returncode == 0 and "active: new" in out.stdout, out.stderr

    net_new, card = ckpt.load(tmp_path / "new.ckpt")
    with torch.no_grad():
        net_new.head.bias.add_(0.25)
    ckpt.save(net_new, tmp_path / "tuned.ckpt", training_data={"tuned": True})
    out = wayfast("model", "push", str(tmp_path / "tuned.ckpt"), "--on", str(tmp_path / "new.ckpt"), *swap,
                  "--json", str(tmp_path / "push.json"), timeout=120)
    assert out.returncode == 0 and "active: tuned" in out.stdout, out.stderr
    reply = json.loads((tmp_path / "push.json").read_text())
    file_bytes = (tmp_path / "tuned.ckpt").stat().st_size
    assert reply["ok"] and reply["active"]["name"] == "tuned" and reply["sent"] == "patch"
    assert reply["checkpoint_bytes"] == file_bytes and reply["sent_bytes"] < file_bytes / 20  # the head's weights
    assert f"sending {reply['sent_bytes'] / 1e6:.2f} MB" in out.stderr
    # A push whose reply is lost (a slow field link: tests/netns/test_bench_link.py) counts as landed only
    # when perception serves that name with that file's card.
    from common.session import open_session
    from services.perception.cli import served_anyway

    session = open_session(ServiceSettings(zenoh=connect_zenoh(port)).zenoh)
    try:
        keys = K.Keys(ServiceSettings().robot)
        tuned_card, new_card = ckpt.load(tmp_path / "tuned.ckpt")[1], ckpt.load(tmp_path / "new.ckpt")[1]
        assert served_anyway(session, keys, "tuned", tuned_card, 30).active.name == "tuned"
        assert served_anyway(session, keys, "tuned", new_card, 3) is None  # another file under that name
        assert served_anyway(session, keys, "new", new_card, 3) is None  # not what it serves
    finally:
        session.close()
    out = wayfast("model", "push", str(tmp_path / "new.ckpt"), "--on", str(tmp_path / "shipped.pt"), *swap)
    assert out.returncode == 1 and "the two checkpoints do not hold the same weights" in out.stderr
    out = wayfast("model", "push", str(tmp_path / "tuned.ckpt"), "--on", str(tmp_path / "new.ckpt"), *swap)
    assert out.returncode == 1 and "patch is for the checkpoint" in out.stderr and "still running tuned" in out.stderr
    out = wayfast("model", "use", "new", *swap, timeout=120)

    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_bytes((tmp_path / "new.ckpt").read_bytes()[:5000])
    out = wayfast("model", "push", str(corrupt), *net)
    assert out.returncode == 1 and "not a readable checkpoint" in out.stderr
    out = wayfast("model", "use", "no-such-model", *net)
    assert out.returncode == 1 and "no model named" in out.stderr and "still running new" in out.stderr
    assert "active: new" in wayfast("model", "get", *net).stdout

    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0


def test_snapshot_writes_the_next_map_as_png(service):
    port, tmp_path, proc = service
    client = Node("tester", ServiceSettings(zenoh=connect_zenoh(port)))
    stop = threading.Event()
    frame, _ = make_frame()

    def feed():
        states, frames = client.publisher(K.STATE, State), client.publisher(K.RGBD, RgbdFrame)
        while not stop.wait(0.2):
            now = time.time()
            states.put(State(pose=Pose3(), covariance=np.eye(6)), stamp=now)
            frames.put(frame, stamp=now)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        out = wayfast("model", "snapshot", "--connect", endpoint(port), "--out", str(tmp_path / "map.png"),
                      "--timeout", "60")
    finally:
        stop.set()
        feeder.join(5)
        client.close()
    assert out.returncode == 0 and "geometric" in out.stdout, out.stderr
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_service_is_a_clear_error():
    out = wayfast("model", "list", "--connect", endpoint(free_port()), "--timeout", "1")
    assert out.returncode == 2 and "no reply" in out.stderr
