"""The local minima of `wayfast bench traps`, each in closed loop (the real optimizer and navigator,
common.robot_model's robot): solved with today's controller, not with the one before it knew them
(traps.BASELINE), which stood still there and said all was well."""
import math

import numpy as np
import pytest

from common.messages import GoalRequest
from services.controller import traps
from services.controller.behaviour import Navigator
from services.controller.maps import GridMuMap
from services.controller.optimizer import MppiOptimizer
from services.controller.settings import ControllerSettings

SAMPLES = 1024


def settings(**changes) -> ControllerSettings:
    return ControllerSettings(**{"samples": SAMPLES, "device": "cpu", **changes})


def world(situation: str, index: int = 0) -> traps.World:
    seed = 1000 * list(traps.SITUATIONS).index(situation) + index
    return traps.SITUATIONS[situation](np.random.default_rng(seed), seed)


@pytest.mark.parametrize("situation", ["ridge", "slow_goal"])
def test_the_old_controller_stands_still_there_without_a_word(situation):
    """In two worlds: in one of them it may creep about rather than stand, as its noise draws fall."""
    missions = [traps.run_mission(world(situation, i), settings(**traps.BASELINE)) for i in range(2)]
    assert not any(m.reached for m in missions), missions
    assert sum(m.stalls_silent for m in missions) > 0 and sum(m.stalls_reported for m in missions) == 0


@pytest.mark.parametrize("situation", [name for name in traps.SITUATIONS if name != "deep_snow"])  # its own test below
def test_each_trap_is_driven_through_to_the_goal(situation):
    m = traps.run_mission(world(situation), settings())
    assert m.reached, (m.status, m.detail, m.final_distance)
    assert m.stalls_silent == 0


@pytest.mark.parametrize("baseline", [False, True])
def test_the_plan_ends_inside_the_goal_radius_on_slow_ground(baseline):
    """A goal 0.8 m ahead on mu 0.3 ground, within the horizon's reach (0.9 m): the plan ends inside
    the goal's 0.3 m; the old controller's plan parked over half a metre short."""
    s = settings(**traps.BASELINE) if baseline else settings()
    optimizer = MppiOptimizer(s, "cpu")
    grid = GridMuMap.from_array(np.full((81, 81), 0.3, np.float32), (-10.0, -10.0), 0.25)
    for _ in range(15):
        _, plan = optimizer.step((0.0, 0.0, 0.0), grid, (0.8, 0.0), 1.0, tolerance=0.3)
    short = math.hypot(plan.trajectory[-1, 0] - 0.8, plan.trajectory[-1, 1])
    assert (short > 0.5) if baseline else (short < 0.3), short


def test_a_robot_that_cannot_move_backs_out_and_fails_stuck_long_before_the_watchdog():
    """The map shows good ground, but the robot is sunk to its chassis (truth mu ~0 where it stands,
    forward and back): it is commanded forward and does not move, reverses and does not move either."""
    w = world("slow_goal")
    w.mu = w.mu.copy()
    map_mu = w.mu.copy()
    r, c = w.cell(0.0, 0.0)
    w.mu[r - 1:r + 2, c - 1:c + 2] = 1e-3  # not an obstacle cell for the harness, yet no motion
    s = settings(recovery_timeout_s=60.0)
    optimizer = MppiOptimizer(s, "cpu")
    nav = Navigator(s, optimizer)
    mu_map = GridMuMap.from_array(map_mu, w.origin, w.resolution)
    pose = np.array(w.start)
    assert nav.request(GoalRequest(action="set", x=w.goal[0], y=w.goal[1]), traps._state(pose, w, 0.0)).accepted
    modes, period = [], 0.1
    for k in range(400):
        d = nav.tick(k * period, traps._state(pose, w, k * period), 0.0, mu_map, 0.0, False)
        modes.append((d.mode, d.v))
        if nav.status != "active":
            break
        mu, nu = w.at(*pose[:2])
        pose = pose + period * np.array([mu * d.v * math.cos(pose[2]), mu * d.v * math.sin(pose[2]), nu * d.omega])
    assert any(mode == "recovery" and v < 0 for mode, v in modes), "never backed out"
    assert nav.status == "failed" and nav.detail.startswith("stuck") and "backing out moved it 0.00 m" in nav.detail
    assert k * period < s.entrapped_after_s + s.backout_timeout_s + 1.0 < s.recovery_timeout_s


def entries(path: np.ndarray, w: traps.World) -> int:
    """How many times the robot's centre went into deep snow."""
    inside = np.array([w.deep[w.cell(x, y)] for x, y, _ in path])
    return int(inside[0]) + int(np.sum(inside[1:] & ~inside[:-1]))


def test_entrapped_in_deep_snow_it_backs_out_once_and_goes_round_where_it_got_stuck():
    w = world("deep_snow")
    m = traps.run_mission(w, settings())
    assert m.reached and m.backouts == 1 and m.stalls_silent == 0, (m.status, m.detail)
    assert entries(m.path, w) == 1  # the route and MPPI's map treated where it got stuck as blocked
    without = traps.run_mission(w, settings(backout_tries=0))
    assert not without.reached and without.detail.startswith("stuck: entrapped") and "no back-out" in without.detail


def test_deep_snow_across_the_whole_way_is_tried_once_then_the_goal_fails_stuck():
    mu, xs, ys = traps._grid(-6.0, -12.0, 20.0, 12.0, 0.25)
    band = (xs >= 3.0) & (xs <= 6.0)
    mu[band] = 0.9
    w = traps.World("deep_band", 0, mu, None, (-6.0, -12.0), 0.25, (0.0, 0.0, 0.0), (10.0, 0.5), deep=band)
    m = traps.run_mission(w, settings())
    assert m.status == "failed" and m.backouts == 1, (m.status, m.detail)
    assert m.detail.startswith("stuck: entrapped") and "after 1 back-out" in m.detail, m.detail
    assert entries(m.path, w) == 2


def test_an_estimate_that_sits_at_zero_while_the_robot_drives_is_not_entrapment():
    """A start-up transient (mu is unobservable until the robot moves): the estimate says 0 for 4 s
    while the robot drives on firm ground; it is not backed out."""
    w = world("slow_goal")
    s = settings()
    optimizer = MppiOptimizer(s, "cpu")
    nav = Navigator(s, optimizer)
    mu_map = GridMuMap.from_array(w.mu, w.origin, w.resolution)
    pose = np.array(w.start)
    assert nav.request(GoalRequest(action="set", x=w.goal[0], y=w.goal[1]), traps._state(pose, w, 0.0)).accepted
    period, forward = 0.1, 0
    for k in range(40):
        d = nav.tick(k * period, traps._state(pose, w, k * period, (0.0, 1.0)), 0.0, mu_map, 0.0, False)
        assert not (d.mode == "recovery" and d.v < 0) and nav.status == "active", (k, nav.detail)
        forward += d.v >= s.entrapped_command_v
        pose = traps.step_numpy(pose, np.array([d.v, d.omega]), *w.at(*pose[:2]), period)
    assert forward > 20 and nav.backouts == 0
