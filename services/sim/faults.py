"""Sensor faults the sim injects into what it publishes, as a robot's drivers, receivers and clocks fail
in the field (`sim/fault`; `wayfast bench faults` drives them).

Each fault starts at sim time t0 and lasts `duration` sim seconds, `clock_back` excepted (a step, kept):
- gnss_loss: no fixes (canopy, a receiver reboot).
- gnss_jump: multipath; each fix, with probability 1/2, lands `magnitude` metres (5-20 m drawn per fix
  when no magnitude is given) off in a random direction, reported with the receiver's usual covariance.
- imu_nan: every IMU sample is NaN (a driver's failed read).
- imu_saturation: the gyro pinned at +-full scale (2000 deg/s) and the accelerometer at +-16 g, with
  random signs per sample (a shock, a loose mount).
- camera_frozen: the camera repeats the frame it had when the fault began, freshly stamped (a driver whose
  capture thread died while its publisher still runs).
- depth_zero: depth is 0 (no return) everywhere, colour unchanged (a lens covered in mud, a dead
  projector).
- clock_back: every stamp and the clock itself step back `magnitude` seconds (2 s by default) and stay
  there until the next episode (an NTP step on the robot's computer). The physics does not jump; only
  the time it reports.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, get_args

import numpy as np

from common.messages import GnssFix, Imu, RgbdFrame, SimFaultKind

FAULT_KINDS: tuple[str, ...] = get_args(SimFaultKind)

GYRO_FULL_SCALE = math.radians(2000.0)  # rad/s
ACCEL_FULL_SCALE = 16.0 * 9.81  # m/s^2
GNSS_JUMP_RANGE_M = (5.0, 20.0)
DEFAULT_CLOCK_STEP_S = 2.0


@dataclass
class _Active:
    kind: str
    start: float
    end: float
    magnitude: Optional[float]


class FaultInjector:
    """The faults under way, applied to each outgoing message; a seeded generator draws their noise."""

    def __init__(self, seed: int = 0):
        self._rng = np.random.default_rng(seed)
        self._active: list[_Active] = []
        self._frozen: Optional[RgbdFrame] = None
        self.clock_offset = 0.0  # seconds added to every published stamp

    def start(self, kind: str, now: float, duration: float, magnitude: Optional[float] = None) -> None:
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; one of {', '.join(FAULT_KINDS)}")
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ValueError(f"duration must be finite and >= 0, got {duration}")
        if magnitude is not None and not (math.isfinite(magnitude) and magnitude > 0.0):
            raise ValueError(f"magnitude must be finite and > 0, got {magnitude}")
        if kind == "clock_back":
            step = magnitude or DEFAULT_CLOCK_STEP_S
            if now + self.clock_offset - step < 0.0:
                raise ValueError(f"the clock is at {now + self.clock_offset:.1f} s: it cannot step back {step:g} s")
            self.clock_offset -= step
            return
        self._active.append(_Active(kind, now, now + duration, magnitude))

    def clear(self) -> None:
        """No fault any more (a new episode, whose time starts afresh)."""
        self._active.clear()
        self._frozen = None
        self.clock_offset = 0.0

    def active(self, now: float) -> list[str]:
        self._active = [a for a in self._active if now < a.end]
        if not any(a.kind == "camera_frozen" for a in self._active):
            self._frozen = None
        return [a.kind for a in self._active]

    def _get(self, kind: str, now: float) -> Optional[_Active]:
        return next((a for a in self._active if a.kind == kind and a.start <= now < a.end), None)

    def gnss(self, fix: GnssFix, now: float) -> Optional[GnssFix]:
        """The fix as the receiver reports it (None: no fix)."""
        if self._get("gnss_loss", now):
            return None
        jump = self._get("gnss_jump", now)
        if jump and self._rng.random() < 0.5:
            distance = jump.magnitude or self._rng.uniform(*GNSS_JUMP_RANGE_M)
            heading = self._rng.uniform(-math.pi, math.pi)
            position = fix.position + np.array([distance * math.cos(heading), distance * math.sin(heading), 0.0])
            return fix.model_copy(update={"position": position})
        return fix

    def imu(self, msg: Imu, now: float) -> Imu:
        if self._get("imu_nan", now):
            nan3 = np.full(3, np.nan)
            return msg.model_copy(update={"angular_velocity": nan3, "linear_acceleration": nan3.copy(),
                                          "roll": math.nan, "pitch": math.nan, "compass_yaw": math.nan})
        if self._get("imu_saturation", now):
            signs = self._rng.choice([-1.0, 1.0], size=6)
            return msg.model_copy(update={"angular_velocity": GYRO_FULL_SCALE * signs[:3],
                                          "linear_acceleration": ACCEL_FULL_SCALE * signs[3:]})
        return msg

    def rgbd(self, frame: RgbdFrame, now: float) -> RgbdFrame:
        if self._get("camera_frozen", now):
            if self._frozen is None:
                self._frozen = frame
            return self._frozen.model_copy(update={"header": frame.header})
        if self._get("depth_zero", now):
            return frame.model_copy(update={"depth": np.zeros_like(frame.depth)})
        return frame
