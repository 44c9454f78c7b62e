"""Sensor streams from common.robot_model with known traction steps: the estimator's test and bench data.

The truth is integrated at the IMU rate with the shared model (the NMHE integrates at the GNSS
rate, so there is a discretisation mismatch as on a robot). GNSS gets Gaussian noise, the compass
gets noise plus a constant offset, the gyro gets noise; roll and pitch are sinusoids (small by
default). A patch with a side slip crabs as the NMHE's model says: beta = -side_slip sin(roll).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.robot_model import step_numpy, wrap_angle


@dataclass(frozen=True)
class Patch:
    start_s: float
    mu: float
    nu: float
    name: str = ""
    side_slip: float = 0.0


@dataclass
class Streams:
    truth_t: np.ndarray  # [T]
    truth: np.ndarray  # [T, 3] x, y, yaw
    truth_mu: np.ndarray  # [T]
    truth_nu: np.ndarray  # [T]
    dtheta: float
    gnss_sigma: float
    cmd: list = field(default_factory=list)  # (t, v, omega)
    imu: list = field(default_factory=list)  # (t, gyro [3], roll, pitch, compass)
    gnss: list = field(default_factory=list)  # (t, xy [2], var)

    def events(self):
        """All sensor samples in stamp order: (t, kind, payload)."""
        out = [(c[0], "cmd", c) for c in self.cmd] + [(m[0], "imu", m) for m in self.imu] + \
              [(g[0], "gnss", g) for g in self.gnss]
        out.sort(key=lambda e: (e[0], {"cmd": 0, "imu": 1, "gnss": 2}[e[1]]))
        return out

    def truth_at(self, t: float):
        i = min(int(np.searchsorted(self.truth_t, t)), len(self.truth_t) - 1)
        return self.truth[i], self.truth_mu[i], self.truth_nu[i]


def default_command(t: float) -> tuple[float, float]:
    """A drive with speed changes and turns both ways, so mu and nu are both excited."""
    v = 1.0 + 0.3 * np.sin(0.4 * t)
    omega = 0.5 * np.sin(0.7 * t)
    return float(v), float(omega)


def default_attitude(t: float) -> tuple[float, float]:
    """(roll, pitch): nearly level ground."""
    return 0.03 * np.sin(0.9 * t), 0.02 * np.sin(1.3 * t)


def drive(duration_s: float, patches: list[Patch], *, dtheta: float = 0.4, seed: int = 0,
          gnss_sigma: float = 0.05, compass_sigma: float = 0.02, gyro_sigma: float = 0.01,
          imu_hz: float = 100.0, gnss_hz: float = 10.0, cmd_hz: float = 20.0, command=default_command,
          attitude=default_attitude, start=(0.0, 0.0, 0.0)) -> Streams:
    rng = np.random.default_rng(seed)
    dt = 1.0 / imu_hz
    steps = int(round(duration_s * imu_hz))
    starts = np.array([p.start_s for p in patches])
    state = np.asarray(start, float)
    out = Streams(truth_t=np.arange(steps + 1) * dt, truth=np.empty((steps + 1, 3)),
                  truth_mu=np.empty(steps + 1), truth_nu=np.empty(steps + 1), dtheta=dtheta, gnss_sigma=gnss_sigma)
    cmd_every = max(1, int(round(imu_hz / cmd_hz)))
    gnss_every = max(1, int(round(imu_hz / gnss_hz)))
    u = np.zeros(2)
    for k in range(steps + 1):
        t = k * dt
        patch = patches[max(0, int(np.searchsorted(starts, t, side="right")) - 1)]
        out.truth[k], out.truth_mu[k], out.truth_nu[k] = state, patch.mu, patch.nu
        if k % cmd_every == 0:
            u = np.array(command(t))
            out.cmd.append((t, u[0], u[1]))
        roll, pitch = attitude(t)
        gyro = np.array([0.0, 0.0, patch.nu * u[1]]) + gyro_sigma * rng.standard_normal(3)
        compass = float(wrap_angle(state[2] + dtheta + compass_sigma * rng.standard_normal()))
        out.imu.append((t, gyro, roll, pitch, compass))
        if k % gnss_every == 0:
            out.gnss.append((t, state[:2] + gnss_sigma * rng.standard_normal(2), gnss_sigma**2))
        state = step_numpy(state, u, patch.mu, patch.nu, dt, -patch.side_slip * np.sin(roll))
    return out
