"""The controller node over real Zenoh on loopback: goals, stale inputs, estop latching, the operator's views."""
import json
import threading
import time
from functools import partial

import numpy as np
import pytest

from common import keys
from common.config import ServiceSettings, ZenohSettings
from common.messages import Clock, CmdVel, Diagnostics, Estop, GoalReply, GoalRequest, GoalStatus, Plan, Pose3, State
from common.messages import OperatorMap, TraversabilityMap
from common.node import Node, QueryError
from common.testing import connect_zenoh, free_port, listen_zenoh
from controller_sim import bev_message, image_message
from services.controller.node import build, keep, load_latch
from services.controller.settings import ControllerSettings


def wait_until(predicate, timeout: float = 5.0) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


class Peer:
    """The rest of the stack as seen by the controller: publishes state and maps, records commands."""

    def __init__(self, port: int):
        self.node = Node("testpeer", ServiceSettings(zenoh=ZenohSettings(**connect_zenoh(port))))
        self.state = self.node.publisher(keys.STATE, State)
        self.map = self.node.publisher(keys.TRAVERSABILITY, TraversabilityMap)
        self.estop = self.node.publisher(keys.ESTOP, Estop)
        self.cmds: list[tuple[float, CmdVel]] = []
        self.plans: list[Plan] = []
        self.statuses: list[GoalStatus] = []
        self.diagnostics: list[Diagnostics] = []
        self.estop_states: list[tuple[float, Estop]] = []
        self.operator_maps: list[OperatorMap] = []
        self.map_sources: list[float] = []  # source_stamp of every map sent
        self.node.subscribe(keys.CMD_VEL, CmdVel, lambda m: self.cmds.append((time.time(), m)))
        self.node.subscribe(keys.PLAN, Plan, self.plans.append)
        self.node.subscribe(keys.GOAL_STATUS, GoalStatus, self.statuses.append)
        self.node.subscribe(keys.diagnostics("controller"), Diagnostics, self.diagnostics.append)
        self.node.subscribe(keys.ESTOP_STATE, Estop, lambda m: self.estop_states.append((time.time(), m)))
        self.node.subscribe(keys.OPERATOR_MAP, OperatorMap, self.operator_maps.append)
        self.maps_on = threading.Event()
        self.maps_on.set()
        self.feeding = threading.Event()
        self.feeding.set()
        self.last_state_sent = 0.0
        self.mu = 1.0  # the estimate of traction sent
        self.traversability = bev_message(lambda x, y: np.ones_like(x, np.float32))
        self.node.every(0.05, self._feed, name="feed", wall=True)

    def _feed(self):
        if self.feeding.is_set():
            self.state.put(State(pose=Pose3(x=0.0, y=0.0, yaw=0.0), mu=self.mu, covariance=np.eye(6)))
            if self.maps_on.is_set():
                self.traversability.source_stamp = time.time() - 0.1  # as if the frame took 100 ms to a map
                self.map_sources.append(self.traversability.source_stamp)
                self.map.put(self.traversability)
            self.last_state_sent = time.time()

    def goal(self, **kw) -> GoalReply:
        return self.node.query(keys.GOAL, GoalRequest(**kw), GoalReply, timeout=3.0)

    def wait_for(self, predicate, timeout=5.0):
        return wait_until(predicate, timeout)

    def close(self):
        self.node.close()


@pytest.fixture
def stack(request):
    port = free_port()
    settings = ControllerSettings(zenoh=ZenohSettings(**listen_zenoh(port)), samples=256, device="cpu",
                                  control_rate_hz=20.0, max_goal_distance=50.0, **getattr(request, "param", {}))
    node = Node("controller", settings)
    app = build(node)
    peer = Peer(port)
    try:
        assert peer.wait_for(lambda: len(peer.cmds) > 3 and app.state.get() is not None)
        yield app, peer
    finally:
        peer.close()
        app.close()
        node.close()


def moving(peer) -> bool:
    return bool(peer.cmds) and peer.cmds[-1][1].v > 0.05 and peer.cmds[-1][1].mode == "tracking"


def stopped(peer) -> bool:
    return bool(peer.cmds) and peer.cmds[-1][1].v == 0.0 and peer.cmds[-1][1].omega == 0.0


def test_goal_requests_are_validated_and_answered(stack):
    app, peer = stack
    far = peer.goal(action="set", x=500.0, y=0.0)
    assert not far.accepted and "max_goal_distance" in far.reason
    missing = peer.goal(action="set", x=1.0)
    assert not missing.accepted and "x and y" in missing.reason
    assert not peer.goal(action="cancel").accepted  # nothing to cancel yet
    ok = peer.goal(action="set", x=4.0, y=1.0, tolerance=0.2, client="test")
    assert ok.accepted and ok.status.status == "active" and ok.status.goal_x == 4.0
    assert peer.goal(action="get").status.status == "active"
    assert peer.wait_for(lambda: any(s.status == "active" for s in peer.statuses))
    canceled = peer.goal(action="cancel")
    assert canceled.accepted and canceled.status.status == "canceled"
    assert peer.wait_for(lambda: stopped(peer))
    # Undecodable requests get an error reply; the service keeps serving.
    reply = peer.node.session.get(peer.node.keys(keys.GOAL), payload=b"\x00garbage", timeout=3.0)
    errors = [r for r in reply if r.err is not None]
    assert errors and "rejected" in errors[0].err.payload.to_string()
    with pytest.raises(QueryError):
        peer.node.query(keys.GOAL, State(pose=Pose3(), covariance=np.eye(6)), GoalReply, timeout=3.0)
    assert peer.goal(action="get").accepted


def test_tracks_then_stops_within_a_period_of_stale_state(stack, caplog):
    app, peer = stack
    caplog.set_level("INFO", logger="wayfast.controller")
    assert peer.goal(action="set", x=5.0, y=0.0).accepted
    assert peer.wait_for(lambda: moving(peer)), peer.cmds[-1]
    # what the robot is doing toward its goal is in the service's log, for whoever reads it after a run
    assert peer.wait_for(lambda: any(r.getMessage().startswith("goal active: tracking") for r in caplog.records))
    assert peer.wait_for(lambda: len(peer.plans) > 2)
    plan = peer.plans[-1]
    assert plan.trajectory.shape == (31, 3) and plan.samples == 256 and plan.solve_ms > 0
    peer.feeding.clear()
    last = peer.last_state_sent
    assert peer.wait_for(lambda: stopped(peer), timeout=3.0)
    first_zero = next(t for t, c in peer.cmds if t > last and c.v == 0.0 and c.omega == 0.0)
    # stale_after_s (0.5 s) plus one control period (0.05 s), with margin for a loaded test machine
    assert first_zero - last < 0.5 + 0.05 + 0.25, first_zero - last
    assert peer.cmds[-1][1].mode == "stopped"
    peer.feeding.set()
    assert peer.wait_for(lambda: moving(peer))  # fresh inputs again: drives again


def test_a_moving_robot_stops_when_its_state_goes_stale_not_at_the_next_control_tick():
    """On the sim clock, stepped by the test: the last control tick (at 0.45 s of state age) drives on
    a fresh state, the next is at 0.55 s; at 0.51 s the robot is already commanded to stop."""
    port = free_port()
    settings = ControllerSettings(zenoh=ZenohSettings(**listen_zenoh(port)), clock="sim", samples=256, device="cpu",
                                  control_rate_hz=10.0, max_goal_distance=50.0)
    node = Node("controller", settings)
    app = build(node)
    peer = Node("testpeer", ServiceSettings(zenoh=ZenohSettings(**connect_zenoh(port))))
    clock, state, trav = (peer.publisher(keys.CLOCK, Clock), peer.publisher(keys.STATE, State),
                          peer.publisher(keys.TRAVERSABILITY, TraversabilityMap))
    cmds: list[CmdVel] = []
    diagnostics: list[Diagnostics] = []
    peer.subscribe(keys.CMD_VEL, CmdVel, cmds.append)
    peer.subscribe(keys.diagnostics("controller"), Diagnostics, diagnostics.append)
    ground = bev_message(lambda x, y: np.ones_like(x, np.float32))

    def at(t: float, fresh_state: bool = True, command: bool = False) -> None:
        """Publish the clock at t (and a state and map stamped t); with `command`, wait for the command
        stamped t, else a while for the ticks of this step to be done before the next."""
        clock.put(Clock(time=t), stamp=t)
        if fresh_state:
            state.put(State(pose=Pose3(), covariance=np.eye(6)), stamp=t)
            trav.put(ground, stamp=t)
        if command:
            assert wait_until(lambda: cmds and cmds[-1].header.stamp == t, timeout=10.0), (t, cmds[-1:])
        else:
            time.sleep(0.3)

    try:
        t = 10.0
        for _ in range(30):  # until the routes are up and the controller holds both inputs
            at(t)
            if app.state.get() is not None and app._map is not None:
                break
        assert node.query(keys.GOAL, GoalRequest(action="set", x=5.0, y=0.0), GoalReply, timeout=3.0).accepted
        for _ in range(30):
            t += 0.1
            at(t)
            if cmds and cmds[-1].mode == "tracking" and cmds[-1].v > 0.05:
                break
        assert cmds[-1].mode == "tracking", cmds[-1]
        last_state = t
        # Behind by more than a period, the control timer ticks at once and then a period later.
        t += 0.25
        at(t, fresh_state=False, command=True)
        t += 0.1
        at(t, fresh_state=False, command=True)
        t += 0.1  # state 0.45 s old: a control tick drives on it; the next is 0.1 s later
        at(t, fresh_state=False, command=True)
        assert cmds[-1].mode == "tracking", cmds[-1]
        at(last_state + 0.51, fresh_state=False, command=True)
        assert cmds[-1].v == 0.0 and cmds[-1].omega == 0.0 and cmds[-1].mode == "stopped", cmds[-1]
        # A command a solve begun on the fresh state would send now goes out as a zero command.
        sent = len(cmds)
        assert not app._send(CmdVel(v=0.5, omega=0.0, mode="tracking"))
        assert wait_until(lambda: len(cmds) > sent) and cmds[-1].v == 0.0 and cmds[-1].mode == "stopped"
        at(last_state + 0.51, fresh_state=False)
        assert wait_until(lambda: diagnostics and diagnostics[-1].counters.get("stops/stale_between_ticks") == 1)
    finally:
        peer.close()
        app.close()
        node.close()


@pytest.mark.parametrize("stack", [dict(entrapped_after_s=0.5, backout_timeout_s=1.5)], indirect=True)
def test_an_entrapped_robot_backs_out_once_then_its_goal_is_published_failed_stuck(stack):
    """The estimator says mu 0 and the robot does not move: it is driven forward, then backed out,
    in vain, and the failure goes out on the goal status key with why."""
    app, peer = stack
    peer.mu = 0.0
    assert peer.goal(action="set", x=5.0, y=0.0).accepted
    assert peer.wait_for(lambda: any(c.v > 0.2 and c.mode == "tracking" for _, c in peer.cmds))
    assert peer.wait_for(lambda: any(c.v < 0 and c.mode == "recovery" for _, c in peer.cmds))
    assert peer.wait_for(lambda: any(s.status == "failed" for s in peer.statuses), timeout=5.0)
    failed = next(s for s in peer.statuses if s.status == "failed")
    assert failed.detail.startswith("stuck: entrapped at (0.0, 0.0)") and "backing out moved it 0.00 m" in failed.detail
    entrapped = [s.detail for s in peer.statuses if s.detail.startswith("entrapped")]
    assert entrapped and "try 1 of 1" in entrapped[0]
    assert peer.wait_for(lambda: stopped(peer) and peer.cmds[-1][1].mode == "stopped")


def test_tracks_on_image_space_maps(stack):
    app, peer = stack
    peer.traversability = image_message(lambda x, y: np.ones_like(x, np.float32), Pose3())
    time.sleep(0.3)
    assert peer.goal(action="set", x=5.0, y=0.0).accepted
    assert peer.wait_for(lambda: moving(peer)), peer.cmds[-1]
    assert app.optimizer.memory is not None  # image maps went through the map memory


def test_estop_latches_until_released(stack):
    app, peer = stack
    assert peer.goal(action="set", x=5.0, y=0.0).accepted
    assert peer.wait_for(lambda: moving(peer)), (peer.cmds[-3:], app.navigator.detail)
    peer.estop.put(Estop(engaged=True, source="test", reason="button"))
    assert peer.wait_for(lambda: stopped(peer), timeout=0.5)
    time.sleep(0.5)  # inputs stay fresh and no further estop arrives: still stopped
    assert all(c.v == 0.0 and c.omega == 0.0 for t, c in peer.cmds[-5:])
    peer.estop.put(Estop(engaged=False, source="test"))
    assert peer.wait_for(lambda: moving(peer))


def kept_controller(port: int, **kept_files):
    """A controller whose e-stop latch and goal are kept in the files named, as the launcher's run folder
    keeps them across a restart; call it again for the restarted one."""
    settings = ControllerSettings(zenoh=ZenohSettings(**listen_zenoh(port)), samples=256, device="cpu",
                                  control_rate_hz=20.0, **kept_files)
    node = Node("controller", settings)
    return node, build(node)


def test_an_engaged_estop_outlives_a_restart_of_the_controller(tmp_path):
    """A controller killed while an operator's e-stop held the robot comes back holding it: the latch
    is kept on disk, and a goal sent to the new controller does not move the robot."""
    port, latch = free_port(), tmp_path / "controller-estop.json"
    controller = partial(kept_controller, port, estop_latch_file=str(latch), goal_file=str(tmp_path / "goal.json"))
    node, app = controller()
    peer = Peer(port)
    try:
        assert peer.wait_for(lambda: app.state.get() is not None, timeout=10)
        peer.estop.put(Estop(engaged=True, source="test", reason="button"))
        assert peer.wait_for(lambda: peer.estop_states and peer.estop_states[-1][1].engaged)
        assert json.loads(latch.read_text())["engaged"]
        app.close()
        node.close()  # nothing released on the way down, as after kill -9

        node, app = controller()
        assert app._estop.engaged and "before the controller restarted: button" in app._estop.reason
        assert peer.wait_for(lambda: app.state.get() is not None, timeout=10)
        assert peer.goal(action="set", x=5.0, y=0.0).accepted
        time.sleep(1.0)
        assert len(peer.cmds) > 5 and all(c.v == 0.0 and c.omega == 0.0 for t, c in peer.cmds[-5:])
        peer.estop.put(Estop(engaged=False, source="test"))
        assert peer.wait_for(lambda: moving(peer))
        assert not json.loads(latch.read_text())["engaged"]
    finally:
        peer.close()
        app.close()
        node.close()


def test_a_goal_the_controller_died_driving_to_is_reported_failed_with_why(tmp_path):
    """bench faults, kill -9 of the controller: the restarted one held no goal and said "idle", and the
    mission ran out its time with no word of why. It now reports the goal failed, and stands still."""
    port, kept = free_port(), tmp_path / "controller-goal.json"
    controller = partial(kept_controller, port, goal_file=str(kept), estop_latch_file=str(tmp_path / "latch.json"))
    node, app = controller()
    peer = Peer(port)
    try:
        assert peer.wait_for(lambda: app.state.get() is not None, timeout=10)
        assert peer.goal(action="set", x=5.0, y=1.0, client="operator").accepted
        assert peer.wait_for(lambda: moving(peer))
        assert peer.wait_for(lambda: json.loads(kept.read_text())["status"] == "active")
        app.close()
        node.close()  # nothing written on the way down, as after kill -9

        node, app = controller()
        peer.statuses.clear()
        assert peer.wait_for(lambda: peer.statuses and peer.statuses[-1].status == "failed")
        status = peer.statuses[-1]
        assert (status.goal_x, status.goal_y) == (5.0, 1.0) and "controller restarted" in status.detail, status
        time.sleep(0.5)
        assert all(c.v == 0.0 and c.omega == 0.0 for t, c in peer.cmds[-5:])  # it does not drive on by itself
        assert json.loads(kept.read_text())["status"] == "failed"  # a second restart has nothing to report
        assert peer.goal(action="set", x=5.0, y=1.0).accepted  # sent again, it drives
        assert peer.wait_for(lambda: moving(peer))
    finally:
        peer.close()
        app.close()
        node.close()


def test_threads_keeping_a_record_at_once_each_write_it_whole(tmp_path):
    path, errors = tmp_path / "controller-goal.json", []

    def writer(i):
        for n in range(200):
            try:
                keep(path, {"writer": i, "n": n})
            except OSError as exc:
                errors.append(exc)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and json.loads(path.read_text())["n"] == 199
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left behind


def test_an_unreadable_latch_is_an_engaged_one(tmp_path):
    latch = tmp_path / "controller-estop.json"
    latch.write_text('{"engaged": tr')  # torn
    assert load_latch(latch).engaged and "unreadable" in load_latch(latch).reason
    assert not load_latch(tmp_path / "none.json").engaged


def test_the_latched_estop_is_published_from_the_start_and_at_once_on_change(stack):
    app, peer = stack
    # Before anyone pressed anything, the latch is known: released.
    assert peer.wait_for(lambda: peer.estop_states, timeout=2.0)
    assert not peer.estop_states[-1][1].engaged and peer.estop_states[-1][1].source == "controller"
    pressed = time.time()
    peer.estop.put(Estop(engaged=True, source="test", reason="button"))
    assert peer.wait_for(lambda: peer.estop_states[-1][1].engaged, timeout=1.0)
    first = next(t for t, m in peer.estop_states if m.engaged)
    assert first - pressed < 1.0 / app.settings.status_rate_hz  # on the change, not at the next period
    assert peer.estop_states[-1][1].reason == "button" and peer.estop_states[-1][1].source == "test"
    n = len(peer.estop_states)
    assert peer.wait_for(lambda: len(peer.estop_states) >= n + 2, timeout=2.0)  # and again, periodically
    assert all(m.engaged for _, m in peer.estop_states[n:])
    peer.estop.put(Estop(engaged=False, source="test"))
    assert peer.wait_for(lambda: not peer.estop_states[-1][1].engaged, timeout=1.0)


def test_operator_map_holds_the_remembered_ground_and_the_route(stack):
    import cv2

    app, peer = stack
    # A wall of mu 0 across x = 2..2.5 m, y in [-1.5, 1.5] on free ground: the route goes round it.
    wall = lambda x, y: np.where((x > 2.0) & (x < 2.5) & (np.abs(y) < 1.5), 0.0, 1.0).astype(np.float32)
    peer.traversability = image_message(wall, Pose3())
    assert peer.goal(action="set", x=5.0, y=0.0).accepted
    # round the wall, not through it (a map folded before the wall's may still show the straight route)
    around = lambda m: len(m.route) > 2 and np.abs(m.route[:, 1]).max() > 1.4
    assert peer.wait_for(lambda: any(around(m) for m in peer.operator_maps), timeout=10.0)
    m = next(m for m in reversed(peer.operator_maps) if around(m))
    levels = cv2.imdecode(np.frombuffer(m.png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert levels.shape == (m.rows, m.cols) and levels.dtype == np.uint8

    def level_at(x, y):
        col, row = round((x - m.origin_x) / m.resolution), round((y - m.origin_y) / m.resolution)
        return int(levels[row, col])

    assert level_at(2.25, 0.0) == 0  # the wall, seen: mu 0
    assert level_at(1.0, 0.0) == OperatorMap.MU_LEVELS  # free ground ahead, seen: mu 1
    assert level_at(-8.0, 0.0) == OperatorMap.UNSEEN  # behind the camera: unseen, not mu 0
    assert np.allclose(m.route[0], [0.0, 0.0], atol=m.resolution)
    assert np.linalg.norm(m.route[-1] - [5.0, 0.0]) < 0.3
    assert m.avoided.shape == (0, 3)
    app.optimizer.avoid(3.5, 0.0, 0.5)  # as the navigator does where the robot got entrapped
    assert peer.wait_for(lambda: len(peer.operator_maps[-1].avoided) == 1, timeout=3.0)
    assert np.allclose(peer.operator_maps[-1].avoided, [[3.5, 0.0, 0.5]])
    # Without a goal there is no route, and the ground stays.
    assert peer.goal(action="cancel").accepted
    n = len(peer.operator_maps)
    assert peer.wait_for(lambda: len(peer.operator_maps) > n and len(peer.operator_maps[-1].route) == 0, timeout=3.0)
    d = peer.diagnostics[-1].detail
    assert d["latency_targets_ms"] == {"solve": 50.0, "frame_to_cmd": 250.0}


@pytest.mark.parametrize("stack", [{"on_operator_lost": "continue"}, {"on_operator_lost": "stop"}], indirect=True,
                         ids=["continue", "stop"])
def test_losing_the_operator_continues_or_stops_by_setting(stack):
    app, peer = stack
    operator = Node("gateway", ServiceSettings(zenoh=peer.node.settings.zenoh))  # its health/gateway token
    try:
        assert peer.goal(action="set", x=5.0, y=0.0).accepted
        assert peer.wait_for(lambda: moving(peer))
    finally:
        operator.close()  # the token goes, as when the field link drops
    if app.settings.on_operator_lost == "stop":
        assert peer.wait_for(lambda: stopped(peer) and peer.statuses and peer.statuses[-1].status == "canceled")
        assert "operator lost" in peer.statuses[-1].detail
    else:
        time.sleep(1.0)
        assert moving(peer) and peer.goal(action="get").status.status == "active"


def test_commands_carry_the_frame_stamp_of_the_map_they_were_planned_on(stack):
    app, peer = stack
    assert all(c.source_stamp is None for _, c in peer.cmds)  # no goal: stopped, planned on nothing
    assert peer.goal(action="set", x=5.0, y=0.0).accepted
    assert peer.wait_for(lambda: moving(peer))
    tracking = [c for _, c in peer.cmds if c.mode == "tracking"]
    assert tracking and all(c.source_stamp in peer.map_sources for c in tracking)
    assert peer.wait_for(lambda: any("frame_to_cmd" in d.latencies_ms for d in peer.diagnostics), timeout=3.0)
    latency = next(d.latencies_ms["frame_to_cmd"] for d in reversed(peer.diagnostics) if "frame_to_cmd" in d.latencies_ms)
    # At least the maps' 100 ms from frame to map; never more than the oldest frame any map was made of.
    assert 100.0 <= latency < 1e3 * (time.time() - peer.map_sources[0])
    assert peer.diagnostics[-1].detail["rate_targets_hz"]["pub/cmd_vel"] == pytest.approx(20.0, rel=0.1)
    peer.maps_on.clear()  # state stays fresh, the map goes stale: one stop for a stale map
    assert peer.wait_for(lambda: stopped(peer), timeout=3.0)
    assert peer.cmds[-1][1].source_stamp is None
    assert peer.wait_for(lambda: peer.diagnostics[-1].counters.get("stops/stale_map") == 1, timeout=3.0)
