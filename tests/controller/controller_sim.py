"""Closed-loop driving for controller tests: the real optimizer and navigator, the robot integrated with
common.robot_model, traversability maps made from a synthetic world mu(x, y)."""
from __future__ import annotations

import math

import numpy as np

from common.geometry import PinholeCamera, camera_mount, pixels_to_ground, pose_to_matrix
from common.messages import CameraInfo, GoalRequest, Pose3, State, TraversabilityMap
from common.robot_model import step_numpy
from services.controller.behaviour import Navigator
from services.controller.optimizer import MppiOptimizer
from services.controller.settings import ControllerSettings

TEST_CAMERA = PinholeCamera.from_hfov(106, 60, math.radians(87.0))
TEST_MOUNT = camera_mount(forward=0.3, up=0.6, pitch_down=math.radians(25.0))


def disk_world(cx: float, cy: float, radius: float, inside: float = 0.0):
    return lambda x, y: np.where(np.hypot(x - cx, y - cy) <= radius, inside, 1.0).astype(np.float32)


def box_world(x0: float, x1: float, y0: float, y1: float, inside: float):
    return lambda x, y: np.where((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1), inside, 1.0).astype(np.float32)


def bev_message(world, x0=-6.0, y0=-6.0, size=12.0, resolution=0.05) -> TraversabilityMap:
    n = int(round(size / resolution)) + 1
    xs, ys = np.meshgrid(x0 + resolution * np.arange(n), y0 + resolution * np.arange(n))
    return TraversabilityMap(kind="bev", mu=world(xs, ys), origin_x=x0, origin_y=y0, resolution=resolution)


def image_message(world, pose: Pose3, camera: PinholeCamera = TEST_CAMERA, mount=TEST_MOUNT,
                  max_range: float = 5.0, stamp: float = 0.0) -> TraversabilityMap:
    """What a perfect perception would publish from `pose`: the world's mu at each pixel's ground point."""
    T_world_base = pose_to_matrix(pose.x, pose.y, pose.yaw)
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    ground, hit = pixels_to_ground(np.stack([u, v], -1), camera, T_world_base, mount)
    mu = np.where(hit, world(ground[..., 0], ground[..., 1]), 0.0).astype(np.float32)
    info = CameraInfo(fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy, width=camera.width,
                      height=camera.height)
    msg = TraversabilityMap(kind="image", mu=mu, camera=info, T_base_camera=mount, pose=pose, max_range=max_range,
                            source_stamp=stamp)
    msg.header.stamp = stamp
    return msg


def make_state(x: float, y: float, yaw: float, stamp: float = 0.0) -> State:
    s = State(pose=Pose3(x=x, y=y, yaw=yaw), covariance=np.eye(6))
    s.header.stamp = stamp
    return s


def drive(world, start, goal, map_kind: str, settings: ControllerSettings | None = None, seconds: float = 25.0,
          nu: float = 1.0):
    """Run the loop at the control rate; returns (path [N, 3], modes, navigator)."""
    settings = settings or ControllerSettings(samples=1024, device="cpu", seed=0)
    optimizer = MppiOptimizer(settings, "cpu")
    nav = Navigator(settings, optimizer)
    pose = np.array(start, dtype=float)
    reply = nav.request(GoalRequest(action="set", x=goal[0], y=goal[1]), make_state(*pose))
    assert reply.accepted, reply.reason
    bev = optimizer.prepare_map(bev_message(world)) if map_kind == "bev" else None
    period = 1.0 / settings.control_rate_hz
    substeps = 5
    path, modes = [pose.copy()], []
    for k in range(int(seconds / period)):
        state = make_state(*pose, stamp=k * period)
        mu_map = bev if bev is not None else optimizer.prepare_map(
            image_message(world, Pose3(x=pose[0], y=pose[1], yaw=pose[2]), stamp=k * period))
        d = nav.tick(k * period, state, 0.0, mu_map, 0.0, False)
        modes.append(d.mode)
        if nav.status != "active":
            break
        for _ in range(substeps):
            mu = float(world(np.array(pose[0]), np.array(pose[1])))
            pose = step_numpy(pose, np.array([d.v, d.omega]), mu, nu, period / substeps)
        path.append(pose.copy())
    return np.array(path), modes, nav
