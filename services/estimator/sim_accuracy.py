"""The estimator's accuracy in the MuJoCo sim, as processes on loopback Zenoh.

The sim (`python -m services.sim`, physics only) and the estimator (`python -m services.estimator`)
run as child processes in the sim clock. This process picks, from the sim's `truth/map`, a straight
lane without obstacles that crosses low-traction ground (snow, mud) between firm ground, resets the
episode to its start, drives it at a constant commanded speed (holding the lane from `truth/pose`:
this is an evaluation, not a stack service) and compares `state` with `truth/traction`,
`truth/pose` and the compass offset it gave the sim.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np
import yaml

from common import keys as K
from common.config import ServiceSettings
from common.messages import (CmdVel, EpisodeReply, EpisodeRequest, GnssFix, Pose3, State, TraversabilityMap, TruthPose,
                             TruthTerrain, TruthTraction)
from common.node import Node
from common.robot_model import wrap_angle
from common.testing import endpoint, free_port
from services.estimator.bench import Run, accuracy_figures
from services.estimator.settings import EstimatorSettings

ROOT = Path(__file__).resolve().parents[2]
LOW_MU = 0.45  # below this the lane is on soft ground (snow 0.3, mud 0.25 in the sim's classes)
FIRM_MU = 0.9
SOFT_CLASS_MU = (0.3, 0.25)  # snow, mud in the sim's truth/map
ACCELERATION_S = 3.0  # from standstill the robot (and truth/traction's filter) are still in a transient


class SimUnavailable(RuntimeError):
    pass


def _lane_score(row: np.ndarray, cell: float) -> tuple[int, list[tuple[str, float]]]:
    """Segments along a lane: (firm|soft|other, length); score = soft segments >= 3 m between firm ones."""
    kinds = np.where(row >= FIRM_MU, 0, np.where(row <= LOW_MU, 1, 2))
    segments = []
    start = 0
    for i in range(1, len(kinds) + 1):
        if i == len(kinds) or kinds[i] != kinds[start]:
            segments.append((("firm", "soft", "other")[kinds[start]], (i - start) * cell))
            start = i
    score = 0
    for a, b in zip(segments[:-1], segments[1:]):
        if {a[0], b[0]} == {"firm", "soft"} and a[1] >= 3.0 and b[1] >= 3.0:
            score += 1
    if score:  # prefer lanes over both soft classes of the sim (snow 0.3 and mud 0.25)
        score += 2 * sum(bool(np.any(np.abs(row - m) < 0.01)) for m in SOFT_CLASS_MU)
    return score, segments


def choose_lane(truth_map: TraversabilityMap, clearance_m: float = 0.7, length_m: float = 22.0):
    """The y (and x range) of an eastward lane crossing firm/soft boundaries with no obstacle nearby."""
    mu, res = truth_map.mu, truth_map.resolution
    ys = truth_map.origin_y + res * np.arange(mu.shape[0])
    xs = truth_map.origin_x + res * np.arange(mu.shape[1])
    half = int(math.ceil(clearance_m / res))
    n_len = int(length_m / res)
    best = None
    for r in range(half + int(3 / res), mu.shape[0] - half - int(3 / res), int(0.5 / res)):
        band = mu[r - half: r + half + 1]
        for c0 in range(int(3 / res), mu.shape[1] - n_len - int(3 / res), int(2 / res)):
            if (band[:, c0: c0 + n_len] <= 0.01).any():
                continue
            score, segments = _lane_score(mu[r, c0: c0 + n_len], res)
            if score and (best is None or score > best[0]):
                best = (score, float(ys[r]), float(xs[c0]), float(xs[c0 + n_len - 1]), segments)
    return best


def _spawn(module: str, overrides: list[str]) -> subprocess.Popen:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.Popen([sys.executable, "-m", module, *overrides], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ""


class _Recorder:
    """Truth and state series by stamp; they are matched by stamp afterwards, so transport delays
    between the processes do not count as estimation error."""

    def __init__(self, node: Node):
        self.lock = threading.Lock()
        self.truth_pose: Optional[TruthPose] = None
        self.gnss_var: Optional[float] = None
        self.maps: list[TraversabilityMap] = []
        self.poses: list[tuple] = []  # (t, x, y)
        self.tractions: list[tuple] = []  # (t, mu, commanded v)
        self.terrains: list[tuple] = []  # (t, class)
        self.states: list[tuple] = []  # (t, mu, compass offset, x, y, status)
        self.recording = False
        self.status, self.restarted = "", False
        node.subscribe(K.TRUTH_POSE, TruthPose, self._on_pose)
        node.subscribe(K.TRUTH_TRACTION, TruthTraction, self._on_traction)
        node.subscribe(K.TRUTH_TERRAIN, TruthTerrain, self._on_terrain)
        node.subscribe(K.TRUTH_MAP, TraversabilityMap, self._on_map)
        node.subscribe(K.STATE, State, self._on_state)
        node.subscribe(K.GNSS, GnssFix, self._on_gnss)

    def _on_gnss(self, m):
        self.gnss_var = float(m.covariance[0, 0])

    def _on_pose(self, m):
        self.truth_pose = m
        if self.recording:
            with self.lock:
                self.poses.append((m.stamp, m.pose.x, m.pose.y))

    def _on_traction(self, m):
        if self.recording:
            with self.lock:
                self.tractions.append((m.stamp, m.mu, m.commanded_v))

    def _on_terrain(self, m):
        if self.recording:
            with self.lock:
                self.terrains.append((m.stamp, m.terrain))

    def _on_map(self, m):
        with self.lock:
            self.maps.append(m)

    def _on_state(self, s: State):
        self.status = s.status
        if s.status == "initializing":
            self.restarted = True
        if self.recording:
            with self.lock:
                self.states.append((s.stamp, s.mu, s.compass_offset, s.pose.x, s.pose.y, s.status))

    def take_rows(self) -> list[tuple]:
        """Per state since the last take: (t, mu, truth mu, compass offset, x error, y error, commanded v,
        terrain, status)."""
        with self.lock:
            poses, tractions = np.array(sorted(self.poses)), np.array(sorted(self.tractions))
            terrains, states = sorted(self.terrains), sorted(self.states, key=lambda r: r[0])
            self.poses, self.tractions, self.terrains, self.states = [], [], [], []
        if len(poses) < 2 or len(tractions) < 2 or not terrains:
            return []
        terrain_t = np.array([t for t, _ in terrains])
        out = []
        for t, mu, offset, x, y, status in states:
            if not (poses[0, 0] <= t <= poses[-1, 0] and tractions[0, 0] <= t <= tractions[-1, 0]):
                continue
            tx, ty = np.interp(t, poses[:, 0], poses[:, 1]), np.interp(t, poses[:, 0], poses[:, 2])
            truth_mu, v_cmd = np.interp(t, tractions[:, 0], tractions[:, 1]), np.interp(t, tractions[:, 0], tractions[:, 2])
            terrain = terrains[max(0, int(np.searchsorted(terrain_t, t, side="right")) - 1)][1]
            out.append((t, mu, truth_mu, offset, x - tx, y - ty, v_cmd, terrain, status))
        return out


DEFAULT_LANES = (("mixed", 0), ("snowfield", 0))  # mud and sand in the first, snow in the second


def sim_accuracy(settings: EstimatorSettings, *, timeout_s: float = 400.0, speed: float = 0.8,
                 compass_offset: float = 0.35, lanes=DEFAULT_LANES, plot: Optional[Path] = None,
                 realtime_factor: float = 0.5, max_slope_deg: Optional[float] = None) -> dict:
    """Drive one lane per (scenario, seed); the episode resets between lanes restart the estimator.

    max_slope_deg: the worlds' relief (the sim's setting); None keeps the sim's default."""
    bench_port, sim_port = free_port(), free_port()
    node = Node("estimator_bench", ServiceSettings(
        clock="sim", robot=settings.robot,
        zenoh={"mode": "peer", "listen": [endpoint(bench_port)], "connect": [], "multicast_scouting": False}))
    recorder = _Recorder(node)
    first_scenario, first_seed = lanes[0]
    sim = _spawn("services.sim", [
        # Half real time: the estimator gets the CPU it has on a robot, not what two shared cores leave it.
        "clock=sim", f"robot={settings.robot}", f"scenario={first_scenario}", f"seed={first_seed}", "render=false",
        f"realtime_factor={realtime_factor}",
        f"compass_offset={compass_offset}", "zenoh.mode=peer", f'zenoh.listen=["{endpoint(sim_port)}"]',
        f'zenoh.connect=["{endpoint(bench_port)}"]',
        *([] if max_slope_deg is None else [f"max_slope_deg={max_slope_deg}"])])
    estimator = None
    deadline = time.time() + timeout_s
    cmd = node.publisher(K.CMD_VEL, CmdVel)
    lane = {"y": 0.0, "x_end": 0.0, "active": False, "start": None}
    done = threading.Event()

    def steer() -> None:
        pose = recorder.truth_pose
        if pose is None or not lane["active"]:
            return
        if pose.pose.x >= lane["x_end"] - 0.5:
            lane["active"] = False
            recorder.recording = False
            cmd.put(CmdVel(v=0.0, omega=0.0, mode="stopped"))
            done.set()
            return
        if lane["start"] is None:
            lane["start"] = node.clock.now()
            recorder.recording = True
        ey, eyaw = pose.pose.y - lane["y"], float(wrap_angle(pose.pose.yaw))
        cmd.put(CmdVel(v=speed, omega=float(np.clip(-1.5 * ey - 2.5 * eyaw, -1.0, 1.0))))

    def drive_loop() -> None:
        # wall-clock pacing: node.every in the sim clock stalls after an episode reset sends time back
        while not node.stopping.wait(0.05):
            steer()

    def check_children() -> None:
        if sim.poll() is not None or (estimator is not None and estimator.poll() is not None):
            raise SimUnavailable("a child process exited during the run")
        if time.time() > deadline:
            raise SimUnavailable(f"the sim run took longer than {timeout_s:.0f} s")

    def reset(request: EpisodeRequest) -> EpisodeReply:
        reply = node.query(K.SIM_EPISODE, request, EpisodeReply, 30.0)
        if not reply.ok:
            raise SimUnavailable(f"episode reset failed: {reply.error}")
        return reply

    runs, gnss_sigma = [], math.nan
    try:
        while not recorder.maps:
            if sim.poll() is not None or time.time() > deadline:
                raise SimUnavailable("the sim published no truth/map: " + _stop(sim)[-500:])
            time.sleep(0.2)
        profile = Path(tempfile.mkdtemp(prefix="wayfast_estimator_bench_")) / "estimator.yaml"
        tunables = settings.model_dump(mode="json", exclude={"zenoh", "clock", "robot"})
        profile.write_text(yaml.safe_dump({"estimator": tunables}))
        estimator = _spawn("services.estimator", [
            "--profile", str(profile), "clock=sim", f"robot={settings.robot}", "zenoh.mode=peer",
            f'zenoh.connect=["{endpoint(bench_port)}", "{endpoint(sim_port)}"]'])
        node.thread(drive_loop, name="lane_driver")
        for i, (scenario, seed) in enumerate(lanes):
            if i > 0:  # load the scenario, then read its truth map
                maps_before = len(recorder.maps)
                reset(EpisodeRequest(action="reset", scenario=scenario, seed=seed))
                while len(recorder.maps) == maps_before:
                    check_children()
                    time.sleep(0.2)
            chosen = choose_lane(recorder.maps[-1])
            if chosen is None:
                raise SimUnavailable(f"no obstacle-free lane across soft ground in {scenario} seed {seed}")
            _, lane_y, x0, x1, segments = chosen
            node.log.info("%s seed %d: lane y=%.1f from x=%.1f to %.1f: %s", scenario, seed, lane_y, x0, x1, segments)
            recorder.restarted = False
            reset(EpisodeRequest(action="reset", scenario=scenario, seed=seed, start=Pose3(x=x0, y=lane_y, yaw=0.0)))
            # the estimator restarts with the episode's clock (initializing) and gets its first fixes while
            # the robot stands; states still in flight from before the reset do not count
            while not (recorder.restarted and recorder.status == "ok"):
                check_children()
                time.sleep(0.2)
            done.clear()
            lane.update(y=lane_y, x_end=x1, start=None, active=True)
            while not done.wait(0.5):
                check_children()
            rows = recorder.take_rows()
            if len(rows) < 200:
                raise SimUnavailable(f"only {len(rows)} states recorded on the {scenario} lane")
            runs.append((f"{scenario} seed {seed}, lane y = {lane_y:.1f} m", lane["start"], rows))
        gnss_sigma = math.sqrt(recorder.gnss_var) if recorder.gnss_var else math.nan
    finally:
        node.close()
        for proc in (estimator, sim):
            if proc is not None:
                _stop(proc)
    return figures_of_runs(runs, compass_offset, gnss_sigma, plot)


def figures_of_runs(runs, compass_offset, gnss_sigma, plot=None) -> dict:
    """The accuracy figures of lanes driven: runs of (name, drive start, rows as take_rows gives them)."""
    series = []
    for name, drive_start, rows in runs:
        t = np.array([r[0] for r in rows])
        terrain = [r[7] for r in rows]
        moving = (np.array([r[6] for r in rows]) > 0.2) & (t > drive_start + ACCELERATION_S)
        changes = [t[i] for i in range(1, len(t))
                   if terrain[i] != terrain[i - 1] and t[i] > drive_start + ACCELERATION_S]
        run = Run(t=t, mu=np.array([r[1] for r in rows]), truth_mu=np.array([r[2] for r in rows]),
                  dtheta_err=np.array([float(wrap_angle(r[3] - compass_offset)) for r in rows]),
                  pos_err=np.hypot([r[4] for r in rows], [r[5] for r in rows]), changes=changes,
                  drive_start=drive_start)
        sequence = [terrain[0]] + [terrain[i] for i in range(1, len(t)) if terrain[i] != terrain[i - 1]]
        series.append((name, run, moving, sequence, sorted(set(r[8] for r in rows))))
    figures = accuracy_figures([Run(r.t[m], r.mu[m], r.truth_mu[m], r.dtheta_err[m], r.pos_err[m], r.changes,
                                    r.drive_start) for _, r, m, _, _ in series])
    figures.update(source="sim: " + "; ".join(name for name, *_ in series), gnss_sigma=gnss_sigma,
                   terrain_sequence=[c for *_, seq, _ in series for c in seq],
                   drive_s=float(sum(r.t[-1] - r.drive_start for _, r, *_ in series)),
                   statuses=sorted(set(s for *_, st in series for s in st)))
    if plot is not None:
        _plot(series, figures, plot)
    return figures


def _plot(series, figures, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, len(series), figsize=(8 * len(series), 8), squeeze=False)
    for col, (name, run, _, _, _) in enumerate(series):
        ax = axes[:, col]
        t = run.t - run.drive_start
        ax[0].plot(t, run.truth_mu, label="truth/traction mu")
        ax[0].plot(t, run.mu, label="estimated mu")
        for c in run.changes:
            ax[0].axvline(c - run.drive_start, color="grey", lw=0.5)
        ax[0].set_title(name)
        ax[0].set_ylabel("mu")
        ax[0].legend()
        ax[1].plot(t, run.dtheta_err)
        ax[1].set_ylabel("dtheta error (rad)")
        ax[2].plot(t, run.pos_err)
        ax[2].set_ylabel("position error (m)")
        ax[2].set_xlabel("time since driving started (s)")
    fig.suptitle(f"estimator in the sim: mu |err| p50 {figures['mu_abs_err_p50']:.3f}, settle {figures['settle_s']:.2f} s, "
                 f"dtheta |err| p50 {figures['dtheta_abs_err']:.4f} rad, position RMSE {figures['pos_rmse_m']:.3f} m")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
