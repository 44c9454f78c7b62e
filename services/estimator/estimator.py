"""The estimator without the network: input checks, the NMHE window, the EKF, and the published state.

Thread-safe: IMU and commands may arrive on one thread while a GNSS update solves on another.
Every input method returns None when the input was used, or the reason it was rejected (the
node counts and logs it); nothing rejected reaches the algorithm.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Optional

import numpy as np

from common.robot_model import wrap_angle
from services.estimator.ekf import OFFSET_ERROR, Ekf
from services.estimator.horizon import MovingHorizon, Update
from services.estimator.nmhe import SIDE_SLIP
from services.estimator.settings import EstimatorSettings


class StreamOrder:
    """Rejects a stream's samples that are duplicated or out of order (by stamp and sequence).

    A sensor sample is identified by its stamp. A command is not: the controller may send a newer
    command within one clock tick, so for commands only a repeated sequence number is a duplicate."""

    def __init__(self, stamp_identifies: bool = True):
        self.stamp = -math.inf
        self.seq: Optional[int] = None
        self.stamp_identifies = stamp_identifies

    def check(self, stamp: float, seq: int) -> Optional[str]:
        same_stamp = stamp == self.stamp and (self.stamp_identifies or not seq)
        if same_stamp or (seq and seq == self.seq):
            return f"duplicate (stamp {stamp:.3f}, seq {seq})"
        if stamp < self.stamp:
            return f"out of order (stamp {stamp:.3f} after {self.stamp:.3f})"
        self.stamp, self.seq = stamp, seq
        return None


@dataclass
class StateSnapshot:
    x: float
    y: float
    z: float
    roll: float
    pitch: float
    yaw: float
    v: float
    omega: float
    mu: float
    nu: float
    compass_offset: float
    covariance: np.ndarray
    status: str
    detail: dict


class TractionEstimator:
    def __init__(self, settings: EstimatorSettings, clock=None):
        """clock: the node clock (an object with now()); inputs given without `now` are checked against it."""
        self.settings = settings
        self.clock = clock
        self._clock_lock = threading.Lock()
        self.horizon = MovingHorizon(settings.nmhe, settings.gate, settings.cmd_timeout_s)
        self._horizon_lock = threading.Lock()
        self._ekf_lock = threading.Lock()
        self._latest_now = -math.inf
        self.time_resets = 0
        self.counts = {"solved": 0, "failed": 0, "outlier": 0, "waiting": 0, "deferred": 0, "rejected": 0,
                       "compass_outliers": 0}
        self._start()

    def _start(self) -> None:
        self.ekf = Ekf(np.asarray(self.settings.ekf.q), self.settings.ekf.history_s)
        self._order = {"cmd": StreamOrder(stamp_identifies=False), "imu": StreamOrder(), "gnss": StreamOrder()}
        self._cmd = (-math.inf, 0.0, 0.0)
        self._z = 0.0
        self._last_gnss = -math.inf
        self._last_imu = -math.inf
        self._last_solve_failed = False
        self._last_reason = ""
        self.last_update: Optional[Update] = None
        self._offset_assumed = True  # the EKF holds the horizon's assumed compass offset
        self._restarts_seen = self.horizon.restarts

    # ------------------------------------------------------------------ inputs
    def _follow_clock(self, now: Optional[float]) -> Optional[float]:
        """A clock that jumps back (a sim episode reset) starts the estimate over instead of rejecting
        every input until the new time passes the old. The clock is read under a lock, so two input
        threads cannot see a monotonic clock go back."""
        with self._clock_lock:
            if now is None:
                if self.clock is None:
                    return None
                now = self.clock.now()
            if now < self._latest_now - self.settings.clock_reset_s:
                with self._horizon_lock, self._ekf_lock:
                    self.horizon.restart()
                    self._start()
                self.time_resets += 1
            self._latest_now = now
            return now

    def _admit(self, stream: str, stamp: float, seq: int, now: Optional[float]) -> Optional[str]:
        now = self._follow_clock(now)
        if not math.isfinite(stamp):
            return "stamp is not finite"
        if now is not None and stamp > now + self.settings.max_future_s:
            return f"stamp {stamp:.3f} is ahead of the clock ({now:.3f})"
        return self._order[stream].check(stamp, seq)

    def add_command(self, t: float, v: float, omega: float, seq: int = 0, now: Optional[float] = None) -> Optional[str]:
        reason = self._admit("cmd", t, seq, now)
        if reason:
            return reason
        with self._horizon_lock:
            self.horizon.add_command(t, v, omega)
        self._cmd = (t, v, omega)
        return None

    def commanded_v(self, t: float) -> float:
        t_cmd, v, _ = self._cmd
        return v if t - t_cmd <= self.settings.cmd_timeout_s else 0.0

    def add_imu(self, t: float, gyro: np.ndarray, roll: float, pitch: float, compass_yaw: float,
                seq: int = 0, now: Optional[float] = None) -> Optional[str]:
        reason = self._admit("imu", t, seq, now)
        if reason:
            return reason
        if abs(roll) > math.pi or abs(pitch) > 0.5 * math.pi:
            return f"roll {roll:.3f} / pitch {pitch:.3f} out of range"
        with self._horizon_lock:
            self.horizon.add_imu(t, float(wrap_angle(compass_yaw)), roll)
        with self._ekf_lock:
            self.ekf.predict(t, np.asarray(gyro, float), roll, pitch, self.commanded_v(t))
        self._last_imu = t
        return None

    def add_gnss(self, t: float, position: np.ndarray, covariance: np.ndarray, fix_quality: int = 1,
                 seq: int = 0, now: Optional[float] = None, solve: bool = True) -> tuple[Optional[str], Optional[Update]]:
        """Returns (rejection reason, None) or (None, the window's update); solve=False only adds the fix."""
        if fix_quality <= 0:
            return "no fix", None
        var = np.diag(np.asarray(covariance, float))[:2]
        if not (var > 0).all():
            return "covariance is not positive", None
        reason = self._admit("gnss", t, seq, now)
        if reason:
            return reason, None
        with self._horizon_lock:
            update = self.horizon.add_gnss(t, np.asarray(position, float)[:2], var, solve)
        self._z = float(position[2])
        self._last_gnss = t
        self.last_update = update
        self.counts[update.kind] += 1
        self.counts["compass_outliers"] += update.compass_outliers
        self._last_reason = update.reason
        if update.kind == "failed":
            self._last_solve_failed = True
        elif update.kind == "solved":
            self._last_solve_failed = False
            self._fuse(update)
        return None, update

    def _fuse(self, update: Update) -> None:
        est = update.estimate
        z = np.r_[est.state, est.m[:SIDE_SLIP]]
        R = est.covariance + np.diag(np.asarray(self.settings.ekf.nmhe_sigma_floor) ** 2)
        if not (np.isfinite(z).all() and np.isfinite(R).all()):
            self._last_solve_failed = True
            return
        released = self._offset_assumed and self.horizon.heading.shown
        self._offset_assumed = not self.horizon.heading.shown
        # a window started over because the fixes left the prediction: the EKF's prediction was as wrong
        restarted = self._restarts_seen != self.horizon.restarts
        self._restarts_seen = self.horizon.restarts
        with self._ekf_lock:
            self.ekf.side_slip = float(est.m[SIDE_SLIP])
            if self.ekf.initialized and not restarted:
                if released:  # the offset the EKF followed was assumed: its uncertainty comes back
                    self.ekf.widen(OFFSET_ERROR, self.settings.ekf.initial_sigma[5] ** 2)
                self.ekf.correct(est.t, z, R)
            else:
                self.ekf.reset(est.t, z, R)

    # ------------------------------------------------------------------ output
    def status(self, now: float) -> tuple[str, dict]:
        if not self.ekf.initialized:
            waiting = "no GNSS fix yet" if self._last_gnss == -math.inf else self._last_reason
            return "initializing", {"reason": waiting}
        problems = {}
        if self._last_solve_failed:
            problems["nmhe"] = "last solve failed; holding the previous estimate"
        if now - self._last_gnss > self.settings.gnss_timeout_s:
            problems["gnss"] = f"no fix for {now - self._last_gnss:.1f} s"
        if now - self._last_imu > self.settings.imu_timeout_s:
            problems["imu"] = f"no IMU for {now - self._last_imu:.1f} s"
        status = "degraded" if problems else "ok"
        # yaw = compass - dtheta is only as good as dtheta, which needs motion to be observed
        problems["compass_offset_observed"] = bool(self.horizon.dtheta_sigma < self.settings.heading_known_sigma)
        problems["traction_changing"] = self.horizon.traction_changing
        if self.horizon.estimate is not None:  # the crab angle per unit sin(roll) the ground gives (nmhe.py)
            problems["side_slip"] = round(float(self.horizon.estimate.m[SIDE_SLIP]), 3)
        return status, problems

    def snapshot(self, now: float) -> Optional[StateSnapshot]:
        """The state to publish; None if it is not finite (never publish NaN)."""
        status, detail = self.status(now)
        with self._ekf_lock:
            ekf = self.ekf
            if ekf.initialized:
                s, P = ekf.s.copy(), ekf.P.copy()
            else:
                s = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 0.0])
                P = np.diag(np.asarray(self.settings.ekf.initial_sigma) ** 2)
            roll, pitch, yaw_rate, v = ekf.roll, ekf.pitch, ekf.yaw_rate, ekf.v
        values = np.r_[s, P.ravel(), roll, pitch, yaw_rate, v, self._z]
        if not np.isfinite(values).all():
            return None
        return StateSnapshot(x=s[0], y=s[1], z=self._z, roll=roll, pitch=pitch, yaw=s[2], v=v, omega=yaw_rate,
                             mu=float(np.clip(s[3], 0, 1)), nu=float(np.clip(s[4], 0, 1)),
                             compass_offset=float(wrap_angle(s[5])), covariance=P, status=status, detail=detail)
