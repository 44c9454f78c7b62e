"""One navigation mission through the running stack, as an operator (and an evaluator) sees it.

Used by `make demo` and by the navigation benchmark: pick the perception model, reset the sim's
episode, wait for that model's map, send the goal through the `goal` queryable, and follow
`goal/status` and the sim's ground truth until the goal is reached, the mission fails or time
runs out.
Truth is read here for evaluation only; no stack service reads it.
"""
from __future__ import annotations

import argparse
import math
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np
import zenoh

from common import keys as K
from common.cli_options import client_settings
from common.codec import DecodeError, decode
from common.config import read_profile
from common.session import open_session
from common.testing import free_port
from common.messages import (Clock, EpisodeReply, EpisodeRequest, GoalReply, GoalRequest, GoalStatus, ModelReply,
                             ModelRequest, TraversabilityMap, TruthPose, TruthTraction)
from common.node import QueryError, query


@dataclass
class MissionResult:
    outcome: str  # reached / failed / timeout / collision / trapped / stuck
    scenario: str
    seed: int
    model: str
    start: tuple[float, float, float]
    goal: tuple[float, float]
    time_s: float
    path_length_m: float
    straight_m: float
    final_distance_m: float
    collisions: int
    stuck: bool
    mean_true_mu: float
    realtime_factor: Optional[float]  # the pace asked of the sim (None: as fast as it can)
    wall_s: float  # wall seconds the mission took, for time_s sim seconds
    trajectory: np.ndarray = field(repr=False)
    world: Optional[TraversabilityMap] = field(default=None, repr=False)
    detail: str = ""  # the last goal status's detail (why it failed)
    trapped: bool = False  # high-centred in a deep layer at some time in the mission (the sim's truth)

    @property
    def success(self) -> bool:
        return self.outcome == "reached" and self.collisions == 0 and not self.stuck and self.final_distance_m <= 1.0

    def summary(self) -> dict:
        """The episode as JSON-ready values, its trajectory (x, y, yaw) thinned to about 10 cm steps."""
        fields = {k: v for k, v in self.__dict__.items() if k not in ("trajectory", "world")}
        return fields | {"success": self.success, "trajectory": _thinned(self.trajectory).round(3).tolist()}


def _thinned(trajectory: np.ndarray, step_m: float = 0.1) -> np.ndarray:
    """The poses of a trajectory at least step_m apart along it (the first and last always kept)."""
    if len(trajectory) < 3:
        return trajectory
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trajectory[:, :2], axis=0), axis=1))])
    keep = np.flatnonzero(np.diff(np.floor(travelled / step_m), prepend=-1.0) > 0)
    return trajectory[np.unique(np.r_[keep, len(trajectory) - 1])]


def decoding(cls, handle):
    """A Zenoh subscriber callback that hands `handle` each sample decoded as `cls` (and skips the rest)."""
    def on_sample(sample):
        try:
            handle(decode(sample.payload.to_bytes(), cls, str(sample.encoding)))
        except DecodeError:
            pass

    return on_sample


class _Watch:
    """Latest goal status, sim time, truth pose trail and traction samples."""

    def __init__(self, session: zenoh.Session, keys: K.Keys):
        self.lock = threading.Lock()
        self.status: Optional[GoalStatus] = None
        self.sim_time = 0.0
        self.trail: list[tuple[float, float, float, float]] = []
        self.true_mu: list[float] = []
        self.world: Optional[TraversabilityMap] = None
        self._subs = [
            session.declare_subscriber(keys(K.GOAL_STATUS), decoding(GoalStatus, self._status)),
            session.declare_subscriber(keys(K.CLOCK), decoding(Clock, self._clock)),
            session.declare_subscriber(keys(K.TRUTH_POSE), decoding(TruthPose, self._pose)),
            session.declare_subscriber(keys(K.TRUTH_TRACTION), decoding(TruthTraction, self._traction)),
            session.declare_subscriber(keys(K.TRUTH_MAP), decoding(TraversabilityMap, self._world)),
        ]

    def _status(self, m: GoalStatus):
        self.status = m

    def _clock(self, m: Clock):
        self.sim_time = m.time

    def _pose(self, m: TruthPose):
        with self.lock:
            self.trail.append((m.header.stamp, m.pose.x, m.pose.y, m.pose.yaw))

    def _traction(self, m: TruthTraction):
        if abs(m.commanded_v) > 0.1:
            with self.lock:
                self.true_mu.append(m.mu)

    def _world(self, m: TraversabilityMap):
        self.world = m

    def reset(self):
        with self.lock:
            self.trail.clear()
            self.true_mu.clear()
        self.status = None

    def close(self):
        for s in self._subs:
            s.undeclare()


# A mission needs these services to answer, not only to be up: the query each answers. (run_service
# declares a health token once the service is built, but a token can outlive what serves behind it, and a
# node that is not a run_service service announces as soon as it joins: on a fresh machine the controller
# compiles its rollout kernel first, and make demo's goal once went unanswered.)
SERVING = {"perception": (K.PERCEPTION_MODEL, ModelRequest, ModelReply),
           "controller": (K.GOAL, GoalRequest, GoalReply)}


def serves(session: zenoh.Session, keys: K.Keys, service: str) -> bool:
    """Whether `service` answers the query that says it is built (services without one: always)."""
    if service not in SERVING:
        return True
    key, request_cls, reply_cls = SERVING[service]
    try:
        query(session, keys(key), request_cls(action="get", client="mission"), reply_cls, timeout=2.0)
        return True
    except QueryError:
        return False


def wait_for_services(session: zenoh.Session, keys: K.Keys, services: list[str], timeout: float) -> list[str]:
    """Wait until every service's liveliness token is up and it serves; returns those still missing."""
    end = time.monotonic() + timeout
    missing = list(services)
    while time.monotonic() < end:
        alive = {str(r.ok.key_expr).rsplit("/", 1)[-1]
                 for r in session.liveliness().get(keys.health("*"), timeout=1.0) if r.ok is not None}
        missing = [s for s in services if s not in alive or not serves(session, keys, s)]
        if not missing:
            return []
        time.sleep(0.5)
    return missing


def wait_for_perception(session: zenoh.Session, keys: K.Keys, timeout: float) -> bool:
    """Wait until perception answers on `perception/model` (as after `launcher.resume`), token or not."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if serves(session, keys, "perception"):
            return True
        time.sleep(0.5)
    return False


def wait_for_map(session: zenoh.Session, keys: K.Keys, model_id: str, timeout: float) -> bool:
    """Wait for a traversability map made by `model_id`: the controller drives on the last map it got,
    which until then may be another method's."""
    arrived = threading.Event()

    def on_map(sample):
        try:
            if decode(sample.payload.to_bytes(), TraversabilityMap, str(sample.encoding)).model_id == model_id:
                arrived.set()
        except DecodeError:
            pass

    sub = session.declare_subscriber(keys(K.TRAVERSABILITY), on_map)
    try:
        return arrived.wait(timeout)
    finally:
        sub.undeclare()


def use_model(session: zenoh.Session, keys: K.Keys, name: str, timeout: float = 60.0) -> ModelReply:
    reply = query(session, keys(K.PERCEPTION_MODEL), ModelRequest(action="swap", name=name, client="mission"),
                  ModelReply, timeout=timeout)
    if not reply.ok:
        raise RuntimeError(f"perception refused model {name!r}: {reply.error}")
    return reply


def run_mission(session: zenoh.Session, keys: K.Keys, scenario: str, seed: int, model: str,
                time_limit_s: float = 180.0, progress: Callable[[str], None] = print,
                goal: Optional[tuple[float, float]] = None, select_model: bool = True,
                realtime_factor: Optional[float] = None,
                on_tick: Optional[Callable[[float], None]] = None) -> MissionResult:
    """One mission driven on the maps of `model` (their model_id); perception is switched to it unless
    `select_model` is False (the maps come from elsewhere, as the navigation benchmark's oracle).
    The sim runs it at `realtime_factor` (None: the sim's own setting). `on_tick(t)` is called about
    every 0.1 s with the sim seconds since the goal was sent (a benchmark injects its faults there)."""
    watch = _Watch(session, keys)
    try:
        map_id = use_model(session, keys, model).active.name if select_model else model
        request = EpisodeRequest(action="reset", scenario=scenario, seed=seed,
                                 goal_x=None if goal is None else goal[0], goal_y=None if goal is None else goal[1],
                                 realtime_factor=realtime_factor)
        episode = query(session, keys(K.SIM_EPISODE), request, EpisodeReply, timeout=60.0)
        if not episode.ok:
            raise RuntimeError(f"sim refused the episode: {episode.error}")
        start = (episode.start.x, episode.start.y, episode.start.yaw)
        gx, gy = episode.goal_x, episode.goal_y
        time.sleep(1.0)  # let the estimator settle on the new pose before the goal arrives
        if not wait_for_map(session, keys, map_id, timeout=30.0):
            raise RuntimeError(f"no traversability map from {map_id!r} within 30 s")
        watch.reset()
        reply = query(session, keys(K.GOAL), GoalRequest(action="set", x=gx, y=gy, client="mission"), GoalReply)
        if not reply.accepted:
            raise RuntimeError(f"goal refused: {reply.reason}")
        progress(f"{scenario} seed {seed} [{model}]: start ({start[0]:.1f}, {start[1]:.1f}) -> goal ({gx:.1f}, {gy:.1f})")
        t0, wall0 = watch.sim_time, time.monotonic()
        last_print = time.monotonic()
        outcome = "timeout"
        while watch.sim_time - t0 < time_limit_s:
            status = watch.status
            if status is not None and status.status in ("reached", "failed", "canceled") and watch.sim_time - t0 > 1.0:
                outcome = status.status
                break
            if on_tick is not None:
                on_tick(watch.sim_time - t0)
            if time.monotonic() - last_print > 5.0:
                last_print = time.monotonic()
                d = status.distance if status is not None and status.distance is not None else float("nan")
                progress(f"  t={watch.sim_time - t0:5.1f} s  status={status.status if status else '-':8s} "
                         f"distance={d:5.1f} m")
            time.sleep(0.1)
        elapsed, wall = watch.sim_time - t0, time.monotonic() - wall0
        detail = watch.status.detail if watch.status is not None else ""
        query(session, keys(K.GOAL), GoalRequest(action="cancel", client="mission"), GoalReply)
        final = query(session, keys(K.SIM_EPISODE), EpisodeRequest(action="status"), EpisodeReply, timeout=30.0)
        with watch.lock:
            trail = np.array([p[1:] for p in watch.trail]) if watch.trail else np.array([start])
            mus = list(watch.true_mu)
        steps = np.diff(trail[:, :2], axis=0)
        end_xy = trail[-1, :2]
        final_distance = math.hypot(end_xy[0] - gx, end_xy[1] - gy)
        if outcome == "reached" and final.collisions:
            outcome = "collision"
        if outcome != "reached" and final.trapped:
            outcome = "trapped"
        elif outcome != "reached" and final.stuck:
            outcome = "stuck"
        return MissionResult(outcome=outcome, scenario=scenario, seed=seed, model=model, start=start, goal=(gx, gy),
                             time_s=elapsed, path_length_m=float(np.linalg.norm(steps, axis=1).sum()),
                             straight_m=math.hypot(gx - start[0], gy - start[1]), final_distance_m=final_distance,
                             collisions=final.collisions, stuck=final.stuck, trapped=final.trapped,
                             mean_true_mu=float(np.mean(mus)) if mus else float("nan"),
                             realtime_factor=episode.realtime_factor, wall_s=wall, trajectory=trail,
                             world=watch.world, detail=detail)
    finally:
        watch.close()


def plot_missions(results: list[MissionResult], path, title: str) -> None:
    """One panel per world (scenario, seed): its true traction map under every method's trajectory there."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds: dict[tuple[str, int], list[MissionResult]] = {}
    for res in results:
        worlds.setdefault((res.scenario, res.seed), []).append(res)
    cols = min(len(worlds), 3)
    rows = -(-len(worlds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols + 1.2, 4.6 * rows + 0.6), squeeze=False)
    colors: dict[str, str] = {}
    image = None
    for ax, ((scenario, seed), runs) in zip(axes.flat, worlds.items()):
        world = next((r.world for r in runs if r.world is not None), None)
        if world is not None:
            h, w = world.mu.shape
            r = world.resolution
            extent = (world.origin_x - r / 2, world.origin_x + (w - 0.5) * r, world.origin_y - r / 2,
                      world.origin_y + (h - 0.5) * r)
            image = ax.imshow(world.mu, origin="lower", extent=extent, cmap="RdYlGn", vmin=0, vmax=1, alpha=0.8)
        for res in runs:
            c = colors.setdefault(res.model, f"C{len(colors)}")
            ax.plot(res.trajectory[:, 0], res.trajectory[:, 1], color=c, lw=1.6,
                    label=f"{res.model} ({'reached' if res.success else res.outcome})")
        ax.plot(*runs[0].start[:2], "o", color="k", ms=6)
        ax.plot(*runs[0].goal, "*", color="k", ms=14)
        ax.add_patch(plt.Circle(runs[0].goal, 1.0, fill=False, color="k", ls="--"))
        ax.set_title(f"{scenario} seed {seed}", fontsize=10)
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=7)
    for ax in axes.flat[len(worlds):]:
        ax.axis("off")
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.7, label="true traction mu")
    fig.suptitle(title)
    fig.savefig(path, dpi=100)
    plt.close(fig)


@contextmanager
def stack_on_free_port(profile: str, out: Path, services: Optional[list[str]] = None, overrides: list[str] = (),
                       **sections) -> Iterator[tuple]:
    """The profile's stack, each service its own process under the launcher, on a free loopback port
    (so it never meets another stack on the machine), `sections` updating per-service settings and
    the logs in `out`. Yields (launcher, session, keys) once every service is up and perception (when
    it runs) answers; stops it all on the way out. `launcher.client_settings` reaches the stack."""
    from deploy.launcher import Launcher, profile_on_port

    with tempfile.TemporaryDirectory() as tmp:
        path = profile_on_port(profile, free_port(), Path(tmp) / "stack.yaml", **sections)
        names = services or read_profile(path).get("services", [])
        log = open(out / "services.log", "w")
        launcher = Launcher(str(path), services=names, overrides=list(overrides), log_dir=out / "logs", console=log)
        settings = client_settings(argparse.Namespace(profile=str(path), connect=None, robot=None))
        launcher.client_settings = settings
        launcher.start()
        session = open_session(settings.zenoh)
        keys = K.Keys(settings.robot)
        try:
            missing = wait_for_services(session, keys, [n for n in names if n != "router"], timeout=240)
            if missing:
                raise SystemExit(f"services did not come up: {missing}; see {out / 'services.log'}")
            yield launcher, session, keys
        finally:
            session.close()
            launcher.stop()
            log.close()
