"""The field link drops mid-mission: the robot carries on, e-stops stay latched, everything comes back.

Robot stack (router, sim, estimator, perception, controller) in the robot namespace, the laptop's
gateway with its recorder in the laptop namespace, from the generated field profiles (TLS,
user/password, access control). Probes on both hosts log what each side sees; the operator
uses the real CLI (`wayfast goal`, `wayfast estop`) from the laptop."""
import time

import pytest

from services.gateway.mcap_log import read_messages

pytestmark = [pytest.mark.netns, pytest.mark.slow]

OUTAGE_S = 10.0
RECONNECT_S = 5.0


def _between(rows, t0, t1):
    return [r for r in rows if t0 <= r["t"] <= t1]


def _outage(rig, laptop):
    """Link down for OUTAGE_S; returns (down, up) wall times and when the gateway showed the robot again."""
    down = time.time()
    rig.net.link("robot", False)
    time.sleep(OUTAGE_S)
    rig.net.link("robot", True)
    up = time.time()
    row = rig.wait_for(laptop, lambda r: r["t"] > up and r.get("gateway", {}).get("online"), 30.0,
                       "the gateway shows the robot online again")
    return down, up, row["t"] - up


def test_link_loss_mid_mission(rig):
    rig.robot_overrides = ["sim.scenario=uniform:grass", "sim.realtime_factor=0.5", "perception.model=geometric"]
    rig.laptop_overrides = ["gateway.record_on_start=true"]
    robot_stack, laptop_stack = rig.start_robot(), rig.start_laptop()
    laptop = rig.probe("laptop")
    rig.wait_for(laptop, lambda r: r.get("gateway", {}).get("online") and r["goal"], 180.0,
                 "the laptop sees the robot's state and its controller's goal status")
    onboard = rig.probe("robot")

    goal = rig.cli("laptop", "goal", "15", "0")
    assert goal.returncode == 0 and "accepted" in goal.stdout, goal.stdout + goal.stderr
    rig.wait_for(onboard, lambda r: r["state"] and r["state"]["v"] > 0.3, 60.0, "the robot drives to the goal")

    # 1. The link drops mid-mission: the robot keeps driving toward its accepted goal (default continue).
    down, up, reconnect_s = _outage(rig, laptop)
    during = _between(onboard.rows, down + 1.0, up)
    assert during and during[-1]["state"]["x"] - during[0]["state"]["x"] > 1.0, during[::8]
    assert all(r["goal"]["status"] == "active" for r in during), during[-1]
    shown = [r["gateway"].get("online") for r in _between(laptop.rows, down + 3.0, up)]
    assert shown and not any(shown), "the gateway kept showing the robot online without a link"
    assert reconnect_s <= RECONNECT_S, f"reconnected {reconnect_s:.1f} s after the link came back"
    laptop_states = lambda: laptop.latest()["counts"]["state"]
    before = laptop_states()
    rig.wait_for(laptop, lambda r: r["counts"]["state"] > before + 10, RECONNECT_S, "state flows to the laptop again")

    # 2. An e-stop latched before a link loss stays latched through it and after.
    estop = rig.cli("laptop", "estop", "--reason", "link test")
    assert estop.returncode == 0, estop.stdout + estop.stderr
    engaged = time.time()
    rig.wait_for(onboard, lambda r: r["t"] > engaged and abs(r["state"]["v"]) < 0.05, 10.0, "the robot stops")
    stopped_at = time.time()
    down2, up2, reconnect2_s = _outage(rig, laptop)
    time.sleep(3.0)
    after = _between(onboard.rows, stopped_at + 1.0, time.time())
    assert after and max(abs(r["state"]["v"]) for r in after) < 0.05, max(after, key=lambda r: abs(r["state"]["v"]))
    assert abs(after[-1]["state"]["x"] - after[0]["state"]["x"]) < 0.2
    assert laptop.latest()["gateway"]["estop"], laptop.latest()
    assert reconnect2_s <= RECONNECT_S

    # 3. Nothing crashed, and the recorder kept one file with what came before, between and after.
    assert robot_stack.poll() is None and laptop_stack.poll() is None
    laptop.stop()
    onboard.stop()
    assert rig.stop(laptop_stack) == 0
    for log in (rig.work / "logs").rglob("*.log"):
        assert "restarting in" not in log.read_text(), f"a service crashed: {log}"
    recordings = sorted((rig.work / "recordings").glob("*.mcap"))
    assert recordings, "no recording"
    stamps = [m.log_time_ns / 1e9 for f in recordings for m in read_messages(f) if m.key.endswith("/state")]
    assert [s for s in stamps if s < down], "nothing recorded before the first outage"
    # From when the gateway showed the robot again (it records what it receives).
    assert [s for s in stamps if up + reconnect_s < s < down2], "nothing recorded between the outages"
    assert [s for s in stamps if s > up2 + reconnect2_s], "nothing recorded after the last outage"
