"""The route (time to the goal over the map) takes MPPI around what its horizon cannot see past."""
import math

import numpy as np
import pytest
from controller_sim import drive, image_message

from common.messages import Pose3, TraversabilityMap
from common.robot_model import step_numpy
from services.controller.cost_to_go import time_to_goal
from services.controller.maps import MU, VALID, GridMuMap
from services.controller.optimizer import MppiOptimizer
from services.controller.settings import ControllerSettings


def _walled(n=121, res=0.1, half_width=3.0):
    """A 12 m grid around (0, 0), all grass but for a wall across x = 2.5 m, |y| < half_width."""
    mu = np.full((n, n), 0.95, np.float32)
    coords = np.arange(n) * res - 6.0
    rows = np.abs(coords) < half_width
    cols = np.abs(coords - 2.5) < 0.25
    mu[np.ix_(rows, cols)] = 0.0
    return mu


def test_time_to_goal_goes_around_a_wall():
    mu = _walled()
    ctg = time_to_goal(mu, np.ones_like(mu, bool), (-6.0, -6.0), 0.1, (20.0, 0.0), 1.0, 0.7, 0.2, 0.02)
    carrot = ctg.carrot((0.0, 0.0), (20.0, 0.0), 3.0)
    assert abs(carrot[1]) > 1.5  # heads for an end of the wall, not into it
    inflated = time_to_goal(mu, np.ones_like(mu, bool), (-6.0, -6.0), 0.1, (20.0, 0.0), 1.0, 0.7, 0.2, 0.02,
                            inflation=0.7)
    # the inflated route passes the wall's end (y = 3) with room for the robot
    passing = [inflated.carrot((0.0, 0.0), (20.0, 0.0), d) for d in np.arange(0.5, 8.0, 0.25)]
    at_wall = [p for p in passing if abs(p[0] - 2.5) < 0.3]
    assert at_wall and min(abs(p[1]) for p in at_wall) > 3.0 + 0.6
    assert ctg.seconds[ctg.cell((4.0, 0.0))] < ctg.seconds[ctg.cell((0.0, 0.0))]
    # without the wall, the carrot lies on the straight line
    open_ctg = time_to_goal(np.full_like(mu, 0.95), np.ones_like(mu, bool), (-6.0, -6.0), 0.1, (20.0, 0.0), 1.0,
                            0.7, 0.2, 0.02)
    assert abs(open_ctg.carrot((0.0, 0.0), (20.0, 0.0), 3.0)[1]) < 0.2


def _wall(low: float, high: float, n=121, res=0.1):
    mu = np.full((n, n), 0.95, np.float32)
    coords = np.arange(n) * res - 6.0
    mu[np.ix_((coords > low) & (coords < high), np.abs(coords - 2.5) < 0.25)] = 0.0
    return mu


def test_a_route_keeps_its_side_of_a_wall_unless_the_other_is_clearly_faster():
    args = ((-6.0, -6.0), 0.1, (20.0, 0.0), 1.0, 0.7, 0.2, 0.02)
    side = lambda ctg: math.copysign(1.0, ctg.carrot((0.0, 0.0), (20.0, 0.0), 3.0)[1])
    seen = np.ones((121, 121), bool)
    north = time_to_goal(_wall(-3.4, 3.0), seen, *args)  # the wall's north end is the nearer one
    assert side(north) > 0
    last = north.polyline((0.0, 0.0), (20.0, 0.0), 20.0)
    # The view changes and the south end is now a little nearer: the route stays north of the wall ...
    slightly = _wall(-3.0, 3.4)
    assert side(time_to_goal(slightly, seen, *args)) < 0
    assert side(time_to_goal(slightly, seen, *args, keep=last, keep_pace=0.8)) > 0
    # ... until the south way is clearly faster.
    assert side(time_to_goal(_wall(-1.0, 5.9), seen, *args, keep=last, keep_pace=0.8)) < 0


def test_goal_inside_the_grid_is_where_the_route_ends():
    mu = np.full((61, 61), 0.9, np.float32)
    ctg = time_to_goal(mu, np.ones_like(mu, bool), (-3.0, -3.0), 0.1, (1.0, 2.0), 1.0, 0.7, 0.2, 0.02)
    assert ctg.seconds[ctg.cell((1.0, 2.0))] == 0.0
    assert np.allclose(ctg.carrot((0.0, 0.0), (1.0, 2.0), 100.0), (1.0, 2.0))
    assert math.isclose(ctg.seconds[ctg.cell((0.0, 0.0))], math.hypot(1, 2) / 0.9, rel_tol=0.1)


@pytest.mark.parametrize("route", [True, False])
def test_mppi_drives_around_a_wall_across_the_line_to_the_goal(route):
    s = ControllerSettings(samples=1024, seed=3, route=route)
    opt = MppiOptimizer(s, device="cpu")
    truth = GridMuMap(_walled(), -6.0, -6.0, 0.1)
    seen = opt.prepare_map(TraversabilityMap(kind="bev", mu=_walled(), origin_x=-6.0, origin_y=-6.0, resolution=0.1))
    x = np.array([0.0, 0.0, 0.0])
    for _ in range(120):
        (v, omega), _ = opt.step(x, seen, (20.0, 0.0))
        mu = float(truth.sample(x[None, :2])[0, 0])
        x = step_numpy(x, np.array([v, omega]), mu, 1.0, s.dt)
        if x[0] > 3.5:
            break
    # without the route, MPPI's 3 s horizon stops in front of the wall
    assert (x[0] > 3.5) == route, f"route={route}: at {x}"


@pytest.mark.parametrize("route", [True, False])
def test_navigator_goes_round_a_wall_it_sees_only_through_the_camera(route):
    """A 6 m wall 4 m ahead, across the line to a goal 8 m away, seen in image-space maps: the route
    takes the robot round an end of it (away from the goal for a while, which the watchdog must
    allow); without it the robot stalls in front of the wall and the watchdog fails the mission."""
    def world(x, y):
        return np.where((np.abs(x - 4.0) < 0.2) & (np.abs(y) < 3.0), 0.0, 0.95).astype(np.float32)

    s = ControllerSettings(samples=1024, device="cpu", seed=0, route=route, recovery_timeout_s=10.0)
    path, _, nav = drive(world, (0.0, 0.0, 0.0), (8.0, 0.0), "image", s, seconds=40.0)
    clearance = np.hypot(np.maximum(np.abs(path[:, 0] - 4.0) - 0.2, 0), np.maximum(np.abs(path[:, 1]) - 3.0, 0))
    if route:
        assert nav.status == "reached", (nav.detail, path[-1])
        assert clearance.min() > 0.8 * s.footprint_radius, path[clearance.argmin()]
    else:
        # stopped at the wall, not through it: its mu = 0 holds the robot's centre at the face, 3.80 or
        # 3.81 m by the CPU's rounding (AVX-512 or not)
        assert nav.status == "failed" and path[:, 0].max() < 4.0, (nav.detail, path[-1])


def test_an_avoided_disc_blocks_the_route_and_mppi_map_until_a_new_goal_forgets_it():
    """Where the robot got entrapped: in the route at once, in every map MPPI samples (image maps through
    the memory, grids given to `step`), never in the route's memory of what the camera saw."""
    optimizer = MppiOptimizer(ControllerSettings(samples=256, device="cpu"), "cpu")
    grass = lambda x, y: np.full_like(x, 0.95, np.float32)  # noqa: E731
    optimizer.prepare_map(image_message(grass, Pose3(x=0.0, y=0.0, yaw=0.0), stamp=1.0))
    straight = optimizer.update_route((8.0, 0.0), (0.0, 0.0)).polyline((0.0, 0.0), (8.0, 0.0), 6.0)
    assert np.abs(straight[:, 1]).max() < 0.3

    optimizer.avoid(3.0, 0.0, 1.0)
    around = optimizer.update_route((8.0, 0.0), (0.0, 0.0)).polyline((0.0, 0.0), (8.0, 0.0), 6.0)
    assert np.hypot(around[:, 0] - 3.0, around[:, 1]).min() > 1.0
    memory_map = optimizer.prepare_map(image_message(grass, Pose3(x=0.0, y=0.0, yaw=0.0), stamp=1.2))
    grid = GridMuMap.from_array(np.full((81, 81), 0.95, np.float32), (-4.0, -4.0), 0.1)
    _, plan = optimizer.step((0.0, 0.0, 0.0), grid, (8.0, 0.0), 1.0)
    for lookup in (memory_map, optimizer._avoiding(optimizer.prepare_map(grid))):
        mu, valid = lookup.sample(np.array([[3.0, 0.0], [3.0, 0.9], [3.0, 1.2]]))[[MU, VALID]].numpy()
        assert np.allclose(mu[:2], 0.0) and np.all(valid[:2] == 1.0) and mu[2] > 0.9
    mu, remembered, origin, resolution = optimizer.remembered_ground()
    col, row = np.round((np.array([3.0, 0.0]) - origin) / resolution).astype(int)
    assert remembered[row, col] and mu[row, col] > 0.9  # what the camera saw, unpainted
    assert np.hypot(plan.trajectory[:, 0] - 3.0, plan.trajectory[:, 1]).min() > 1.0

    optimizer.forget_avoided()
    again = optimizer.update_route((8.0, 0.0), (0.0, 0.0)).polyline((0.0, 0.0), (8.0, 0.0), 6.0)
    assert np.abs(again[:, 1]).max() < 0.3
    fresh = optimizer.prepare_map(image_message(grass, Pose3(x=0.0, y=0.0, yaw=0.0), stamp=1.4))
    assert float(fresh.sample(np.array([[3.0, 0.0]]))[MU]) > 0.9
