"""Frames and projections (DESIGN.md: ENU world, base x-forward/z-up, optical camera z-forward/y-down).

Conventions used everywhere in the project:
- `T_a_b` is a 4x4 homogeneous transform that maps points expressed in frame b into frame a
  (so T_world_base is the robot's pose, T_base_camera the camera's mounting).
- The base frame's origin lies on the ground under the robot's centre, so the ground is z = 0
  in the base frame when the robot stands level.
- Pixel coordinates (u, v): u to the right, v down, the centre of pixel (0, 0) at (0, 0).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Rotation from the optical frame (z fwd, x right, y down) to a body-like frame (x fwd, y left, z up).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX (yaw, then pitch, then roll) as in REP 103."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def se3(rotation: np.ndarray, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return se3(R.T, -R.T @ t)


def pose_to_matrix(x: float, y: float, yaw: float, z: float = 0.0, roll: float = 0.0, pitch: float = 0.0):
    """T_world_base from a 2.5-D pose."""
    return se3(rpy_to_matrix(roll, pitch, yaw), (x, y, z))


def se2_compose(a, b):
    """(x, y, yaw) composition a * b."""
    ca, sa = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + ca * b[0] - sa * b[1], a[1] + sa * b[0] + ca * b[1], a[2] + b[2]])


def se2_inverse(a):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def camera_mount(forward: float, up: float, pitch_down: float, left: float = 0.0) -> np.ndarray:
    """T_base_camera for a camera looking forward and tilted down by `pitch_down` radians."""
    return se3(rot_y(pitch_down) @ R_BODY_OPTICAL, (forward, left, up))


@dataclass(frozen=True)
class PinholeCamera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @staticmethod
    def from_hfov(width: int, height: int, hfov_rad: float) -> "PinholeCamera":
        f = 0.5 * width / np.tan(0.5 * hfov_rad)
        return PinholeCamera(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same camera resampled to another image size (pixel centres stay aligned)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )

    def project(self, points_cam: np.ndarray):
        """Points [..., 3] in the optical frame -> (uv [..., 2], in_front mask)."""
        z = points_cam[..., 2]
        in_front = z > 1e-6
        zs = np.where(in_front, z, 1.0)
        u = self.fx * points_cam[..., 0] / zs + self.cx
        v = self.fy * points_cam[..., 1] / zs + self.cy
        return np.stack([u, v], axis=-1), in_front

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        u, v = uv[..., 0], uv[..., 1]
        return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    def rays(self) -> np.ndarray:
        """Unit-depth rays [H, W, 3] in the optical frame for every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, float)], axis=-1)

    def backproject(self, depth_m: np.ndarray) -> np.ndarray:
        """Depth image [H, W] in metres -> points [H, W, 3] in the optical frame."""
        return self.rays() * depth_m[..., None]


def nearest_pixels(h: int, w: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of an h x w image that a height x width nearest-neighbour resize takes: depth holes,
    labels and masks keep their values."""
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(int), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(int), w - 1)
    return rows, cols


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def world_to_pixels(points_world: np.ndarray, camera: PinholeCamera, T_world_base, T_base_camera):
    """World points [..., 3] -> (uv, visible) where visible = in front of the camera and inside the image."""
    T_cam_world = se3_inverse(T_world_base @ T_base_camera)
    uv, in_front = camera.project(transform_points(T_cam_world, points_world))
    return uv, in_front & camera.in_image(uv)


def pixels_to_ground(uv: np.ndarray, camera: PinholeCamera, T_world_base, T_base_camera, ground_z: float = 0.0,
                     normal=None):
    """Intersect pixel rays with the ground plane; returns (points [..., 3], hit mask).

    The plane is z = ground_z of the world, or, given `normal` (world frame, pointing up), the plane
    with that normal through the point ground_z under the base origin (the ground the robot stands
    on, tilted with it)."""
    T_world_base = np.asarray(T_world_base, np.float64)
    T_world_cam = T_world_base @ T_base_camera
    rays_cam = np.stack(
        [(uv[..., 0] - camera.cx) / camera.fx, (uv[..., 1] - camera.cy) / camera.fy, np.ones(uv.shape[:-1])], axis=-1
    )
    rays_w = rays_cam @ T_world_cam[:3, :3].T
    origin = T_world_cam[:3, 3]
    n = np.array([0.0, 0.0, 1.0]) if normal is None else np.asarray(normal, np.float64)
    on_plane = np.array([T_world_base[0, 3], T_world_base[1, 3], ground_z])
    towards = rays_w @ n
    hit = towards < -1e-9
    t = np.where(hit, float(n @ (on_plane - origin)) / np.where(hit, towards, -1.0), 0.0)
    return origin + rays_w * t[..., None], hit & (t > 0)


def bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """Sample image [H, W] at float pixel coordinates; `fill` outside the image."""
    h, w = image.shape[:2]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    u0, v0 = np.minimum(np.floor(uc).astype(int), w - 2), np.minimum(np.floor(vc).astype(int), h - 2)
    du, dv = uc - u0, vc - v0
    top = image[v0, u0] * (1 - du) + image[v0, u0 + 1] * du
    bottom = image[v0 + 1, u0] * (1 - du) + image[v0 + 1, u0 + 1] * du
    return np.where(inside, top * (1 - dv) + bottom * dv, fill)
