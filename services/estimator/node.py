"""Wires the estimator to Zenoh: sensors and commands in, `state` out at the publish rate."""
from __future__ import annotations

import queue

import zenoh

from common import keys as K
from common.messages import CmdVel, GnssFix, Imu, Pose3, State
from common.node import Node
from services.estimator.estimator import StateSnapshot, TractionEstimator
from services.estimator.settings import EstimatorSettings

# Diagnostics know ok / degraded / error; an estimator that is still initializing is not yet usable.
_DIAGNOSTIC_STATUS = {"ok": "ok", "degraded": "degraded", "initializing": "degraded"}


def commanded(msg: CmdVel) -> tuple[float, float]:
    """(v, omega) the robot was told to drive: a stopped command is zero whatever it carries."""
    return (0.0, 0.0) if msg.mode == "stopped" else (msg.v, msg.omega)


def state_message(snap: StateSnapshot) -> State:
    """The `state` message of a snapshot (unstamped: the publisher stamps it)."""
    msg = State(pose=Pose3(x=snap.x, y=snap.y, z=snap.z, roll=snap.roll, pitch=snap.pitch, yaw=snap.yaw),
                v=snap.v, omega=snap.omega, mu=snap.mu, nu=snap.nu, compass_offset=snap.compass_offset,
                covariance=snap.covariance, status=snap.status)
    msg.header.frame_id = "world"
    return msg


class EstimatorApp:
    def __init__(self, node: Node):
        settings: EstimatorSettings = node.settings
        self.node = node
        self.core = TractionEstimator(settings, clock=node.clock)
        self._fixes: queue.Queue[GnssFix] = queue.Queue(maxsize=64)
        # Dropped, never waited for, when a slow link to a remote watcher backs up: a late state is
        # worthless and the estimator must not stall; first in line on a congested link.
        self._state = node.publisher(K.STATE, State, drop_when_congested=True, priority=zenoh.Priority.DATA_HIGH)
        node.subscribe(K.CMD_VEL, CmdVel, self._on_cmd)
        node.subscribe(K.IMU, Imu, self._on_imu)
        node.subscribe(K.GNSS, GnssFix, self._on_gnss)
        node.thread(self._solve_loop, name="nmhe")
        node.every(1.0 / settings.publish_hz, self._publish, name="publish")
        node.rate_target(f"pub/{K.STATE}", settings.publish_hz)
        # A window solved slower than its nodes come (one per fix at the nominal rate) falls behind the fixes.
        node.latency_target("nmhe/solve", 1e3 / settings.nmhe.rate_hz)

    def _on_cmd(self, msg: CmdVel) -> None:
        reason = self.core.add_command(msg.stamp, *commanded(msg), msg.header.seq)
        if reason:
            self.node.reject(K.CMD_VEL, reason)

    def _on_imu(self, msg: Imu) -> None:
        reason = self.core.add_imu(msg.stamp, msg.angular_velocity, msg.roll, msg.pitch, msg.compass_yaw,
                                   msg.header.seq)
        if reason:
            self.node.reject(K.IMU, reason)

    def _on_gnss(self, msg: GnssFix) -> None:
        try:
            self._fixes.put_nowait(msg)
        except queue.Full:
            self.node.reject(K.GNSS, "estimator busy: fix queue full")

    def _solve_loop(self) -> None:
        while not self.node.stopping.is_set():
            try:
                pending = [self._fixes.get(timeout=0.2)]
            except queue.Empty:
                continue
            while True:  # behind (a slow solve, a starved process): add every fix, solve only for the newest
                try:
                    pending.append(self._fixes.get_nowait())
                except queue.Empty:
                    break
            for i, msg in enumerate(pending):
                self._add_fix(msg, solve=i == len(pending) - 1)

    def _add_fix(self, msg: GnssFix, solve: bool) -> None:
        stats = self.node.stats
        reason, update = self.core.add_gnss(msg.stamp, msg.position, msg.covariance, msg.fix_quality,
                                            msg.header.seq, solve=solve)
        if reason:
            self.node.reject(K.GNSS, reason)
            return
        stats.count(f"nmhe/{update.kind}")
        if update.compass_outliers:
            stats.count("nmhe/compass_outliers", update.compass_outliers)
        if update.solution is not None:
            stats.event("nmhe/solve", latency_ms=update.solution.solve_ms)
        if update.kind == "failed":
            self.node.log.warning("NMHE solve failed (%s); keeping the last estimate", update.reason)

    def _publish(self) -> None:
        now = self.node.clock.now()
        snap = self.core.snapshot(now)
        if snap is None:
            self.node.stats.count("errors/state_not_finite")
            self.node.set_status("degraded", estimator={"state": "not finite, not published"})
            return
        self.node.set_status(_DIAGNOSTIC_STATUS[snap.status], estimator={"state": snap.status, **snap.detail})
        self._state.put(state_message(snap), stamp=now)


def build(node: Node) -> EstimatorApp:
    return EstimatorApp(node)
