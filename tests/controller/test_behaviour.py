"""Navigator decisions without Zenoh: validation, stops on bad inputs, the progress watchdog."""
import numpy as np
import pytest

from common.messages import GoalRequest, Pose3
from controller_sim import bev_message, image_message, make_state
from services.controller.behaviour import Navigator
from services.controller.optimizer import MppiOptimizer
from services.controller.settings import ControllerSettings


@pytest.fixture
def nav():
    s = ControllerSettings(samples=128, device="cpu", max_goal_distance=20.0, recovery_timeout_s=2.0)
    return Navigator(s, MppiOptimizer(s, "cpu"))


@pytest.fixture
def open_map(nav):
    return nav.optimizer.prepare_map(bev_message(lambda x, y: np.ones_like(x, np.float32)))


def test_goal_validation_reasons(nav):
    here = make_state(0.0, 0.0, 0.0)
    assert "no state" in nav.request(GoalRequest(action="set", x=1.0, y=0.0), None).reason
    assert "max_goal_distance" in nav.request(GoalRequest(action="set", x=30.0, y=0.0), here).reason
    assert "x and y" in nav.request(GoalRequest(action="set", y=1.0), here).reason
    assert nav.status == "idle"
    reply = nav.request(GoalRequest(action="set", x=3.0, y=4.0), here)
    assert reply.accepted and reply.status.distance == pytest.approx(5.0)
    assert reply.status.status == "active" and nav.goal.tolerance == nav.settings.goal_tolerance


@pytest.mark.parametrize("case", ["estop", "stale state", "stale map", "no map", "initializing",
                                  "map from before a clock reset"])
def test_bad_inputs_stop_the_robot(nav, open_map, case):
    state = make_state(0.0, 0.0, 0.0)
    assert nav.request(GoalRequest(action="set", x=4.0, y=0.0), state).accepted
    assert nav.tick(0.0, state, 0.0, open_map, 0.0, False).mode == "tracking"
    if case == "initializing":
        state.status = "initializing"
    map_age = {"stale map": 1.1, "map from before a clock reset": -30.0}.get(case, 0.0)
    d = nav.tick(0.1, state, 0.9 if case == "stale state" else 0.0, None if case == "no map" else open_map,
                 map_age, case == "estop")
    assert (d.v, d.omega, d.mode) == (0.0, 0.0, "stopped")
    assert nav.status == "active"  # the goal stays; driving resumes when inputs are back
    assert nav.tick(0.2, make_state(0.0, 0.0, 0.0), 0.0, open_map, 0.0, False).mode == "tracking"


def test_a_map_may_be_older_than_a_pose_before_the_robot_stops(nav, open_map):
    """The map shows ground ahead, still valid a moment later; a pose that old is wrong already."""
    s = nav.settings
    assert s.stale_after_s < 0.8 < s.map_stale_after_s
    state = make_state(0.0, 0.0, 0.0)
    assert nav.request(GoalRequest(action="set", x=4.0, y=0.0), state).accepted
    assert nav.tick(0.0, state, 0.0, open_map, 0.8, False).mode == "tracking"
    assert nav.tick(0.1, state, 0.8, open_map, 0.0, False).mode == "stopped"


def test_no_progress_fails_but_stopped_time_does_not_count(nav, open_map):
    state = make_state(0.0, 0.0, 0.0)  # never moves
    assert nav.request(GoalRequest(action="set", x=4.0, y=0.0), state).accepted
    for k in range(15):
        nav.tick(0.1 * k, state, 0.0, open_map, 0.0, False)
    nav.tick(10.0, state, 0.0, open_map, 0.0, True)  # a long estop
    nav.tick(10.1, state, 0.0, open_map, 0.0, False)
    assert nav.status == "active"
    for k in range(25):
        d = nav.tick(10.2 + 0.1 * k, state, 0.0, open_map, 0.0, False)
    assert nav.status == "failed" and d.mode == "stopped"


def test_reached_and_cancel(nav, open_map):
    state = make_state(0.0, 0.0, 0.0)
    assert nav.request(GoalRequest(action="set", x=0.1, y=0.0, tolerance=0.2), state).accepted
    d = nav.tick(0.0, state, 0.0, open_map, 0.0, False)
    assert d.mode == "stopped" and nav.status == "reached" and d.status_changed
    assert not nav.request(GoalRequest(action="cancel"), state).accepted
    assert nav.request(GoalRequest(action="set", x=2.0, y=0.0), state).accepted
    assert nav.request(GoalRequest(action="cancel", client="op"), state).status.status == "canceled"
    assert nav.tick(0.1, state, 0.0, open_map, 0.0, False).mode == "stopped"


def test_a_low_traction_estimate_at_a_standstill_does_not_keep_the_robot_from_driving():
    # The estimator's mu is unobservable while the robot stands; after a start-up transient it can
    # sit far below the grass ahead. That estimate fills the near field the camera cannot see, and
    # must not read as "no feasible plan": the map shows good ground beyond it.
    s = ControllerSettings(samples=1024, device="cpu", seed=0)
    nav = Navigator(s, MppiOptimizer(s, "cpu"))
    state = make_state(0.0, 0.0, 0.0)
    state.mu = 0.1
    assert nav.request(GoalRequest(action="set", x=15.0, y=0.0), state).accepted
    grass_ahead = nav.optimizer.prepare_map(
        image_message(lambda x, y: np.full_like(x, 0.9, np.float32), Pose3(x=0.0, y=0.0, yaw=0.0)))
    decisions = [nav.tick(0.1 * k, state, 0.0, grass_ahead, 0.0, False) for k in range(20)]
    assert all(d.mode == "tracking" for d in decisions), [d.reason for d in decisions]
    assert decisions[-1].v > 0.5


@pytest.mark.parametrize("ahead_mu, drives", [(0.22, True), (0.03, False)])
def test_slow_ground_is_driven_and_obstacle_like_ground_is_not(ahead_mu, drives):
    # Snow is 0.28 in the sim and a learned model may read it lower in places; feasibility must
    # leave that to the traversability cost and keep "no feasible rollout" for obstacle-like ground.
    s = ControllerSettings(samples=1024, device="cpu", seed=0)
    nav = Navigator(s, MppiOptimizer(s, "cpu"))
    state = make_state(0.0, 0.0, 0.0)
    state.mu = 0.3
    assert nav.request(GoalRequest(action="set", x=15.0, y=0.0), state).accepted
    ahead = nav.optimizer.prepare_map(
        image_message(lambda x, y: np.full_like(x, ahead_mu, np.float32), Pose3(x=0.0, y=0.0, yaw=0.0)))
    modes = {nav.tick(0.1 * k, state, 0.0, ahead, 0.0, False).mode for k in range(10)}
    assert modes == ({"tracking"} if drives else {"recovery"}), modes
