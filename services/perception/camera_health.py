"""A frozen camera: a driver whose capture died while its publisher runs repeats one buffer, freshly
stamped.

A live sensor's noise never gives two identical frames, but a rendered camera can while the robot
stands still, and the estimated pose wanders by centimetres meanwhile. So identical content (colour
and depth) while the estimator says the robot moves (|v| > `moving_speed` or |omega| > `moving_turn_rate`)
is news of nothing: such a frame is dropped at once (its fresh stamp would pass an old picture for a
fresh map, and the controller's map staleness would count from it), and the camera is called frozen
once that has lasted `frozen_after_s`: a camera that shows the same picture while the robot drives or
turns is not looking. With no map coming, the controller stops on its stale map.

Depth without returns is not judged here: inside tall grass every blade is nearer than the camera's
minimum range, so a working camera returns nothing there, and TravNet still reads the colour.
"""
from __future__ import annotations

import hashlib
from typing import Literal, Optional

import numpy as np

Verdict = Literal["fresh", "repeated", "frozen"]


class CameraHealth:
    def __init__(self, frozen_after_s: float, moving_speed: float, moving_turn_rate: float):
        self.frozen_after_s = frozen_after_s
        self.moving_speed, self.moving_turn_rate = moving_speed, moving_turn_rate
        self._digest: Optional[bytes] = None
        self._moving_since: Optional[float] = None  # stamp of the first frame of this content seen while moving
        self.reason = ""

    def check(self, rgb: np.ndarray, depth: np.ndarray, stamp: float, v: float, omega: float) -> Verdict:
        """The frame's verdict (at `stamp`, the estimator's speeds then); `reason` says why when not fresh."""
        digest = hashlib.blake2b(np.ascontiguousarray(rgb).data, digest_size=16)
        digest.update(np.ascontiguousarray(depth).data)
        digest = digest.digest()
        moving = abs(v) > self.moving_speed or abs(omega) > self.moving_turn_rate
        if digest != self._digest:
            self._digest, self._moving_since = digest, stamp if moving else None
            return "fresh"
        if not moving:
            self._moving_since = None
            return "fresh"
        if self._moving_since is None:
            self._moving_since = stamp
        held = stamp - self._moving_since
        if held >= self.frozen_after_s:
            self.reason = f"frozen: the same frame for {held:.1f} s while the robot moved"
            return "frozen"
        self.reason = "the last frame again while the robot moves"
        return "repeated"
