"""The real optimizer and navigator in closed loop with common.robot_model on synthetic worlds."""
import math

import numpy as np
import pytest
import torch

from controller_sim import box_world, disk_world, drive, make_state
from services.controller.optimizer import MppiOptimizer
from services.controller.settings import ControllerSettings

torch.manual_seed(0)


@pytest.mark.parametrize("map_kind", ["bev", "image"])
def test_goes_around_an_obstacle_disk(map_kind):
    path, modes, nav = drive(disk_world(2.5, 0.0, 0.6), (0.0, 0.0, 0.0), (5.0, 0.0), map_kind)
    assert nav.status == "reached", nav.detail
    clearance = np.hypot(path[:, 0] - 2.5, path[:, 1]).min() - 0.6
    assert clearance > 0.2, clearance


def test_detours_around_a_low_mu_strip():
    x0, x1, y0, y1 = 2.0, 3.0, -0.5, 4.0
    path, modes, nav = drive(box_world(x0, x1, y0, y1, 0.35), (0.0, 0.0, 0.0), (5.0, 0.0), "bev")
    assert nav.status == "reached", nav.detail
    in_strip = (path[:, 0] >= x0) & (path[:, 0] <= x1) & (path[:, 1] >= y0)
    assert not in_strip.any(), path[in_strip]


def test_without_the_strip_it_drives_straight():
    path, modes, nav = drive(lambda x, y: np.ones_like(x, np.float32), (0.0, 0.0, 0.0), (5.0, 0.0), "bev")
    assert nav.status == "reached"
    assert np.abs(path[:, 1]).max() < 0.25
    assert len(path) < 90  # about v_max


def test_goal_behind_turns_in_place_then_reaches_it():
    path, modes, nav = drive(lambda x, y: np.ones_like(x, np.float32), (0.0, 0.0, 0.0), (-3.0, 0.5), "image")
    assert nav.status == "reached", nav.detail
    assert modes[0] == "recovery"
    turned = modes.index("tracking")
    assert np.hypot(path[: turned + 1, 0], path[: turned + 1, 1]).max() < 0.05  # rotated on the spot
    assert path[:, 0].max() < 0.2


def test_walled_in_robot_reports_failed_after_the_recovery_timeout():
    settings = ControllerSettings(samples=256, device="cpu", recovery_timeout_s=3.0)
    world = lambda x, y: np.where(np.hypot(x, y) > 0.7, 0.0, 1.0).astype(np.float32)  # a pit of mu = 0 all around
    path, modes, nav = drive(world, (0.0, 0.0, 0.0), (3.0, 0.0), "bev", settings, seconds=8.0)
    assert nav.status == "failed" and "no progress" in nav.detail, nav.detail
    assert np.hypot(path[-1, 0], path[-1, 1]) < 0.7


def test_optimizer_is_seeded_and_respects_limits_without_a_map():
    s = ControllerSettings(samples=512, device="cpu", seed=3)
    a, b = MppiOptimizer(s, "cpu"), MppiOptimizer(s, "cpu")
    for _ in range(5):
        ca, pa = a.step((0.0, 0.0, 0.0), None, (4.0, 1.0), 1.0)
        cb, pb = b.step((0.0, 0.0, 0.0), None, (4.0, 1.0), 1.0)
    assert ca == cb
    assert s.v_min <= ca[0] <= s.v_max and abs(ca[1]) <= s.omega_max
    assert pa.trajectory.shape == (s.horizon + 1, 3) and pa.controls.shape == (s.horizon, 2)
    assert pa.rollouts.shape == (s.rollouts_published, s.horizon + 1, 3) and pa.feasible
    assert math.atan2(pa.trajectory[-1, 1], pa.trajectory[-1, 0]) > 0  # heads toward the goal's side
    # Acceleration limit from standstill: the first command changes v by at most accel_max * dt.
    fresh = MppiOptimizer(s, "cpu")
    (v, omega), _ = fresh.step(make_state(0.0, 0.0, 0.0), None, (4.0, 0.0), 1.0, plan=False)
    assert abs(v) <= s.accel_max * s.dt + 1e-6 and abs(omega) <= s.alpha_max * s.dt + 1e-6
