"""Camera test scenes for the traversability models and perception: analytic ray casting of a flat
ground with a box, and the ORFD real frames."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from common.geometry import PinholeCamera, camera_mount, se3, se3_inverse

CAMERA = PinholeCamera.from_hfov(424, 240, np.radians(87.0))
T_BASE_CAMERA = camera_mount(0.2, 0.5, np.radians(15.0))
BOX = (np.array([3.0, -0.4, 0.0]), np.array([3.6, 0.4, 0.5]))  # base-frame corners (m)


def render_box_scene(camera=CAMERA, T_base_camera=T_BASE_CAMERA, box=BOX, max_depth=20.0):
    """Depth (m, optical z; 0 = no return) of ground z = 0 plus an axis-aligned box, and a mask of box pixels."""
    rays = camera.rays().reshape(-1, 3) @ T_base_camera[:3, :3].T  # base frame, scaled so optical z = 1
    origin = T_base_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(rays[:, 2] < -1e-9, -origin[2] / rays[:, 2], np.inf)
        lo, hi = (box[0] - origin) / rays, (box[1] - origin) / rays
    t_near = np.nanmax(np.minimum(lo, hi), axis=1)
    t_far = np.nanmin(np.maximum(lo, hi), axis=1)
    t_box = np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf)
    t = np.minimum(t_ground, t_box)
    depth = np.where(t < max_depth, t, 0.0).reshape(camera.height, camera.width).astype(np.float32)
    on_box = (t_box < t_ground).reshape(camera.height, camera.width) & (depth > 0)
    return depth, on_box


def shared_dir() -> Path:
    env = os.environ.get("WAYFAST_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared"


ORFD = shared_dir() / "data" / "real" / "orfd"
# ORFD dense depth is stored KITTI-style, 1/256 m per unit (not mm): with 1/256 m the road at
# image row 480 is ~10 m away and ~3.2 m wide and the camera sits ~1.9 m above it (a roof
# mount); in mm the same road would be 0.8 m wide under a 0.5 m high camera.
ORFD_DEPTH_SCALE = 1.0 / 256.0
ORFD_CAMERA_HEIGHT = 1.9  # m; the calib has no mounting height, this is where the road plane puts it
# The calib's lidar frame has x right, y forward, z up; base is x forward, y left, z up.
R_BASE_LIDAR = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def orfd_stamps() -> list[str]:
    return sorted(p.stem for p in (ORFD / "image_data").glob("*.png"))


def load_orfd(stamp: str):
    """(rgb uint8 [720, 1280, 3], depth_m float32, PinholeCamera, T_base_camera) of one ORFD frame."""
    bgr = cv2.imread(str(ORFD / "image_data" / f"{stamp}.png"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(ORFD / "dense_depth" / f"{stamp}.png"), cv2.IMREAD_UNCHANGED)
    assert raw is not None and raw.dtype == np.uint16, "ORFD depth must be a uint16 PNG"
    calib = {}
    for line in (ORFD / "calib" / f"{stamp}.txt").read_text().splitlines():
        key, _, values = line.partition(":")
        calib[key.strip()] = np.array(values.split(), float)
    K = calib["cam_K"].reshape(3, 3)
    T_cam_lidar = calib["cam_RT"].reshape(4, 4)
    h, w = raw.shape
    camera = PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)
    T_base_lidar = se3(R_BASE_LIDAR, (0.0, 0.0, 0.0))
    T_base_camera = T_base_lidar @ se3_inverse(T_cam_lidar)
    T_base_camera[2, 3] += ORFD_CAMERA_HEIGHT
    return bgr[..., ::-1].copy(), raw.astype(np.float32) * ORFD_DEPTH_SCALE, camera, T_base_camera
