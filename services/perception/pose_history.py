"""A short history of estimator poses, interpolated at a camera frame's stamp."""
from __future__ import annotations

import bisect
import threading
from typing import Optional

from common.messages import Pose3
from common.robot_model import wrap_angle

_LINEAR = ("x", "y", "z")
_ANGLES = ("roll", "pitch", "yaw")


class PoseHistory:
    def __init__(self, keep_s: float, max_gap_s: float):
        self.keep_s, self.max_gap_s = keep_s, max_gap_s
        self._stamps: list[float] = []
        self._poses: list[Pose3] = []
        self._lock = threading.Lock()

    def add(self, stamp: float, pose: Pose3) -> None:
        with self._lock:
            if self._stamps and stamp < self._stamps[-1] - self.keep_s:  # the clock went back (sim reset)
                self._stamps, self._poses = [], []
            i = bisect.bisect_right(self._stamps, stamp)
            self._stamps.insert(i, stamp)
            self._poses.insert(i, pose)
            cut = bisect.bisect_left(self._stamps, self._stamps[-1] - self.keep_s)
            del self._stamps[:cut], self._poses[:cut]

    def at(self, stamp: float) -> Optional[Pose3]:
        """Pose at `stamp`: interpolated between neighbours, held from the nearest end within max_gap_s."""
        with self._lock:
            if not self._stamps:
                return None
            i = bisect.bisect_left(self._stamps, stamp)
            if i == 0 or i == len(self._stamps):
                j = 0 if i == 0 else len(self._stamps) - 1
                return self._poses[j] if abs(self._stamps[j] - stamp) <= self.max_gap_s else None
            t0, t1 = self._stamps[i - 1], self._stamps[i]
            p0, p1 = self._poses[i - 1], self._poses[i]
        if t1 - t0 > 2 * self.max_gap_s:
            return None
        a = 0.0 if t1 <= t0 else (stamp - t0) / (t1 - t0)
        values = {k: (1 - a) * getattr(p0, k) + a * getattr(p1, k) for k in _LINEAR}
        for k in _ANGLES:
            a0 = getattr(p0, k)
            values[k] = wrap_angle(a0 + a * wrap_angle(getattr(p1, k) - a0))
        return Pose3(**{k: float(v) for k, v in values.items()})

    def __len__(self) -> int:
        return len(self._stamps)
