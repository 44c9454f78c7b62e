"""`wayfast collect`: drive the simulated robot on its own and record what learning needs.

The stack runs as in the sim profile (deploy.launcher.Launcher), one stack per world seed, unless a
stack is already running. Episodes follow each other without resets (sim time and the estimator's
track run on) and alternate between
- errands: a random goal 6-15 m away, and
- exploration, as a person with a joystick would: straight across a nearby patch of snow, mud, sand,
  tall grass or deep snow, or into an obstacle (tree, rock, wall or building), the border wall included (recorded pushing against it, then
  backing off unrecorded); every kind keeps its share of exploration (EXPLORE_SHARE, or as
  CollectSettings.explore_share sets some kinds' shares). A robot trapped in deep snow stays there: the
  next episode resets the sim instead.
Driver `controller`: MPPI drives (errands with the geometric or blind model, exploration with blind,
so it goes through patches instead of around them); `teleop`: collect itself steers straight at
each goal from the estimator's pose; `auto`: the controller when it is up.
Where patches and obstacles are comes from the scenario generator (the operator knowing the field);
the recording holds only sensors/rgbd (thinned to rgbd_hz of sim time), the estimator's `state`
and cmd_vel, never truth/**. One MCAP file per episode, in the gateway recorder's layout.
"""
from __future__ import annotations

import argparse
import math
import queue
import re
import threading
import time
from contextlib import contextmanager
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm import tqdm

from common import keys as K
from common.cli_options import client_settings
from common.codec import DecodeError, decode, encode, encoding_for, peek_header
from common.messages import (Clock, CmdVel, EpisodeReply, EpisodeRequest, GoalReply, GoalRequest, GoalStatus, Header,
                             Pose3, State)
from common.robot_model import wrap_angle
from common.node import query
from common.session import open_session
from deploy.launcher import Launcher
from services.learner.recording import RecordingWriter
from services.learner.settings import CollectSettings
from services.sim.terrain import GROUND_CLASSES, make_scenario

HARD_GROUND = ("snow", "mud", "sand", "tallgrass", "deepsnow", "crustedmud")
SOLID = ("tree", "rock", "wall", "building")
# Ground that can hold a robot before it reaches an obstacle (over relief, the uphill to it): a drive
# into an obstacle approaches over other ground, so that it ends against the face it is meant to label.
SOFT_GROUND = ("snow", "mud", "sand", "deepsnow", "crustedmud")
# Share of exploration episodes per kind: mostly low-traction ground (what geometry cannot see), and
# enough bumps into each kind of obstacle that the network learns them all.
EXPLORE_SHARE = {**{k: 0.6 / len(HARD_GROUND) for k in HARD_GROUND}, **{k: 0.4 / len(SOLID) for k in SOLID}}
BORDER_FACE_M = 0.1  # the world's border wall: half its thickness (services.sim.model)
# The raw GNSS, IMU and clock too, so a recording exported as a ROS bag can be re-estimated like any
# robot's bag (deploy/bags.py); the dataset reads only frames and state.
RECORDED = (K.RGBD, K.STATE, K.CMD_VEL, K.GNSS, K.IMU, K.CLOCK)
STACK = ["router", "sim", "estimator", "perception", "controller"]
AUTO_DRIVER_WAIT_S = 30.0  # driver "auto": how long to wait for perception and controller before teleop


@dataclass
class EpisodePlan:
    kind: str  # "errand" or "explore:<class>"
    model: str
    start: tuple[float, float, float]
    goal: tuple[float, float]


def _clear(scenario, x: float, y: float, clearance: float) -> bool:
    half = scenario.size / 2.0 - 2.0
    return abs(x) < half and abs(y) < half and all(
        math.hypot(x - o.x, y - o.y) > o.bounding_radius() + clearance for o in scenario.obstacles)


def _targets(scenario, kind: str) -> np.ndarray:
    """World (x, y) of cells of a ground class that no obstacle stands on, of obstacles of a kind, or of
    points on wall faces."""
    if kind in SOLID:
        points = np.array([(o.x, o.y) for o in scenario.obstacles if o.kind == kind]).reshape(-1, 2)
        return np.concatenate([points, _border_points(scenario)]) if kind == "wall" else points
    rows, cols = np.nonzero(scenario.classes == GROUND_CLASSES.index(kind))
    points = np.stack([scenario.origin + (cols + 0.5) * scenario.cell, scenario.origin + (rows + 0.5) * scenario.cell], -1)
    return points[[scenario.terrain_at(float(x), float(y)) == kind for x, y in points]].reshape(-1, 2)


def _border_points(scenario, step: float = 1.0) -> np.ndarray:
    """Points 1 m apart on the inner face of the world's border wall, away from the corners."""
    face = scenario.size / 2.0 - BORDER_FACE_M
    t = np.arange(-face + 2.0, face - 2.0 + 1e-9, step)
    side = np.full_like(t, face)
    return np.concatenate([np.stack(xy, -1) for xy in ((side, t), (-side, t), (t, side), (t, -side))])


def explore_shares(overrides: dict[str, float]) -> dict[str, float]:
    """EXPLORE_SHARE with some kinds' shares set (CollectSettings.explore_share); the other kinds split
    what is left in their default proportions."""
    unknown = sorted(set(overrides) - set(EXPLORE_SHARE))
    if unknown:
        raise ValueError(f"explore share for unknown kind(s) {', '.join(unknown)}; kinds: {', '.join(EXPLORE_SHARE)}")
    bad = {k: v for k, v in overrides.items() if not 0.0 <= v <= 1.0}
    if bad or sum(overrides.values()) > 1.0 + 1e-9:
        raise ValueError(f"explore shares must each be in [0, 1] and sum to at most 1, got {overrides}")
    rest = {k: v for k, v in EXPLORE_SHARE.items() if k not in overrides}
    left = 1.0 - sum(overrides.values())
    return {**{k: v * left / sum(rest.values()) for k, v in rest.items()}, **overrides}


def pick_kind(kinds: list[str], explored: Optional[Counter], rng: np.random.Generator,
              shares: dict[str, float] = EXPLORE_SHARE) -> str:
    """The kind furthest behind its share of the exploration so far (ties at random); without a
    history, a draw by share. A kind whose share is 0 is picked only when no other is there."""
    pool = [k for k in kinds if shares[k] > 0] or kinds
    share = np.array([shares[k] or 1.0 for k in pool])
    if explored is None:
        return pool[int(rng.choice(len(pool), p=share / share.sum()))]
    deficit = share * (sum(explored.values()) + 1) - np.array([explored[k] for k in pool])
    return pool[int(rng.choice(np.flatnonzero(deficit >= deficit.max() - 1e-9)))]


def plan_episode(scenario, rng: np.random.Generator, explore: bool, errand_model: str = "geometric",
                 origin: Optional[tuple[float, float]] = None, explored: Optional[Counter] = None,
                 tries: int = 400, shares: dict[str, float] = EXPLORE_SHARE) -> EpisodePlan:
    """Start and goal for one episode (exploration aims straight across a hard patch or into an obstacle).

    origin: where the robot is; the episode then starts there (no reset) and aims at something near it.
    explored: exploration episodes so far per kind, updated here; it keeps every kind in its share
    (`shares`, from explore_shares)."""
    kinds = [k for k in HARD_GROUND + SOLID if len(_near(_targets(scenario, k), origin))] if explore else []
    while kinds:
        kind = pick_kind(kinds, explored, rng, shares)
        plan = _explore_plan(scenario, rng, kind, origin, tries)
        if plan is not None:
            if explored is not None:
                explored[kind] += 1
            return plan
        kinds.remove(kind)
    for _ in range(tries):
        if origin is None:
            sx, sy = rng.uniform(-scenario.size / 2 + 2, scenario.size / 2 - 2, 2)
            if not _clear(scenario, sx, sy, 1.0):
                continue
        else:
            sx, sy = origin
        d, a = rng.uniform(6.0, 15.0), rng.uniform(-math.pi, math.pi)
        gx, gy = sx + d * math.cos(a), sy + d * math.sin(a)
        if _clear(scenario, gx, gy, 1.0):
            yaw = a + rng.uniform(-0.5, 0.5)
            return EpisodePlan("errand", errand_model, (float(sx), float(sy), float(yaw)), (float(gx), float(gy)))
    raise RuntimeError(f"no free start and goal found in {scenario.name} seed {scenario.seed}")


def _explore_plan(scenario, rng: np.random.Generator, kind: str, origin: Optional[tuple[float, float]],
                  tries: int) -> Optional[EpisodePlan]:
    """Straight across a patch of `kind` (the goal 3 m past it) or into an obstacle (the goal 2 m behind it,
    out of reach, so the robot pushes against it); None if no target of that kind works from here."""
    targets = _near(_targets(scenario, kind), origin)
    for _ in range(tries if len(targets) else 0):
        tx, ty = targets[int(rng.integers(len(targets)))]
        if origin is None:
            heading = rng.uniform(-math.pi, math.pi)
            back = rng.uniform(3.0, 7.0)
            sx, sy = tx - back * math.cos(heading), ty - back * math.sin(heading)
        else:
            sx, sy = origin
            heading = math.atan2(ty - sy, tx - sx)
        beyond = 2.0 if kind in SOLID else 3.0
        gx, gy = tx + beyond * math.cos(heading), ty + beyond * math.sin(heading)
        # Behind the border wall is outside the world: fine for a goal that is never reached.
        inside = kind in SOLID or (abs(gx) < scenario.size / 2 - 1.5 and abs(gy) < scenario.size / 2 - 1.5)
        firm = kind not in SOLID or _firm_approach(scenario, (sx, sy), (tx, ty))
        if inside and firm and (origin is not None or _clear(scenario, sx, sy, 1.0)):
            return EpisodePlan(f"explore:{kind}", "blind", (float(sx), float(sy), float(heading)), (float(gx), float(gy)))
    return None


def _firm_approach(scenario, start: tuple[float, float], target: tuple[float, float], step: float = 0.1) -> bool:
    """No SOFT_GROUND on the straight drive from start until it meets what stands at target."""
    n = int(math.dist(start, target) / step) + 1
    for x, y in zip(np.linspace(start[0], target[0], n), np.linspace(start[1], target[1], n)):
        here = scenario.terrain_at(float(x), float(y))
        if here in SOLID:
            return True
        if here in SOFT_GROUND:
            return False
    return True


def _near(points: np.ndarray, origin: Optional[tuple[float, float]], lo: float = 3.0, hi: float = 10.0) -> np.ndarray:
    if origin is None or not len(points):
        return points
    d = np.hypot(points[:, 0] - origin[0], points[:, 1] - origin[1])
    return points[(d >= lo) & (d <= hi)]


def zenoh_encoding(cls):
    import zenoh

    return zenoh.Encoding(encoding_for(cls))


def header_stamp(payload: bytes) -> Optional[float]:
    """A message's header stamp without unpacking its arrays."""
    stamp = (peek_header(payload) or {}).get("stamp")
    return float(stamp) if isinstance(stamp, (int, float)) else None


class EpisodeRecorder:
    """Records RECORDED keys of one robot into one MCAP file; frames thinned to `rgbd_hz` of sim time.

    Zenoh callbacks only queue the bytes; a writer thread does the disk work."""

    def __init__(self, session, keys: K.Keys, path: Path, rgbd_hz: float, metadata: dict):
        self.path, self.period = path, 1.0 / rgbd_hz
        self._writer = RecordingWriter(path, keys.robot, metadata)
        self._queue: queue.Queue = queue.Queue(maxsize=4000)
        self._last_frame = -math.inf
        self.dropped = 0
        self._thread = threading.Thread(target=self._write_loop, name="collect-writer", daemon=True)
        self._thread.start()
        self._subs = [session.declare_subscriber(keys(rel), self._on(rel)) for rel in RECORDED]

    def _on(self, relative: str):
        def cb(sample) -> None:
            payload = sample.payload.to_bytes()
            stamp = header_stamp(payload)
            if relative == K.RGBD:
                if stamp is None:
                    return
                if stamp < self._last_frame:  # the clock went back: a reset
                    self._last_frame = -math.inf
                if stamp - self._last_frame < self.period - 1e-6:
                    return
                self._last_frame = stamp
            try:
                self._queue.put_nowait((relative, str(sample.encoding), payload, time.time_ns(), stamp))
            except queue.Full:
                self.dropped += 1

        return cb

    def _write_loop(self) -> None:
        while (item := self._queue.get()) is not None:
            self._writer.add_raw(*item)

    @property
    def frames(self) -> int:
        return self._writer.counts.get(K.RGBD, 0)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._queue.put(None)
        self._thread.join()
        self._writer.close()


class SimClockWatch:
    """Sim time, goal status and the estimator's latest state."""

    def __init__(self, session, keys: K.Keys):
        self.time = 0.0
        self.status: Optional[GoalStatus] = None
        self.state: Optional[State] = None
        self._subs = [session.declare_subscriber(keys(K.CLOCK), self._clock),
                      session.declare_subscriber(keys(K.GOAL_STATUS), self._status),
                      session.declare_subscriber(keys(K.STATE), self._state)]

    def _state(self, sample) -> None:
        try:
            self.state = decode(sample.payload.to_bytes(), State, str(sample.encoding))
        except DecodeError:
            pass

    def _clock(self, sample) -> None:
        try:
            self.time = decode(sample.payload.to_bytes(), Clock, str(sample.encoding)).time
        except DecodeError:
            pass

    def _status(self, sample) -> None:
        try:
            self.status = decode(sample.payload.to_bytes(), GoalStatus, str(sample.encoding))
        except DecodeError:
            pass

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def teleop_command(state: State, goal: tuple[float, float], s: CollectSettings) -> tuple[float, float]:
    """(v, omega) straight at the goal from the estimated pose: turn toward it, slow while facing away."""
    p = state.pose
    error = wrap_angle(math.atan2(goal[1] - p.y, goal[0] - p.x) - p.yaw)
    omega = max(-s.teleop_max_yaw_rate, min(s.teleop_max_yaw_rate, s.teleop_gain * error))
    return s.teleop_speed * max(0.0, math.cos(error)), omega


def run_episode(session, keys: K.Keys, watch: SimClockWatch, plan: EpisodePlan, scenario: str, seed: int,
                path: Path, s: CollectSettings, bar: tqdm, teleop: bool = False,
                reset: bool = False) -> tuple[float, int, bool]:
    """One recorded episode, from a reset at the plan's start or from where the robot is; returns the sim
    seconds driven, the frames recorded and whether the robot was trapped (it cannot drive out: the next
    episode resets).

    Returns (sim seconds driven, frames recorded)."""
    from deploy.mission import use_model

    if not teleop:
        use_model(session, keys, plan.model)
    if reset:
        start = Pose3(x=plan.start[0], y=plan.start[1], yaw=plan.start[2])
        reply = query(session, keys(K.SIM_EPISODE), EpisodeRequest(action="reset", scenario=scenario, seed=seed,
                      start=start, goal_x=plan.goal[0], goal_y=plan.goal[1]), EpisodeReply, timeout=90.0)
        if not reply.ok:
            raise RuntimeError(f"sim refused the episode: {reply.error}")
        time.sleep(1.0)  # the estimator settles on the new pose before the goal
    recorder = EpisodeRecorder(session, keys, path, s.rgbd_hz,
                               {"scenario": scenario, "seed": seed, "kind": plan.kind, "model": plan.model})
    cmd = session.declare_publisher(keys(K.CMD_VEL), encoding=zenoh_encoding(CmdVel)) if teleop else None
    driver = Teleop(cmd, s) if teleop else None
    stuck = False
    try:
        watch.status = None
        if not teleop:
            goal = query(session, keys(K.GOAL), GoalRequest(action="set", x=plan.goal[0], y=plan.goal[1],
                         tolerance=s.goal_tolerance, client="collect"), GoalReply)
            if not goal.accepted:
                raise RuntimeError(f"goal refused: {goal.reason}")
        t0 = last = watch.time
        stuck_since: Optional[float] = None
        next_poll = time.monotonic() + 2.0
        while watch.time - t0 < s.episode_s:
            now = watch.time
            if driver is not None:
                if driver.step(watch.state, now, plan.goal):
                    break
                time.sleep(0.05)
            else:
                time.sleep(0.2)
            if now >= last + 1.0:  # whole sim seconds keep the bar readable
                bar.update(int(now - last))
                last += int(now - last)
            status = watch.status
            if status is not None and status.status in ("reached", "failed", "canceled") and now - t0 > 2.0:
                break
            pushing = driver is not None and driver.pushing(watch.state)
            if not pushing and time.monotonic() > next_poll:
                next_poll = time.monotonic() + 2.0
                pushing = query(session, keys(K.SIM_EPISODE), EpisodeRequest(action="status"), EpisodeReply).stuck
            if pushing:
                stuck_since = now if stuck_since is None else stuck_since
                if now - stuck_since > s.stuck_record_s:  # enough of mu ~ 0 against the obstacle
                    stuck = True
                    break
            else:
                stuck_since = None
        bar.update(max(0, int(round(watch.time - last))))
        driven = watch.time - t0
    finally:
        recorder.close()
    if driver is not None:
        if stuck:  # back off the obstacle, unrecorded, so the next episode starts free
            driver.reverse(watch, s.backoff_s)
        driver.stop(watch.time)
        cmd.undeclare()
    else:
        query(session, keys(K.GOAL), GoalRequest(action="cancel", client="collect"), GoalReply)
    trapped = query(session, keys(K.SIM_EPISODE), EpisodeRequest(action="status"), EpisodeReply).trapped
    return driven, recorder.frames, trapped


class Teleop:
    """Steers straight at a goal from the estimator's pose, one command per sim tick seen."""

    def __init__(self, publisher, s: CollectSettings):
        self.pub, self.s = publisher, s
        self.seq, self.sent_stamp = 0, -math.inf
        self.v = 0.0

    def _put(self, stamp: float, v: float, omega: float, mode: str = "tracking") -> None:
        stamp = max(stamp, self.sent_stamp + 1e-3)  # the estimator rejects repeated stamps
        self.seq, self.sent_stamp, self.v = self.seq + 1, stamp, v
        self.pub.put(encode(CmdVel(header=Header(stamp=stamp, seq=self.seq, frame_id="base"), v=v, omega=omega,
                                   mode=mode)))

    def step(self, state: Optional[State], now: float, goal: tuple[float, float]) -> bool:
        """Send the next command; True once the goal is reached."""
        if state is None or state.status == "initializing" or now <= self.sent_stamp:
            return False
        if math.hypot(goal[0] - state.pose.x, goal[1] - state.pose.y) < self.s.goal_tolerance:
            return True
        self._put(now, *teleop_command(state, goal, self.s))
        return False

    def pushing(self, state: Optional[State]) -> bool:
        """Commanding forward while the estimator says the robot does not move."""
        return state is not None and self.v > 0.3 and abs(state.v) < 0.05

    def reverse(self, watch: "SimClockWatch", seconds: float) -> None:
        end = watch.time + seconds
        while watch.time < end:
            if watch.time > self.sent_stamp:
                self._put(watch.time, -0.4, 0.0)
            time.sleep(0.05)

    def stop(self, now: float) -> None:
        self._put(now, 0.0, 0.0, "stopped")


def router_listening(endpoints: list[str], timeout: float = 0.5) -> bool:
    """Whether any of the profile's tcp endpoints accepts a connection (a stack is already up)."""
    import socket

    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto != "tcp" or not port.isdigit():
            continue
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
                return True
        except OSError:
            continue
    return False


@contextmanager
def stack(profile: str, settings: CollectSettings, log_dir: str, seed: int):
    """The sim stack for driving: the running one if its router answers, else one started (and stopped) here
    in the world of `seed`. Yields (client settings, whether the stack is ours)."""
    client = client_settings(argparse.Namespace(profile=profile, connect=None, robot=None), "collect")
    launcher = None
    if not router_listening(client.zenoh.connect):
        overrides = [f"sim.realtime_factor={settings.realtime_factor}", f"sim.scenario={settings.scenario}",
                     f"sim.seed={seed}", f"perception.model={settings.model}"]
        # Teleop needs neither perception nor the controller: their cores go to the sim.
        services = [n for n in STACK if n not in ("perception", "controller")] if settings.driver == "teleop" else STACK
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        console = open(Path(log_dir) / "stack.log", "a")  # the progress bar keeps the terminal
        launcher = Launcher(profile, services, overrides, log_dir=log_dir, console=console)
        launcher.start()
    stop = threading.Event()

    def supervise():
        while not stop.wait(0.5):
            launcher.poll()

    if launcher is not None:
        threading.Thread(target=supervise, name="supervise", daemon=True).start()
    try:
        yield client, launcher is not None
    finally:
        stop.set()
        if launcher is not None:
            launcher.stop()
            console.close()


RECORDING_NAME = re.compile(r"^(?P<scenario>.+)-s(?P<seed>\d+)-e\d{3}-")


def recording_name(scenario: str, seed: int, episode: int, kind: str) -> str:
    """An episode's recording: `<scenario>-s<seed>-e<episode>-<kind>`, so the name says which world it drove."""
    return f"{scenario}-s{seed}-e{episode:03d}-{kind.replace(':', '-')}"


def recording_world(name: str) -> Optional[tuple[str, int]]:
    """(scenario, seed) of a recording collect named; None for any other name (an online buffer's, a robot's)."""
    m = RECORDING_NAME.match(name)
    return (m["scenario"], int(m["seed"])) if m else None


def collect(settings: CollectSettings, out: str | Path, log_dir: str = "logs", profile: str = "sim") -> list[Path]:
    """Drive `settings.minutes` sim minutes, shared among the worlds of `settings.seeds`; returns the recordings.

    Each world gets its own stack (started here unless one is running), and the robot drives from one
    goal to the next without resets, so sim time runs on and the estimator's track stays continuous."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = settings
    rng = np.random.default_rng(s.seed)
    paths: list[Path] = []
    per_world = s.minutes * 60.0 / len(s.seeds)
    bar = tqdm(total=round(s.minutes * 60.0), desc="collect (sim s)", unit="s")
    episode, explored = 0, Counter()
    try:
        for seed in s.seeds:
            with stack(profile, s, log_dir, seed) as (client, ours):
                episode = drive_world(client, s, seed, per_world, not ours, rng, out, paths, bar, episode, explored)
    finally:
        bar.close()
    return paths


def drive_world(client, s: CollectSettings, seed: int, seconds: float, reset_first: bool,
                rng: np.random.Generator, out: Path, paths: list[Path], bar: tqdm, episode: int,
                explored: Counter) -> int:
    from deploy.mission import wait_for_services

    shares = explore_shares(s.explore_share)
    session = open_session(client.zenoh)
    keys = K.Keys(client.robot)
    watch = SimClockWatch(session, keys)
    try:
        missing = wait_for_services(session, keys, ["sim", "estimator"], s.startup_timeout_s)
        if missing:
            raise RuntimeError(f"services not up after {s.startup_timeout_s:.0f} s: {', '.join(missing)}")
        teleop = s.driver == "teleop"
        if not teleop:
            wait = s.startup_timeout_s if s.driver == "controller" else AUTO_DRIVER_WAIT_S
            missing = wait_for_services(session, keys, ["perception", "controller"], wait)
            if missing and s.driver == "controller":
                raise RuntimeError(f"services not up after {wait:.0f} s: {', '.join(missing)}")
            teleop = bool(missing)
        if teleop:
            tqdm.write("collect: driving by teleop (straight at each goal from the estimator's pose)")
        scenario = make_scenario(s.scenario, seed)  # the sim's generator: the field as an operator knows it
        reset = reset_first
        wait_for_pose(watch, s.startup_timeout_s)
        driven = 0.0
        while driven < seconds:
            here = None if reset else (watch.state.pose.x, watch.state.pose.y)
            plan = plan_episode(scenario, rng, rng.random() < s.explore_fraction, s.model, origin=here,
                                explored=explored, shares=shares)
            path = out / f"{recording_name(s.scenario, seed, episode, plan.kind)}.mcap"
            took, frames, reset = run_episode(session, keys, watch, plan, s.scenario, seed, path, s, bar, teleop, reset)
            driven += took
            episode += 1
            if frames < 4:
                path.unlink(missing_ok=True)
            else:
                paths.append(path)
            bar.set_postfix(world=seed, episodes=episode, files=len(paths))
    finally:
        watch.close()
        session.close()
    return episode


def wait_for_pose(watch: SimClockWatch, timeout: float) -> None:
    end = time.monotonic() + timeout
    while watch.state is None or watch.state.status == "initializing":
        if time.monotonic() > end:
            raise RuntimeError(f"no estimator state within {timeout:.0f} s")
        time.sleep(0.2)
