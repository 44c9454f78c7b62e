"""Self-supervised labels: the robot's future path, with the estimator's mu and nu, seen in a camera frame.

For a frame taken at time t, the robot's estimated poses over (t, t + horizon] sweep its footprint
over the ground. Each pixel's depth return is lifted to a world point (camera model, T_base_camera
and the estimated pose at t); the pixel is labeled when that point lies in the swept volume: inside
a future footprint and between just below the path's ground and the robot's height. So the label is
what the robot felt where it later drove, a point hidden behind something nearer is never labeled
(the nearer surface is what the pixel sees), and a surface the robot pushed into (an obstacle it hit
or got stuck against, tall grass it drove through) is labeled with the mu measured there.
Where the robot was held in place (mu < STUCK_MU for stop_min_s, within stop_still_m) after driving
there, the frame's own points at its front edge say why: a face standing there stopped it, and the
face is labeled, not the ground at its foot; only ground there (it sank, or could not climb the
slope) and the ground under the leading half of the stopped robot is labeled with the mu it had,
since that ground held it: a robot drives onto what stops it, so its trailing half stands on what
it drove over to get there, which its moving poses have labeled already (labeling the whole
footprint put six times as many low labels on the snow a drift traps the robot from:
`wayfast audit-labels`). Anything else labels the face band alone: a frame that sees neither, an
estimate that sits low where the robot stood still from the start (mu is unobservable until it
moves), or one that dips while the robot crawls on (labeling the ground with such dips once read snow as an obstacle).
The mu and nu a path pose labels with are the estimate mu_lag_s after it: the estimator fits one
traction over its window, so what it says at t it learnt over the seconds before (whether a pose is
stuck is judged on the estimate at the pose, which is what held the robot there). So the path ends
mu_lag_s before the track does: the poses after that have no estimate of their own yet.
Pixels without a return whose ray meets the path's ground beyond the sensor's range are labeled
from that ground point (the path keeps going where the depth camera no longer reaches).
A held robot drives only the edge of what held it (a drift traps it within a second), while its
camera saw the whole of it ahead: with spread_radius_m > 0 that ground label spreads over the image segment it lies in
(Felzenszwalb and Huttenlocher, "Efficient graph-based image segmentation", IJCV 2004), up to
spread_radius_m from where the robot was held, as Wild Visual Navigation (Frey et al., RSS 2023) spreads
its footprint labels over superpixels. A segment the moving robot also labeled firm is not spread: held
ground must be spread_min_share of its labels.
Only `state` (the estimator) is used; never truth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from skimage.segmentation import felzenszwalb

from common.geometry import PinholeCamera, pixels_to_ground, pose_to_matrix, transform_points
from common.messages import CameraInfo, RgbdFrame, State
from common.robot_model import wrap_angle
from services.learner.settings import LabelSettings

STUCK_MU = 0.2  # a pose with less traction than this is pushing against something


@dataclass
class Track:
    """One continuous stretch of estimator states (no clock reset, no pose jump), sorted by stamp."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    yaw: np.ndarray  # unwrapped, so it interpolates linearly
    mu: np.ndarray
    nu: np.ndarray
    log_start_ns: int = 0
    log_end_ns: int = 0

    @staticmethod
    def from_states(states: list[State], log_times: Optional[list[int]] = None) -> "Track":
        cols = np.array([(s.stamp, s.pose.x, s.pose.y, s.pose.z, s.pose.roll, s.pose.pitch, s.pose.yaw, s.mu, s.nu)
                         for s in states], np.float64).reshape(-1, 9)
        order = np.argsort(cols[:, 0], kind="stable")
        cols = cols[order]
        yaw = np.unwrap(cols[:, 6]) if len(cols) else cols[:, 6]
        lt = log_times or [0]
        return Track(cols[:, 0], cols[:, 1], cols[:, 2], cols[:, 3], cols[:, 4], cols[:, 5], yaw,
                     np.clip(cols[:, 7], 0, 1), np.clip(cols[:, 8], 0, 1), int(min(lt)), int(max(lt)))

    def __len__(self) -> int:
        return len(self.t)

    @property
    def start(self) -> float:
        return float(self.t[0])

    @property
    def end(self) -> float:
        return float(self.t[-1])

    def sample(self, stamps: np.ndarray) -> dict[str, np.ndarray]:
        """Linear interpolation of every column at `stamps` (inside the track's time span)."""
        return {name: np.interp(stamps, self.t, getattr(self, name))
                for name in ("x", "y", "z", "roll", "pitch", "yaw", "mu", "nu")}

    def gap_at(self, stamp: float) -> float:
        """Time to the nearest state (how far the pose at `stamp` is from a measurement)."""
        i = int(np.searchsorted(self.t, stamp))
        near = [abs(self.t[j] - stamp) for j in (i - 1, i) if 0 <= j < len(self.t)]
        return min(near) if near else math.inf


def split_tracks(states: list[tuple[int, State]], max_jump_m: float) -> list[Track]:
    """States in log-time order -> tracks, cut where the clock goes back or the pose jumps (a reset)."""
    tracks, current, times = [], [], []
    for log_ns, s in states:
        if s.status == "initializing":
            continue
        if current:
            prev = current[-1]
            jump = math.hypot(s.pose.x - prev.pose.x, s.pose.y - prev.pose.y)
            if s.stamp <= prev.stamp - 1e-9 or jump > max_jump_m:
                tracks.append(Track.from_states(current, times))
                current, times = [], []
        current.append(s)
        times.append(log_ns)
    if current:
        tracks.append(Track.from_states(current, times))
    return [t for t in tracks if len(t) >= 2]


def camera_of(info: CameraInfo) -> PinholeCamera:
    return PinholeCamera(info.fx, info.fy, info.cx, info.cy, info.width, info.height)


@dataclass
class SweptGrid:
    """Mean mu, nu and path height over the cells a set of footprints covered (a local world grid)."""

    origin_x: float
    origin_y: float
    resolution: float
    mu_sum: np.ndarray
    nu_sum: np.ndarray
    z_sum: np.ndarray
    count: np.ndarray

    @staticmethod
    def around(path: dict[str, np.ndarray], margin: float, resolution: float) -> "SweptGrid":
        x0, y0 = path["x"].min() - margin, path["y"].min() - margin
        w = int(math.ceil((path["x"].max() + margin - x0) / resolution))
        h = int(math.ceil((path["y"].max() + margin - y0) / resolution))
        return SweptGrid(x0, y0, resolution, np.zeros((h, w)), np.zeros((h, w)), np.zeros((h, w)),
                         np.zeros((h, w), np.int32))

    def add(self, x: float, y: float, z: float, yaw: float, mu: float, nu: float,
            back: float, front: float, half_w: float) -> None:
        """Add the cells of the rectangle [back, front] x [-half_w, half_w] in the pose's frame."""
        h, w = self.count.shape
        reach = int(math.ceil(math.hypot(max(abs(back), abs(front)), half_w) / self.resolution)) + 1
        offsets = np.arange(-reach, reach + 1)
        ci, ri = int((x - self.origin_x) / self.resolution), int((y - self.origin_y) / self.resolution)
        cols, rows = np.clip(ci + offsets, 0, w - 1), np.clip(ri + offsets, 0, h - 1)
        cx = self.origin_x + (cols + 0.5) * self.resolution - x
        cy = self.origin_y + (rows + 0.5) * self.resolution - y
        c, s = math.cos(yaw), math.sin(yaw)
        lx = c * cx[None, :] + s * cy[:, None]
        ly = -s * cx[None, :] + c * cy[:, None]
        inside = (lx >= back) & (lx <= front) & (np.abs(ly) <= half_w)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        rr, cc = rr[inside], cc[inside]
        np.add.at(self.mu_sum, (rr, cc), mu)
        np.add.at(self.nu_sum, (rr, cc), nu)
        np.add.at(self.z_sum, (rr, cc), z)
        np.add.at(self.count, (rr, cc), 1)

    def lookup(self, xs: np.ndarray, ys: np.ndarray):
        """(covered mask, mu, nu, path z) at world points."""
        cols = np.floor((xs - self.origin_x) / self.resolution).astype(np.int64)
        rows = np.floor((ys - self.origin_y) / self.resolution).astype(np.int64)
        h, w = self.count.shape
        inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        r, c = np.where(inside, rows, 0), np.where(inside, cols, 0)
        n = np.where(inside, self.count[r, c], 0)
        covered = n > 0
        safe = np.maximum(n, 1)
        return covered, self.mu_sum[r, c] / safe, self.nu_sum[r, c] / safe, self.z_sum[r, c] / safe


    def plus(self, other: "SweptGrid") -> "SweptGrid":
        """Both grids' footprints together (grids made by `around` for the same path)."""
        return SweptGrid(self.origin_x, self.origin_y, self.resolution, self.mu_sum + other.mu_sum,
                         self.nu_sum + other.nu_sum, self.z_sum + other.z_sum, self.count + other.count)


@dataclass
class Stop:
    """Stuck poses in one place: the band about their front edge, where a face that stopped
    the robot stands, and the ground under their leading half, which held it if no face did."""

    face: SweptGrid
    ground: SweptGrid
    x: float
    y: float
    drove_in: bool  # the robot got there from more than half a footprint away (not a standstill's low estimate)
    since: float = 0.0
    until: float = 0.0
    strayed: float = 0.0  # farthest from (x, y) while stuck

    def held(self, settings: LabelSettings) -> bool:
        """Held in place: driven there, then stuck for stop_min_s within stop_still_m."""
        return self.drove_in and self.until - self.since >= settings.stop_min_s and self.strayed <= settings.stop_still_m


@dataclass
class Swept:
    """What the path touched: the ground its moving footprints drove over, and where it stopped."""

    ground: SweptGrid
    stops: list[Stop]


def sweep(path: dict[str, np.ndarray], settings: LabelSettings) -> Swept:
    """Rasterize the path's poses: a moving pose labels its footprint; a stuck one (mu < STUCK_MU) the
    band about its front edge and, apart, its footprint's leading half, for `label_frame` to choose between."""
    half_l, half_w = settings.footprint_length_m / 2, settings.footprint_width_m / 2
    reach_m = settings.obstacle_reach_m
    margin = math.hypot(half_l + reach_m, half_w) + 0.2
    ground = SweptGrid.around(path, margin, settings.grid_resolution_m)
    stops: list[Stop] = []
    poses = zip(path["t"], path["x"], path["y"], path["z"], path["yaw"], path["mu"], path["mu_felt"], path["nu_felt"])
    for t, x, y, z, yaw, stuck_mu, mu, nu in poses:
        if stuck_mu < STUCK_MU:
            # an estimate that flickers about STUCK_MU where the robot stands is still the one stop
            if not stops or math.hypot(x - stops[-1].x, y - stops[-1].y) > half_l:
                drove_in = math.hypot(x - path["x"][0], y - path["y"][0]) > half_l
                stops.append(Stop(SweptGrid.around(path, margin, settings.grid_resolution_m),
                                  SweptGrid.around(path, margin, settings.grid_resolution_m), float(x), float(y),
                                  drove_in, float(t), float(t)))
            stop = stops[-1]
            stop.until, stop.strayed = float(t), max(stop.strayed, math.hypot(x - stop.x, y - stop.y))
            stop.face.add(x, y, z, yaw, mu, nu, half_l - reach_m, half_l + reach_m, half_w)
            stop.ground.add(x, y, z, yaw, mu, nu, 0.0, half_l, half_w)
        else:
            ground.add(x, y, z, yaw, mu, nu, -half_l, half_l, half_w)
    return Swept(ground, stops)


@dataclass
class FrameLabel:
    mu: np.ndarray  # float32 [H, W], 0 where unlabeled
    nu: np.ndarray
    mask: np.ndarray  # bool [H, W]: labeled pixels
    pose: dict  # estimated pose at the frame's stamp
    future_s: float  # path length in time actually used

    def stats(self, n_bins: int = 5) -> dict:
        values = self.mu[self.mask]
        hist = np.histogram(values, bins=n_bins, range=(0.0, 1.0))[0] if values.size else np.zeros(n_bins, int)
        return {"labeled_pixels": int(values.size),
                "mu_mean": float(values.mean()) if values.size else None,
                "mu_min": float(values.min()) if values.size else None,
                "mu_histogram": [int(v) for v in hist], "future_s": round(self.future_s, 3)}


def label_frame(frame: RgbdFrame, track: Track, settings: LabelSettings) -> Optional[FrameLabel]:
    """The label of one frame from a track that spans its stamp, or None (no pose, no future path)."""
    t = frame.stamp
    if len(track) < 2 or t < track.start or track.gap_at(t) > settings.max_pose_gap_s:
        return None
    # A pose less than mu_lag_s before the track's end has no estimate of its own yet: the last one is
    # of the ground before it (at a recording's end, the drift a robot reached read as the grass it left).
    t_end = min(t + settings.horizon_s, track.end - settings.mu_lag_s)
    if t_end - t < settings.min_future_s:
        return None
    now = {k: float(v[0]) for k, v in track.sample(np.array([t])).items()}
    stamps = np.arange(t, t_end + 1e-9, settings.pose_step_s)
    path = track.sample(stamps)
    path["t"] = stamps
    felt = track.sample(stamps + settings.mu_lag_s)
    path["mu_felt"], path["nu_felt"] = felt["mu"], felt["nu"]
    camera = camera_of(frame.camera)
    T_world_base = pose_to_matrix(now["x"], now["y"], now["yaw"], now["z"], now["roll"], now["pitch"])
    T_world_cam = T_world_base @ np.asarray(frame.T_base_camera, np.float64)
    depth = frame.depth.astype(np.float64) * frame.depth_scale
    if depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth {depth.shape} does not match the camera's {camera.width}x{camera.height}")
    returned = depth > 0
    points = transform_points(T_world_cam, camera.backproject(depth))
    if settings.label_beyond_range and returned.any():
        v, u = np.mgrid[0:camera.height, 0:camera.width]
        ground, hit = pixels_to_ground(np.stack([u, v], -1).astype(np.float64), camera, T_world_base,
                                       np.asarray(frame.T_base_camera, np.float64), ground_z=now["z"],
                                       normal=T_world_base[:3, 2])
        ground_depth = transform_points(np.linalg.inv(T_world_cam), ground)[..., 2]
        sensor_range = depth[returned].max()
        beyond = ~returned & hit & (ground_depth > sensor_range * (1 - settings.beyond_range_margin))
        points = np.where(beyond[..., None], ground, points)
        usable = returned | beyond
    else:
        usable = returned
    swept = sweep(path, settings)
    ground, faces, held = swept.ground, [], []
    tolerance, evidence = settings.ground_tolerance_m, settings.stop_evidence_pixels
    for stop in swept.stops:
        band, face_mu, face_nu, face_z = stop.face.lookup(points[..., 0], points[..., 1])
        band &= usable
        face_height = points[..., 2] - face_z
        face = band & (face_height > tolerance) & (face_height <= settings.robot_height_m)
        bare = band & (np.abs(face_height) <= tolerance)
        if stop.held(settings) and face.sum() < evidence and bare.sum() >= evidence:
            ground = ground.plus(stop.ground)  # nothing stands before it: the ground it is on held it
            held.append(stop)
        else:
            faces.append((face, face_mu, face_nu))
    on_path, mu, nu, path_z = ground.lookup(points[..., 0], points[..., 1])
    height = points[..., 2] - path_z
    on_path &= (height >= -tolerance) & (height <= settings.robot_height_m)
    # A face is what stands above the ground by the stuck robot's front, never the ground at its foot.
    at_face = np.zeros_like(on_path)
    for face, face_mu, face_nu in faces:
        mu, nu = np.where(face, face_mu, mu), np.where(face, face_nu, nu)
        at_face |= face
    mask = usable & (on_path | at_face)
    if held and settings.spread_radius_m > 0:
        mu, nu, mask = spread_held_ground(np.asarray(frame.rgb), points, usable, mask, at_face, mu, nu, held, settings)
    pose = {"x": now["x"], "y": now["y"], "z": now["z"], "roll": now["roll"], "pitch": now["pitch"],
            "yaw": float(wrap_angle(now["yaw"]))}
    return FrameLabel(np.where(mask, mu, 0).astype(np.float32), np.where(mask, nu, 0).astype(np.float32),
                      mask, pose, float(t_end - t))


def spread_held_ground(rgb: np.ndarray, points: np.ndarray, usable: np.ndarray, mask: np.ndarray,
                       at_face: np.ndarray, mu: np.ndarray, nu: np.ndarray, held: list[Stop],
                       settings: LabelSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels with the held stops' ground spread over the RGB segments it lies in (the module docstring)."""
    tolerance = settings.ground_tolerance_m
    is_held = np.zeros(mask.shape, bool)
    held_mu, held_nu = np.zeros(mask.shape), np.zeros(mask.shape)
    near = np.zeros(mask.shape, bool)
    for stop in held:
        covered, stop_mu, stop_nu, stop_z = stop.ground.lookup(points[..., 0], points[..., 1])
        on = covered & mask & ~at_face & (np.abs(points[..., 2] - stop_z) <= tolerance)
        held_mu, held_nu = np.where(on, stop_mu, held_mu), np.where(on, stop_nu, held_nu)
        is_held |= on
        near |= np.hypot(points[..., 0] - stop.x, points[..., 1] - stop.y) <= settings.spread_radius_m
    if not is_held.any():
        return mu, nu, mask
    segments = felzenszwalb(rgb, scale=settings.spread_scale, sigma=0.8, min_size=settings.spread_min_size)
    n = int(segments.max()) + 1
    held_n = np.bincount(segments[is_held], minlength=n)
    labeled_n = np.bincount(segments[mask], minlength=n)
    spreads = (held_n >= settings.stop_evidence_pixels) & (held_n >= settings.spread_min_share * labeled_n)
    safe = np.maximum(held_n, 1)
    segment_mu = np.bincount(segments[is_held], weights=held_mu[is_held], minlength=n) / safe
    segment_nu = np.bincount(segments[is_held], weights=held_nu[is_held], minlength=n) / safe
    spread = spreads[segments] & usable & near & ~mask
    return (np.where(spread, segment_mu[segments], mu), np.where(spread, segment_nu[segments], nu), mask | spread)
