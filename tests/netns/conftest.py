import os
import subprocess
import sys
import time

import pytest

from deploy.certs import generate
from deploy.field import write_profiles
from deploy.netns import FieldNetwork

pytestmark = pytest.mark.netns


@pytest.fixture
def field(tmp_path):
    if os.geteuid() != 0:
        pytest.fail("the field-network tests need root for network namespaces (CI runs as root)")
    net = FieldNetwork(prefix=f"wf{os.getpid() % 100000}").up()  # two runs on one machine never share hosts
    secrets = tmp_path / "secrets"
    creds = generate(secrets, {"robot": [net.address("robot")], "laptop": [net.address("laptop")]}, ["operator", "robot"])
    robot_profile, laptop_profile = write_profiles(secrets, net.address("robot"))
    procs: list[subprocess.Popen] = []

    def spawn(host: str, argv: list[str], **kwargs) -> subprocess.Popen:
        p = net.popen(host, [sys.executable, *argv], **kwargs)
        procs.append(p)
        return p

    try:
        yield {"net": net, "secrets": secrets, "creds": creds, "robot_profile": robot_profile,
               "laptop_profile": laptop_profile, "spawn": spawn, "tmp": tmp_path}
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 8
        for p in procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
        net.down()
