"""mu(x, y) lookup in a traversability map: one interface, image-space and BEV-grid implementations.

Both reduce to the same thing: rollout positions lie on the ground plane, and the ground plane maps
to the map's texels by a 3x3 projective transform (a homography through the camera model at the
capture pose for image-space maps, an affine transform for BEV grids). Rollout points are pushed
through that transform in whole batches and a texture is sampled bilinearly with `grid_sample`
(zeros outside), so ground the map did not see (outside the field of view, beyond max_range, above
the horizon, behind the camera, off the grid) reads valid = 0 and mu = 0.

The texture's channels (CHANNELS) are the centre mu, per texel statistics over the robot's
footprint placed on that texel's ground point (a circle of points around the centre, so the
statistics do not depend on heading and are computed once per map instead of once per rollout
state), and nu where the map gives it. A rollout turns at nu_eff = NU + nu * (1 - NU_VALID): the
map's nu where it has one, the estimator's scalar nu elsewhere, so a map without nu turns as the
scalar alone.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from common.geometry import PinholeCamera, pixels_to_ground, pose_to_matrix, se3_inverse
from common.messages import TraversabilityMap

# Texture channels.
MU, VALID, FP_MU, FP_VALID, FP_DEFICIT, NU, NU_VALID = range(7)
CHANNELS = ("mu*valid", "valid", "footprint mean mu*valid", "footprint mean valid",
            "footprint max relu(clearance_mu - mu) / clearance_mu over seen points", "nu*nu_valid",
            "nu_valid: valid where the map gave nu")
# Projective depth below which a point counts as behind the camera.
MIN_DEPTH = 1e-4


CLOCK_JUMP_S = 0.5  # map stamps this far behind the newest mean the clock went back (a reset), not jitter


def _normalizer(width: int, height: int) -> np.ndarray:
    """Texel (u, v) -> grid_sample coordinates in [-1, 1] (align_corners=True: texel centres at the ends)."""
    return np.array([[2.0 / (width - 1), 0.0, -1.0], [0.0, 2.0 / (height - 1), -1.0], [0.0, 0.0, 1.0]])


def paint_avoided(mu: np.ndarray, valid: np.ndarray | None, origin, resolution: float, discs):
    """Copies of mu [rows, cols] and valid (None: all valid) with every cell whose centre lies in one of
    `discs` (world x, y, radius) seen at mu 0: ground where the robot got entrapped, which no map
    from the camera shows (deep snow looks like the shallow snow beside it)."""
    rows, cols = mu.shape
    mu = np.array(mu, np.float32)
    valid = np.ones(mu.shape, bool) if valid is None else np.array(valid)
    xs = origin[0] + resolution * np.arange(cols)
    ys = origin[1] + resolution * np.arange(rows)
    for x, y, radius in discs:
        inside = (xs[None, :] - x) ** 2 + (ys[:, None] - y) ** 2 <= radius ** 2
        mu[inside] = 0.0
        valid[inside] = True
    return mu, valid


def footprint_ring(radius: float, points: int) -> np.ndarray:
    """Offsets [points, 2] evenly spaced on a circle (the footprint's centre is sampled separately)."""
    a = np.arange(points) * (2 * math.pi / max(points, 1))
    return radius * np.stack([np.cos(a), np.sin(a)], -1)


class MuMap:
    """A traversability map: texture [1, C, H, W] plus the ground-plane -> texture transform.

    `nu` (optional, the shape of mu) is known where `nu_valid` says (everywhere when None) and the
    map is valid; `has_nu` is whether it is known anywhere, which is what makes yaw depend on position."""

    kind = "base"

    def __init__(self, mu: np.ndarray, valid: np.ndarray, texel_ground: np.ndarray, world_to_grid: np.ndarray,
                 stamp: float, footprint: np.ndarray, clearance_mu: float, device: str | torch.device = "cpu",
                 nu: np.ndarray | None = None, nu_valid: np.ndarray | None = None):
        if mu.ndim != 2 or mu.shape[0] < 2 or mu.shape[1] < 2:
            raise ValueError(f"mu map must be 2-D and at least 2x2, got shape {mu.shape}")
        if nu is not None and np.shape(nu) != mu.shape:
            raise ValueError(f"nu map must have mu's shape {mu.shape}, got {np.shape(nu)}")
        self.device = torch.device(device)
        self.world_to_grid = np.asarray(world_to_grid, np.float64)
        self.stamp = stamp
        valid = np.asarray(valid, np.float32)
        if nu is None:
            turn = np.zeros((2, *mu.shape), np.float32)
        else:
            nu_valid = valid if nu_valid is None else valid * np.asarray(nu_valid, np.float32)
            turn = np.stack([np.clip(np.asarray(nu, np.float32), 0.0, 1.0) * nu_valid, nu_valid])
        self.has_nu = bool(turn[1].any())
        mu = torch.from_numpy(np.clip(np.asarray(mu, np.float32), 0.0, 1.0)).to(self.device)
        valid = torch.from_numpy(valid).to(self.device)
        base = torch.stack([mu * valid, valid])[None]
        turn = torch.from_numpy(turn[None]).to(self.device)
        self.texture = torch.cat([base, self._footprint_channels(base, texel_ground, footprint, clearance_mu), turn], 1)
        # rollout_cost.c's layout, made here on the maps thread rather than in the control loop: channels
        # last, padded to 8 (one vector per texel), and a border of zero texels (grid_sample's padding).
        self.texels = None
        if self.device.type == "cpu":
            h, w = self.texture.shape[-2:]
            self.texels = torch.zeros(h + 2, w + 2, 8)
            self.texels[1:-1, 1:-1, :len(CHANNELS)] = self.texture[0].permute(1, 2, 0)

    def _footprint_channels(self, base, texel_ground, footprint, clearance_mu) -> torch.Tensor:
        """Footprint statistics at every texel's ground point, from one batched lookup in `base`."""
        h, w = base.shape[-2:]
        if len(footprint) == 0:  # the footprint is the centre alone
            known, seen = base[0].reshape(2, 1, h * w).unbind(0)
            return self._statistics(known, seen, clearance_mu, h, w)
        offsets = np.concatenate([np.zeros((1, 2)), np.asarray(footprint, np.float64).reshape(-1, 2)])
        origin = texel_ground.reshape(-1, 2)[0]  # a local origin keeps float32 exact enough
        local = torch.as_tensor((texel_ground - origin).reshape(-1, 2).T, dtype=torch.float32, device=self.device)
        (a, b, c), (d, e, f), (g, k, m) = self.ground_to_grid(origin).tolist()
        hom = torch.stack([local[0] * a + local[1] * b + c, local[0] * d + local[1] * e + f,
                           local[0] * g + local[1] * k + m])  # [3, HW] at the texels' ground points
        grid = torch.empty(len(offsets), h * w, 2, device=self.device)
        for p, (ox, oy) in enumerate(offsets.tolist()):  # a few footprint points, each over all texels
            depth = (hom[2] + (g * ox + k * oy)).clamp_min_(MIN_DEPTH)
            torch.div(hom[0] + (a * ox + b * oy), depth, out=grid[p, :, 0])
            torch.div(hom[1] + (d * ox + e * oy), depth, out=grid[p, :, 1])
        known, seen = F.grid_sample(base, grid.view(1, -1, 1, 2), align_corners=True)[0, :, :, 0].reshape(
            2, len(offsets), h * w)
        return self._statistics(known, seen, clearance_mu, h, w)

    @staticmethod
    def _statistics(known, seen, clearance_mu, h, w) -> torch.Tensor:
        """[P, HW] samples of (mu * valid, valid) -> channels FP_MU, FP_VALID, FP_DEFICIT as [1, 3, H, W]."""
        if clearance_mu > 0:
            mu_seen = known / seen.clamp_min(1e-6)
            deficit = torch.where(seen > 0.5, (clearance_mu - mu_seen).clamp_min(0) / clearance_mu, 0.0).amax(0)
        else:
            deficit = torch.zeros_like(known[0])
        return torch.stack([known.mean(0), seen.mean(0), deficit]).reshape(1, 3, h, w)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.texture.shape[-2:])

    def ground_to_grid(self, origin_xy=(0.0, 0.0)) -> np.ndarray:
        """The transform for points given relative to `origin_xy` (the optimizer's local frame)."""
        shift = np.array([[1.0, 0.0, origin_xy[0]], [0.0, 1.0, origin_xy[1]], [0.0, 0.0, 1.0]])
        return self.world_to_grid @ shift

    def lookup(self, grid: torch.Tensor, channels: int = len(CHANNELS)) -> torch.Tensor:
        """Normalized texture coordinates [N, 2] -> the first `channels` channels [channels, N]
        (grid_sample's cost grows with the channels: a rollout that does not turn by the map asks for fewer)."""
        texture = self.texture[:, :channels]
        return F.grid_sample(texture, grid.view(1, -1, 1, 2), align_corners=True).view(texture.shape[1], -1)

    def sample(self, xy) -> torch.Tensor:
        """World points [..., 2] -> channels [C, ...] (see CHANNELS)."""
        pts = torch.as_tensor(xy, dtype=torch.float64, device=self.device)
        H = torch.as_tensor(self.world_to_grid, dtype=torch.float64, device=self.device)
        hom = pts.reshape(-1, 2) @ H[:, :2].T + H[:, 2]
        grid = (hom[:, :2] / hom[:, 2:].clamp_min(MIN_DEPTH)).float()
        return self.lookup(grid).reshape(-1, *pts.shape[:-1])


class ImageMuMap(MuMap):
    """mu[v, u] over a camera image, looked up by projecting ground points through the camera at the capture pose.

    The ground is the plane the robot stood on at capture: through the base origin (on the ground
    under the robot), normal to the base's z axis, so on a uniform slope the map lies on the slope
    (on level ground, the plane z = pose.z). Pixels whose ray misses the ground or meets it beyond
    `max_range` (horizontal distance from the robot at capture) are not valid."""

    kind = "image"

    def __init__(self, mu: np.ndarray, camera: PinholeCamera, T_world_base: np.ndarray, T_base_camera: np.ndarray,
                 max_range: float, stamp: float = 0.0, footprint=np.zeros((0, 2)), clearance_mu: float = 0.0,
                 device: str | torch.device = "cpu", nu: np.ndarray | None = None):
        h, w = mu.shape
        if (camera.width, camera.height) != (w, h):
            camera = camera.scaled(w, h)
        ground_z = float(T_world_base[2, 3])
        normal = T_world_base[:3, 2]
        # World (x, y) -> the point of the plane above or below it: z = ground_z + a (x - x0) + b (y - y0).
        a, b = -normal[0] / normal[2], -normal[1] / normal[2]
        x0, y0 = T_world_base[0, 3], T_world_base[1, 3]
        lift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [a, b, ground_z - a * x0 - b * y0]])
        T_cam_world = se3_inverse(T_world_base @ T_base_camera)
        R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
        plane_to_cam = R @ lift + np.outer(t, [0.0, 0.0, 1.0])
        world_to_grid = _normalizer(w, h) @ camera.K @ plane_to_cam

        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        ground, hit = pixels_to_ground(np.stack([u, v], -1), camera, T_world_base, T_base_camera, ground_z, normal)
        reach = np.hypot(ground[..., 0] - T_world_base[0, 3], ground[..., 1] - T_world_base[1, 3])
        valid = hit & (reach <= max_range)
        ground_xy = np.where(valid[..., None], ground[..., :2], T_world_base[:2, 3])
        super().__init__(mu, valid, ground_xy, world_to_grid, stamp, footprint, clearance_mu, device, nu)
        self.camera = camera
        self.max_range = max_range


class GridMuMap(MuMap):
    """mu[row, col] on a world-frame grid: row along +y, col along +x, cell (0, 0) centred at (origin_x, origin_y).

    `avoid`: discs (world x, y, radius) the texture shows at mu 0 (`paint_avoided`); `plain` is the
    same map without them."""

    kind = "bev"

    def __init__(self, mu: np.ndarray, origin_x: float, origin_y: float, resolution: float, stamp: float = 0.0,
                 footprint=np.zeros((0, 2)), clearance_mu: float = 0.0, device: str | torch.device = "cpu",
                 valid: np.ndarray | None = None, nu: np.ndarray | None = None, nu_valid: np.ndarray | None = None,
                 avoid: tuple = ()):
        h, w = mu.shape
        world_to_cell = np.array([[1.0 / resolution, 0.0, -origin_x / resolution],
                                  [0.0, 1.0 / resolution, -origin_y / resolution], [0.0, 0.0, 1.0]])
        cols, rows = np.meshgrid(np.arange(w), np.arange(h))
        centres = np.stack([origin_x + cols * resolution, origin_y + rows * resolution], -1)
        # Copies, for `retextured`: MapMemory goes on writing the arrays it passes.
        self._arrays = tuple(None if a is None else np.array(a) for a in (mu, valid, nu, nu_valid))
        self.avoid = tuple(avoid)
        if self.avoid:
            mu, valid = paint_avoided(mu, valid, (origin_x, origin_y), resolution, self.avoid)
        super().__init__(mu, np.ones(mu.shape, bool) if valid is None else valid, centres,
                         _normalizer(w, h) @ world_to_cell, stamp, footprint, clearance_mu, device, nu, nu_valid)
        self.origin_x, self.origin_y, self.resolution = origin_x, origin_y, resolution

    @property
    def centre(self) -> tuple[float, float]:
        """The world (x, y) of the grid's centre."""
        h, w = self.shape
        return self.origin_x + self.resolution * (w - 1) / 2, self.origin_y + self.resolution * (h - 1) / 2

    def retextured(self, footprint, clearance_mu: float, device: str | torch.device = "cpu",
                   keep_nu: bool = True, avoid: tuple = ()) -> "GridMuMap":
        """The same cells with another footprint, clearance threshold, device and discs to avoid (and
        without nu unless keep_nu)."""
        mu, valid, nu, nu_valid = self._arrays
        return GridMuMap(mu, self.origin_x, self.origin_y, self.resolution, self.stamp, footprint, clearance_mu,
                         device, valid, nu if keep_nu else None, nu_valid, avoid)

    def plain(self) -> "GridMuMap":
        """This map as the camera saw it: without the discs it avoids (and without a footprint)."""
        return self if not self.avoid else self.retextured(np.zeros((0, 2)), 0.0, self.device)

    @classmethod
    def from_array(cls, mu: np.ndarray, origin, resolution: float, nu: np.ndarray | None = None,
                   valid: np.ndarray | None = None, stamp: float = 0.0, footprint=np.zeros((0, 2)),
                   clearance_mu: float = 0.0, device: str | torch.device = "cpu") -> "GridMuMap":
        """mu[row, col] (and nu, valid: the same shape) with row along +y and col along +x, cell (0, 0)
        centred at the world point `origin` (x, y), `resolution` metres per cell."""
        return cls(mu, float(origin[0]), float(origin[1]), resolution, stamp, footprint, clearance_mu, device,
                   valid, nu)


class MapMemory:
    """What recent maps saw, kept on a world-fixed grid around the robot for `keep_s` seconds.

    An image-space map forgets ground as soon as it leaves the camera's view, so an obstacle the
    robot is passing (beside it, in the blind zone under the camera) would read as unseen. Each new
    map is sampled at the grid's cell centres and overwrites the cells it saw (nu too: known in a
    cell when the map that saw it last gave nu there); the grid recentres on the robot by whole
    cells when it drifts a quarter of the grid away."""

    def __init__(self, size_m: float, resolution: float, keep_s: float, footprint=np.zeros((0, 2)),
                 clearance_mu: float = 0.0, device: str | torch.device = "cpu"):
        self.n = int(round(size_m / resolution)) | 1
        self.resolution, self.keep_s = resolution, keep_s
        self.footprint, self.clearance_mu, self.device = footprint, clearance_mu, device
        self._clear()
        self.origin: np.ndarray | None = None  # world (x, y) of cell (0, 0)
        self._last_stamp = -np.inf
        cols, rows = np.meshgrid(np.arange(self.n), np.arange(self.n))
        self._cells = resolution * np.stack([cols, rows], -1).reshape(-1, 2)

    def _clear(self) -> None:
        self.mu = np.zeros((self.n, self.n), np.float32)
        self.nu = np.zeros((self.n, self.n), np.float32)
        self.nu_known = np.zeros((self.n, self.n), bool)
        self.seen_at = np.full((self.n, self.n), -np.inf)

    def _recentre(self, robot_xy) -> None:
        half = (self.n // 2) * self.resolution
        target = np.round((np.asarray(robot_xy, float) - half) / self.resolution) * self.resolution
        if self.origin is not None and np.all(np.abs(target - self.origin) < self.n * self.resolution / 4):
            return
        if self.origin is None:
            self.origin = target
            return
        shift = np.round((target - self.origin) / self.resolution).astype(int)  # cells, (x, y)
        kept = self.mu, self.nu, self.nu_known, self.seen_at
        self._clear()
        if np.any(np.abs(shift) >= self.n):  # a jump beyond the grid (a reset, a relocalization): start over
            self.origin = target
            return
        sx, sy = shift
        src_c, dst_c = slice(max(sx, 0), self.n + min(sx, 0)), slice(max(-sx, 0), self.n + min(-sx, 0))
        src_r, dst_r = slice(max(sy, 0), self.n + min(sy, 0)), slice(max(-sy, 0), self.n + min(-sy, 0))
        for new, old in zip((self.mu, self.nu, self.nu_known, self.seen_at), kept):
            new[dst_r, dst_c] = old[src_r, src_c]
        self.origin = self.origin + shift * self.resolution

    def fold(self, latest: MuMap, robot_xy, stamp: float) -> np.ndarray:
        """Fold `latest` in; returns which cells are remembered (seen within keep_s)."""
        if stamp < self._last_stamp - CLOCK_JUMP_S:  # a sim reset: what was seen is another episode's
            self._clear()
            self.origin = None
        self._last_stamp = stamp
        self._recentre(robot_xy)
        sampled = latest.sample(self._cells + self.origin).cpu().numpy().reshape(-1, self.n, self.n)
        known, valid, nu, nu_valid = sampled[MU], sampled[VALID], sampled[NU], sampled[NU_VALID]
        fresh = valid > 0.5
        told = fresh & (nu_valid > 0.5)  # seen by the latest map, which gave their nu
        self.mu[fresh] = known[fresh] / valid[fresh]
        self.nu_known[fresh] = told[fresh]
        self.nu[told] = nu[told] / nu_valid[told]
        self.seen_at[fresh] = stamp
        return (stamp - self.seen_at) <= self.keep_s

    def update(self, latest: MuMap, robot_xy, stamp: float, avoid: tuple = ()) -> "GridMuMap":
        """Fold `latest` in and return the remembered map as a BEV lookup (showing `avoid`'s discs)."""
        remembered = self.fold(latest, robot_xy, stamp)
        return GridMuMap(self.mu, self.origin[0], self.origin[1], self.resolution, stamp, self.footprint,
                         self.clearance_mu, self.device, valid=remembered, nu=self.nu, nu_valid=self.nu_known,
                         avoid=avoid)


def map_from_message(msg: TraversabilityMap, footprint=np.zeros((0, 2)), clearance_mu: float = 0.0,
                     device: str | torch.device = "cpu") -> MuMap:
    """Build the lookup for a received map (with its nu, when it has one); ValueError when the message
    cannot describe a projection or its nu is not mu's shape."""
    stamp = msg.source_stamp or msg.header.stamp
    if msg.kind == "bev":
        return GridMuMap(msg.mu, msg.origin_x, msg.origin_y, msg.resolution, stamp, footprint, clearance_mu, device,
                         nu=msg.nu)
    if msg.camera is None or msg.T_base_camera is None:
        raise ValueError("an image-space traversability map needs `camera` and `T_base_camera`")
    cam = msg.camera
    camera = PinholeCamera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    p = msg.pose
    T_world_base = pose_to_matrix(p.x, p.y, p.yaw, p.z, p.roll, p.pitch)
    return ImageMuMap(msg.mu, camera, T_world_base, msg.T_base_camera, msg.max_range, stamp, footprint,
                      clearance_mu, device, msg.nu)
