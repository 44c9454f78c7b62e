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
    m = traps.run_mission(world(situation), settings(**traps.BASELINE))
    assert not m.reached, m
    assert m.stalls_silent > 0 and m.stalls_reported == 0


@pytest.mark.parametrize("situation", list(traps.SITUATIONS))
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


def test_a_robot_that_cannot_move_is_reported_stalled_and_fails_long_before_the_watchdog():
    """The map shows good ground, but the robot is sunk to its chassis (truth mu = 0 where it stands):
    it is commanded forward and does not move."""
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
    reasons, period = [], 0.1
    for k in range(400):
        d = nav.tick(k * period, traps._state(pose, w, k * period), 0.0, mu_map, 0.0, False)
        if d.plan is not None and d.plan.stalled:
            reasons.append(d.plan.stalled)
        if nav.status != "active":
            break
        mu, nu = w.at(*pose[:2])
        pose = pose + period * np.array([mu * d.v * math.cos(pose[2]), mu * d.v * math.sin(pose[2]), nu * d.omega])
    assert reasons and "without moving" in reasons[0], reasons[:3]
    assert nav.status == "failed" and "stalled" in nav.detail, nav.detail
    assert k * period < s.stall_window_s + s.stall_timeout_s + 2.0 < s.recovery_timeout_s


def test_a_hand_built_grid_keeps_the_route_on():
    """A GridMuMap made from numpy and given to step straight away is prepared there: the route runs
    round the wall, and the footprint's statistics are the optimizer's."""
    mu = np.ones((41, 41), np.float32)
    mu[10:31, 24:26] = 0.0  # a wall across the line to the goal, x = 2.0-2.5 m
    s = settings()
    optimizer = MppiOptimizer(s, "cpu")
    grid = GridMuMap.from_array(mu, (-10 * 0.25, -20 * 0.25), 0.25)
    optimizer.step((0.0, 0.0, 0.0), grid, (5.0, 0.0), 1.0)
    assert optimizer.route is not None
    path = optimizer.route.polyline((0.0, 0.0), (5.0, 0.0), 20.0)
    assert np.abs(path[:, 1]).max() > 2.0  # round the wall's end, not through it


def test_a_grid_larger_than_the_route_memory_is_folded_again_round_the_robot():
    s = settings(samples=256)
    optimizer = MppiOptimizer(s, "cpu")
    field = GridMuMap.from_array(np.ones((41, 401), np.float32), (0.0, -5.0), 0.25)  # 100 m x 10 m
    optimizer.step((5.0, 0.0, 0.0), field, (85.0, 0.0), 1.0)
    assert optimizer.route_memory.origin[0] < 5.0
    optimizer.step((70.0, 0.0, 0.0), field, (85.0, 0.0), 1.0)
    assert abs(optimizer.route_memory.origin[0] + s.route_memory_size / 2 - 70.0) < 1.0
    row, col = optimizer.route.cell((70.0, 0.0))
    assert 0 < col < optimizer.route.seconds.shape[1] - 1  # the robot is inside the route's grid
    assert optimizer.route.seconds[row, col] < 20.0  # 15 m of the field to go at 1 m/s, not unknown ground


def test_the_optimizer_sets_its_own_threads():
    import torch

    before = torch.get_num_threads()
    try:
        MppiOptimizer(settings(threads=1), "cpu")
        assert torch.get_num_threads() == 1
        assert MppiOptimizer(settings(threads=1), "cpu").threads == 1
    finally:
        torch.set_num_threads(before)
