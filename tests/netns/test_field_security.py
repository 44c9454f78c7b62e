"""Nobody but the authenticated operator commands the robot across the field network.

The robot namespace runs the real router (TLS + usrpwd + access control), sim and controller
from the generated robot-field profile. Probes in the other namespaces try to open sessions,
read camera images, publish cmd_vel and set a goal; an observer on the robot (with the robot's
credentials) counts the probe's commands that actually arrived."""
import json
import subprocess
import time

import pytest


pytestmark = [pytest.mark.netns, pytest.mark.slow]


def _probe(rig, host, name, zenoh_settings, seconds, command=True):
    p = rig.spawn(host, ["-m", "tests.netns.probe", zenoh_settings.model_dump_json(), name, str(seconds),
                              "command" if command else "watch"], stdout=subprocess.PIPE, text=True)
    out, _ = p.communicate(timeout=seconds + 40)
    return json.loads(out.strip().splitlines()[-1])


def test_only_the_operator_gets_in(rig):
    robot = rig.start_robot("router,sim,controller")
    operator, robot_user = rig.operator_link(), rig.zenoh("robot")
    time.sleep(20)  # the sim builds its world and starts rendering
    observer = rig.spawn("robot", ["-m", "tests.netns.probe", robot_user.model_dump_json(), "observer", "45",
                                        "watch"], stdout=subprocess.PIPE, text=True)
    time.sleep(2)
    tls_endpoint = operator.connect
    # A stranger's client gives up on the robot after 2 s (each is refused long before).
    no_credentials = operator.model_copy(update={"user": None, "password_file": None, "client_connect_timeout_s": 2.0})
    wrong_password = no_credentials.model_copy(update={"user": "operator", "password": "not-the-password"})
    plain_tcp = no_credentials.model_copy(update={"connect": [e.replace("tls/", "tcp/") for e in tls_endpoint]})
    strangers = {name: _probe(rig, "stranger", name, s, 4) for name, s in
                 [("none", no_credentials), ("wrong", wrong_password), ("tcp", plain_tcp)]}
    internal = _probe(rig, "robot", "internal", robot_user, 3)
    good = _probe(rig, "laptop", "operator", operator, 4)
    seen, _ = observer.communicate(timeout=90)
    observed = json.loads(seen.strip().splitlines()[-1])
    assert robot.poll() is None, "the robot stack died"

    assert good["samples"].get("sensors/rgbd", 0) > 0, good  # the operator may look (when it asks)
    assert good["goal"].get("accepted") is not None, good  # and its goal reaches the controller
    for name, s in strangers.items():
        assert not s["opened"] and "open_error" in s, (name, s)  # no session to the robot at all
        assert not s["samples"], (name, s)  # so no images, no state, nothing
    assert "error" in internal["goal"], internal  # the robot's own services may not set goals
    # Only the robot's own cmd_vel reaches it: the operator watches but cannot drive, strangers nothing.
    assert observed["commands_from"].get("probe-internal", 0) > 10, observed
    assert not [f for f in observed["commands_from"] if f.startswith("probe-") and f != "probe-internal"], observed
    # Nor can anyone from outside forge the latched e-stop every operator's page shows.
    assert sum(n for f, n in observed["estop_states_from"].items() if not f.startswith("probe-")) > 10, observed
    assert not [f for f in observed["estop_states_from"] if f.startswith("probe-") and f != "probe-internal"], observed
