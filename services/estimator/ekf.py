"""The paper's EKF: IMU-rate prediction of the planar pose, corrected by the NMHE's output.

State s = (x, y, yaw, mu, nu, dtheta), the layout of common.messages.State's covariance. Roll and
pitch come straight from the IMU (the 2.5-D of the paper): they tilt the gyro into a world yaw
rate and shorten the horizontal travel. Translation is mu times the commanded speed along the
course, the heading turned by the NMHE's crab angle -kappa sin(roll) (kappa, its side slip, is a
parameter here, not a state); yaw follows the gyro; mu, nu and dtheta are random walks that only
the NMHE moves. The NMHE output refers to its last GNSS node, a little in the past: its innovation
is taken against the filter's state at that time (kept in a short history) and the correction is
applied to the present state.
"""
from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np

from common.robot_model import wrap_angle

X, Y, YAW, MU, NU, DTHETA = range(6)
ANGLES = (YAW, DTHETA)
# An error e in an assumed compass offset puts yaw = compass - dtheta off by -e.
OFFSET_ERROR = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 1.0])


class Ekf:
    def __init__(self, q: np.ndarray, history_s: float = 2.0):
        self.q = np.asarray(q, float)
        self.history_s = history_s
        self.s: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t = -math.inf
        self.roll = self.pitch = 0.0
        self.yaw_rate = 0.0
        self.v = 0.0
        self.side_slip = 0.0  # the NMHE's kappa
        self._history: deque[tuple[float, np.ndarray]] = deque()

    @property
    def initialized(self) -> bool:
        return self.s is not None

    def reset(self, t: float, s: np.ndarray, P: np.ndarray) -> None:
        self.s = np.asarray(s, float).copy()
        self.s[MU], self.s[NU] = np.clip(self.s[[MU, NU]], 0.0, 1.0)
        self.P = 0.5 * (P + P.T)
        self.t = max(self.t, t)
        self._history.clear()
        self._history.append((self.t, self.s.copy()))

    def predict(self, t: float, gyro: np.ndarray, roll: float, pitch: float, v_cmd: float) -> None:
        """Advance to t with the IMU sample (gyro in the base frame) and the commanded speed."""
        self.roll, self.pitch = roll, pitch
        cp = max(math.cos(pitch), 1e-3)
        self.yaw_rate = (math.sin(roll) * gyro[1] + math.cos(roll) * gyro[2]) / cp
        if self.s is None:
            self.t = max(self.t, t)
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        s, P = self.s, self.P
        mu, yaw = s[MU], s[YAW]
        speed = v_cmd * math.cos(pitch)
        crab = -self.side_slip * math.sin(roll)
        ahead, aside = speed * math.cos(crab), abs(speed) * math.sin(crab)
        c, sn = math.cos(yaw), math.sin(yaw)
        dx, dy = ahead * c - aside * sn, ahead * sn + aside * c  # per unit mu
        F = np.eye(6)
        F[X, YAW], F[X, MU] = -dt * mu * dy, dt * dx
        F[Y, YAW], F[Y, MU] = dt * mu * dx, dt * dy
        s[X] += dt * mu * dx
        s[Y] += dt * mu * dy
        s[YAW] = float(wrap_angle(yaw + dt * self.yaw_rate))
        self.P = F @ P @ F.T + np.diag(self.q * dt)
        self.v = mu * v_cmd
        self.t = t
        self._history.append((t, s.copy()))
        while self._history and self._history[0][0] < t - self.history_s:
            self._history.popleft()

    def widen(self, direction: np.ndarray, var: float) -> None:
        """P += var d d': the uncertainty along d that an assumption had taken away, given back."""
        if self.P is not None:
            d = np.asarray(direction, float)
            self.P = self.P + var * np.outer(d, d)

    def _state_at(self, t: float) -> np.ndarray:
        stamps = [h[0] for h in self._history]
        i = bisect.bisect_right(stamps, t) - 1
        return self._history[max(i, 0)][1]

    def correct(self, t: float, z: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Fuse a full-state measurement taken at time t (H = I); returns the applied innovation."""
        z = np.asarray(z, float)
        if self.s is None:
            self.reset(t, z, R)
            return np.zeros(6)
        past = self._state_at(t) if t < self.t else self.s
        innovation = z - past
        for i in ANGLES:
            innovation[i] = float(wrap_angle(innovation[i]))
        S = self.P + R
        K = np.linalg.solve(S.T, self.P.T).T
        delta = K @ innovation
        self.s = self.s + delta
        for i in ANGLES:
            self.s[i] = float(wrap_angle(self.s[i]))
        self.s[MU], self.s[NU] = np.clip(self.s[[MU, NU]], 0.0, 1.0)
        I_K = np.eye(6) - K
        self.P = I_K @ self.P @ I_K.T + K @ R @ K.T  # Joseph form: stays symmetric positive definite
        self.P = 0.5 * (self.P + self.P.T)
        for k, (th, sh) in enumerate(self._history):  # later corrections see the corrected past
            if th >= t:
                self._history[k] = (th, sh + delta)
        return innovation
