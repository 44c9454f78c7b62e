"""The sim service: SimWorld on Zenoh. It is the only publisher of `clock` and `truth/**`.

One physics thread owns the world (and its GL context): every clock tick it applies the latest
cmd_vel (or stops when that is older than `cmd_timeout` sim seconds), steps the physics, publishes
`clock`, then whichever sensors and truth are due in sim time. It paces itself to
`realtime_factor` (or the pace an episode request names, for that episode), or runs as fast as it
can with `fast`. Episode requests (keys.SIM_EPISODE) are handed to that thread and answered once
it has reset the world. Fault requests (keys.SIM_FAULT, services.sim.faults) corrupt what it publishes
from then on, as failing drivers and clocks would; the physics itself is untouched.
"""
from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Callable, Optional

from common import keys as K
from common.messages import (Clock, CmdVel, EpisodeReply, EpisodeRequest, GnssFix, Imu, Pose3, RgbdFrame, SimFault,
                             SimFaultReply, TraversabilityMap, TruthPose, TruthTerrain, TruthTraction, WheelSpeeds)
from common.memory import trim_heap
from common.node import Node
from services.sim.faults import FaultInjector
from services.sim.ros2_robot import Ros2Robot
from services.sim.settings import SimSettings
from services.sim.world import SimWorld

RESET_TIMEOUT_S = 60.0  # wall seconds a reset query waits for the physics thread
MAX_LAG_S = 0.5  # wall seconds behind schedule before pacing restarts instead of catching up
SLOW_SHARE = 0.8  # below this share of the requested real-time factor the service reports degraded


@dataclass
class _Schedule:
    period: float
    publish: Callable[[], None]
    next_due: float = 0.0


@dataclass
class _ResetJob:
    request: EpisodeRequest
    done: threading.Event = field(default_factory=threading.Event)
    reply: Optional[EpisodeReply] = None


class SimService:
    def __init__(self, node: Node):
        self.node = node
        self.settings: SimSettings = node.settings  # type: ignore[assignment]
        self.ready = threading.Event()
        self.world: Optional[SimWorld] = None
        self._sim_time = 0.0
        self._cmd: Optional[tuple[CmdVel, float]] = None  # (message, sim time when received)
        self._cmd_lock = threading.Lock()
        self._resets: "queue.Queue[_ResetJob]" = queue.Queue()
        self._status_lock = threading.Lock()
        self._status: Optional[EpisodeReply] = None
        self._frame: Optional[tuple[Future, float]] = None  # a camera frame being drawn, its capture time
        self._realtime_factor = self.settings.realtime_factor  # of the running episode; the physics thread's
        self.faults = FaultInjector(self.settings.seed)
        self._faults_lock = threading.Lock()
        self.ros2: Optional[Ros2Robot] = None
        if self.settings.ros2.enabled:  # a ROS 2 robot: sensors and commands only on ROS 2 topics
            self.ros2 = robot = Ros2Robot(node.session, self.settings.ros2, self._on_ros2_cmd,
                                          lambda kind, reason: node.reject(f"ros2/cmd_vel/{kind}", reason))
            self._pub_clock = None
            self._pub_imu, self._pub_gnss, self._pub_rgbd, self._pub_wheels = robot.imu, robot.gnss, robot.rgbd, robot.wheels
        else:
            self._pub_clock = node.publisher(K.CLOCK, Clock, express=True, drop_when_congested=True)  # never stalls physics
            self._pub_imu = node.publisher(K.IMU, Imu)
            self._pub_gnss = node.publisher(K.GNSS, GnssFix)
            self._pub_rgbd = node.publisher(K.RGBD, RgbdFrame)
            self._pub_wheels = node.publisher(K.WHEELS, WheelSpeeds)
            node.subscribe(K.CMD_VEL, CmdVel, self._on_cmd)
            node.rate_target(f"pub/{K.CLOCK}", self.settings.clock_hz)
        self._pub_pose = node.publisher(K.TRUTH_POSE, TruthPose)
        self._pub_traction = node.publisher(K.TRUTH_TRACTION, TruthTraction)
        self._pub_terrain = node.publisher(K.TRUTH_TERRAIN, TruthTerrain)
        self._pub_map = node.publisher(K.TRUTH_MAP, TraversabilityMap)
        node.queryable(K.SIM_EPISODE, EpisodeRequest, self._on_episode)
        node.queryable(K.SIM_FAULT, SimFault, self._on_fault)
        node.every(self.settings.trim_heap_period_s, trim_heap, name="trim_heap", wall=True)
        self._physics = node.thread(self._run, name="physics")

    # ------------------------------------------------------------------ inputs
    def _on_ros2_cmd(self, msg: CmdVel) -> None:
        self.node.stats.count("ros2/cmd_vel")  # commands that came the ROS 2 way (the sim-ros2 test counts them)
        self._on_cmd(msg)

    def _on_cmd(self, msg: CmdVel) -> None:
        rob = self.settings.vehicle
        if abs(msg.v) > rob.max_speed or abs(msg.omega) > rob.max_yaw_rate:
            self.node.stats.count("clamped/cmd_vel")
        with self._cmd_lock:
            self._cmd = (msg, self._sim_time)

    def _on_episode(self, request: EpisodeRequest) -> EpisodeReply:
        if request.action == "status":
            with self._status_lock:
                if self._status is None:
                    return EpisodeReply(ok=False, error="the simulation is still starting")
                return self._status.model_copy()
        job = _ResetJob(request)
        self._resets.put(job)
        if not job.done.wait(RESET_TIMEOUT_S):
            return EpisodeReply(ok=False, error=f"reset not done within {RESET_TIMEOUT_S:.0f} s")
        return job.reply

    def _on_fault(self, request: SimFault) -> SimFaultReply:
        with self._faults_lock:
            try:
                self.faults.start(request.kind, self._sim_time, request.duration_s, request.magnitude)
            except ValueError as exc:
                return SimFaultReply(ok=False, error=str(exc))
            active, offset = self.faults.active(self._sim_time), self.faults.clock_offset
        self.node.log.warning("fault injected: %s for %.1f s%s", request.kind, request.duration_s,
                              "" if request.magnitude is None else f" (magnitude {request.magnitude:g})")
        self.node.stats.count(f"faults/{request.kind}")
        return SimFaultReply(ok=True, active=active, clock_offset=offset)

    def _stamp(self, t: float) -> float:
        """The time the robot reports for physics time t (off by any clock step injected)."""
        return t + self.faults.clock_offset

    def _command(self, now: float) -> tuple[float, float]:
        with self._cmd_lock:
            cmd = self._cmd
        if cmd is None or now - cmd[1] > self.settings.cmd_timeout or cmd[0].mode == "stopped":
            return 0.0, 0.0
        return cmd[0].v, cmd[0].omega

    # ------------------------------------------------------------------ the physics thread
    def _run(self) -> None:
        s = self.settings
        try:
            self.world = SimWorld(s.scenario, s.seed, s)
        except Exception:
            self.node.log.exception("could not build the world")
            self.node.set_status("error", reason="world build failed")
            return
        world = self.world
        schedules = self._schedules(world)
        self._publish_episode_start(world)
        self.ready.set()
        tick = 1.0 / s.clock_hz
        wall0, sim0 = time.monotonic(), world.time
        rtf_wall, rtf_sim = time.monotonic(), world.time
        try:
            while not self.node.stopping.is_set():
                try:
                    job = self._resets.get_nowait()
                except queue.Empty:
                    job = None
                if job is not None:
                    if self._frame is not None:  # a frame of the old episode: finish and drop it
                        self._frame[0].exception()
                        self._frame = None
                    self._reset(world, job)
                    for sch in schedules:
                        sch.next_due = 0.0
                    wall0, sim0 = time.monotonic(), world.time
                    rtf_wall, rtf_sim = wall0, sim0
                world.apply_command(*self._command(world.time))
                world.step(tick)
                now = world.time
                self._sim_time = now
                self._publish_clock(now)
                self._publish_frame(wait=False)
                for sch in schedules:
                    if now + 1e-9 >= sch.next_due:
                        sch.publish()
                        sch.next_due = sch.next_due + sch.period if now - sch.next_due < sch.period else now + sch.period
                self._update_status(world)
                wall = time.monotonic()
                if wall - rtf_wall >= 1.0:
                    rtf = (now - rtf_sim) / (wall - rtf_wall)
                    behind = not s.fast and rtf < SLOW_SHARE * self._realtime_factor
                    self.node.set_status("degraded" if behind else "ok", rtf=round(rtf, 3),
                                         reason="slower than the requested real-time factor" if behind else "")
                    rtf_wall, rtf_sim = wall, now
                if not s.fast:
                    ahead = wall0 + (now - sim0) / self._realtime_factor - wall
                    if ahead > 0:
                        self.node.stopping.wait(ahead)
                    elif ahead < -MAX_LAG_S:
                        wall0, sim0 = wall, now
        finally:
            if self._frame is not None:
                self._frame[0].exception()
            world.close()

    def _schedules(self, world: SimWorld) -> list[_Schedule]:
        s = self.settings
        out = [
            _Schedule(1.0 / s.imu_hz, lambda: self._publish_imu(world)),
            _Schedule(1.0 / s.gnss_hz, lambda: self._publish_gnss(world)),
            _Schedule(1.0 / s.wheels_hz, lambda: self._pub_wheels.put(world.wheels(), stamp=self._stamp(world.time))),
            _Schedule(1.0 / s.truth_hz, lambda: self._publish_truth(world)),
            _Schedule(s.truth_map_period, lambda: self._pub_map.put(world.truth_map(), stamp=self._stamp(world.time))),
        ]
        if world.rendering:
            out.append(_Schedule(1.0 / s.rgbd_hz, lambda: self._capture_frame(world)))
        return out

    def _capture_frame(self, world: SimWorld) -> None:
        """Start rendering a frame; the previous one (if still drawing) is waited for and sent first."""
        self._publish_frame(wait=True)
        self._frame = (world.request_rgbd(), world.time)  # physics time: the faults in force then apply

    def _publish_frame(self, wait: bool) -> None:
        if self._frame is None or not (wait or self._frame[0].done()):
            return
        future, t = self._frame
        self._frame = None
        try:
            frame = future.result()
            with self._faults_lock:
                frame = self.faults.rgbd(frame, t)
            self._pub_rgbd.put(frame, stamp=self._stamp(t))
        except Exception:
            self.node.stats.count("errors/render")
            self.node.log.exception("camera frame failed")

    def _publish_imu(self, world: SimWorld) -> None:
        with self._faults_lock:
            imu = self.faults.imu(world.imu(), world.time)
        self._pub_imu.put(imu, stamp=self._stamp(world.time))

    def _publish_gnss(self, world: SimWorld) -> None:
        fix = world.gnss()
        if fix is not None:
            with self._faults_lock:
                fix = self.faults.gnss(fix, world.time)
        if fix is None:
            self.node.stats.count("gnss_dropouts")
            return
        self._pub_gnss.put(fix, stamp=self._stamp(world.time))

    def _publish_truth(self, world: SimWorld) -> None:
        t = self._stamp(world.time)
        v, omega = world.body_velocity()
        self._pub_pose.put(TruthPose(pose=world.pose(), v=v, omega=omega), stamp=t)
        mu, nu = world.traction()
        vc, wc = world.command
        self._pub_traction.put(TruthTraction(mu=mu, nu=nu, commanded_v=vc, commanded_omega=wc), stamp=t)
        self._pub_terrain.put(TruthTerrain(terrain=world.terrain_under(), sinkage=world.sinkage(), trapped=world.trapped()),
                              stamp=t)

    def _publish_clock(self, now: float) -> None:
        now = self._stamp(now)
        if self.ros2 is not None:
            self.ros2.put_clock(now)
        else:
            self._pub_clock.put(Clock(time=now), stamp=now)

    def _publish_episode_start(self, world: SimWorld) -> None:
        self._update_status(world)
        self._publish_clock(world.time)

    def _reset(self, world: SimWorld, job: _ResetJob) -> None:
        req = job.request
        goal = None
        if req.goal_x is not None or req.goal_y is not None:
            if req.goal_x is None or req.goal_y is None:
                job.reply = EpisodeReply(ok=False, error="a goal needs both goal_x and goal_y")
                job.done.set()
                return
            goal = (req.goal_x, req.goal_y)
        try:
            world.reset(req.scenario, req.seed, req.start, goal)
        except ValueError as exc:
            job.reply = EpisodeReply(ok=False, error=str(exc))
            job.done.set()
            return
        except Exception as exc:  # a world that fails to build must not take the physics thread down
            self.node.log.exception("episode reset failed")
            self.node.stats.count("errors/episode_reset")
            job.reply = EpisodeReply(ok=False, error=f"reset failed: {exc}")
            job.done.set()
            return
        with self._cmd_lock:
            self._cmd = None
        with self._faults_lock:
            self.faults.clear()
        self._realtime_factor = req.realtime_factor or self.settings.realtime_factor
        self._sim_time = world.time
        self._publish_episode_start(world)
        self.node.log.info("episode reset: %s seed %d, real-time factor %g", world.scenario.name,
                           world.scenario.seed, self._realtime_factor)
        with self._status_lock:
            job.reply = self._status.model_copy()
        job.done.set()

    def _update_status(self, world: SimWorld) -> None:
        ep = world.episode
        x, y, yaw = ep.start
        reply = EpisodeReply(ok=True, scenario=ep.scenario, seed=ep.seed, sim_time=world.time,
                             start=Pose3(x=x, y=y, yaw=yaw), goal_x=ep.goal[0] if ep.goal else None,
                             goal_y=ep.goal[1] if ep.goal else None, collisions=ep.collisions, stuck=ep.stuck,
                             trapped=ep.trapped,
                             world_size=world.scenario.size,
                             realtime_factor=None if self.settings.fast else self._realtime_factor)
        with self._status_lock:
            self._status = reply

    def close(self) -> None:
        self.node.stop()
        if self.ros2 is not None:
            self._physics.join(timeout=5.0)  # it may be sending on the ROS 2 publishers
            self.ros2.close()


def build(node: Node) -> SimService:
    return SimService(node)
