"""Depth-only baselines: the LiDAR-like geometric rule and blind pursuit, in plain numpy.

geometric: back-project the depth image into the base frame (camera intrinsics and
T_base_camera), fit the ground plane by RANSAC on the low points (refined by least squares on
its inliers), then mu = 0 for points higher than a step above that plane and for the near side
of depth discontinuities the plane does not explain, mu = 1 for the rest of the measured ground
within range. Pixels without depth, and beyond range, get mu = 0: the baseline vouches only for
ground it measured, like a LiDAR costmap that treats unknown cells as lethal.

blind: mu = 1 wherever the pixel's ray meets the ground plane z = 0 of the base frame within
range (below the horizon), 0 elsewhere; it ignores what the camera sees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import PinholeCamera, pixels_to_ground, transform_points


@dataclass(frozen=True)
class GeometricParams:
    max_range: float = 5.0  # m, horizontal distance from the base origin (the sim camera sees depth to 5 m)
    step_height: float = 0.15  # m above the ground plane that the robot cannot climb
    ground_band: float = 0.5  # m: points within this of the base frame's z = 0 are ground candidates
    inlier_tolerance: float = 0.05  # m, RANSAC inlier distance
    max_tilt_deg: float = 25.0  # ground normals further than this from base z are rejected
    ransac_iterations: int = 64
    ransac_points: int = 3000
    min_ground_points: int = 50
    discontinuity_ratio: float = 0.1  # depth jump (fraction of depth) beyond what the plane predicts
    discontinuity_plane_factor: float = 2.0
    seed: int = 0


@dataclass(frozen=True)
class GroundPlane:
    normal: np.ndarray  # unit, base frame, pointing up
    offset: float  # height of a point p above the plane: normal @ p + offset
    inliers: int
    fitted: bool  # False: too few candidates, the base frame's z = 0 was used

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset


FLAT = GroundPlane(np.array([0.0, 0.0, 1.0]), 0.0, 0, False)


def fit_ground_plane(points: np.ndarray, p: GeometricParams, rng: np.random.Generator) -> GroundPlane:
    """RANSAC plane through ground candidates [N, 3] (base frame), then least squares on the inliers."""
    if len(points) < p.min_ground_points:
        return FLAT
    sample = points[rng.choice(len(points), min(len(points), p.ransac_points), replace=False)]
    triples = sample[rng.integers(0, len(sample), size=(p.ransac_iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-9
    normals = normals[ok] / norms[ok, None]
    normals *= np.sign(normals[:, 2:3] + 1e-12)
    triples = triples[ok]
    upright = normals[:, 2] >= np.cos(np.radians(p.max_tilt_deg))
    if not upright.any():
        return FLAT
    normals, triples = normals[upright], triples[upright]
    offsets = -np.einsum("ij,ij->i", normals, triples[:, 0])
    counts = (np.abs(sample @ normals.T + offsets) < p.inlier_tolerance).sum(axis=0)
    best = int(np.argmax(counts))
    inliers = points[np.abs(points @ normals[best] + offsets[best]) < p.inlier_tolerance]
    if len(inliers) < p.min_ground_points:
        return FLAT
    centroid = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centroid, full_matrices=False)[2][-1]
    normal = normal * np.sign(normal[2])
    if normal[2] < np.cos(np.radians(p.max_tilt_deg)):
        normal = normals[best]
    return GroundPlane(normal, float(-normal @ centroid), len(inliers), True)


def ground_depth(camera: PinholeCamera, T_base_camera: np.ndarray, plane: GroundPlane) -> np.ndarray:
    """Depth (optical z, m) at which every pixel's ray meets the plane; inf where it never does."""
    rays_base = camera.rays() @ T_base_camera[:3, :3].T
    origin_height = float(plane.normal @ T_base_camera[:3, 3] + plane.offset)
    down = rays_base @ plane.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origin_height / down
    return np.where((down < -1e-9) & (t > 0), t, np.inf)


def discontinuities(depth: np.ndarray, expected: np.ndarray, p: GeometricParams) -> np.ndarray:
    """Mask of the nearer pixel of each 4-neighbour pair whose depth jump the ground plane does not explain."""
    mask = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        a = depth.take(range(depth.shape[axis] - 1), axis=axis)
        b = depth.take(range(1, depth.shape[axis]), axis=axis)
        ea = expected.take(range(expected.shape[axis] - 1), axis=axis)
        eb = expected.take(range(1, expected.shape[axis]), axis=axis)
        with np.errstate(invalid="ignore"):
            explained = p.discontinuity_plane_factor * np.abs(ea - eb)
        explained = np.where(np.isfinite(explained), explained, np.inf)
        jump = (a > 0) & (b > 0) & (np.abs(a - b) > p.discontinuity_ratio * np.minimum(a, b) + explained)
        near_a, near_b = jump & (a < b), jump & (b <= a)
        if axis == 0:
            mask[:-1] |= near_a
            mask[1:] |= near_b
        else:
            mask[:, :-1] |= near_a
            mask[:, 1:] |= near_b
    return mask


def geometric_mu(depth_m: np.ndarray, camera: PinholeCamera, T_base_camera: np.ndarray,
                 p: GeometricParams = GeometricParams()) -> tuple[np.ndarray, GroundPlane]:
    """mu [H, W] float32 in {0, 1} from a depth image in metres (0 = no return), and the fitted plane."""
    depth = np.asarray(depth_m, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    depth = np.where(valid, depth, 0.0)
    points = transform_points(T_base_camera, camera.backproject(depth))
    in_range = valid & (np.hypot(points[..., 0], points[..., 1]) <= p.max_range)
    candidates = in_range & (np.abs(points[..., 2]) < p.ground_band)
    plane = fit_ground_plane(points[candidates], p, np.random.default_rng(p.seed))
    height = plane.height(points)
    blocked = (height > p.step_height) | discontinuities(depth, ground_depth(camera, T_base_camera, plane), p)
    return (in_range & ~blocked).astype(np.float32), plane


def blind_mu(camera: PinholeCamera, T_base_camera: np.ndarray, max_range: float) -> np.ndarray:
    """1 where the pixel's ray meets the base frame's ground plane within max_range, else 0."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    points, hit = pixels_to_ground(np.stack([u, v], axis=-1), camera, np.eye(4), T_base_camera)
    return (hit & (np.hypot(points[..., 0], points[..., 1]) <= max_range)).astype(np.float32)
