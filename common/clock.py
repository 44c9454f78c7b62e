"""One time source per process: wall time on hardware, the sim's `clock` key in the sim profile."""
from __future__ import annotations

import threading
import time


class WallClock:
    kind = "wall"

    def now(self) -> float:
        return time.time()

    def sleep_until(self, t: float, stop: threading.Event) -> bool:
        """Sleep until time t; False if `stop` was set first."""
        return not stop.wait(max(0.0, t - time.time()))

    def started(self) -> bool:
        return True


class SimClock:
    """Time from the latest `clock` message; timers wait on it, so they run at the sim's pace."""

    kind = "sim"

    def __init__(self):
        self._t = 0.0
        self._seen = False
        self._epoch = 0  # bumped when the sim is reset to an earlier time
        self._cond = threading.Condition()

    def update(self, t: float) -> None:
        with self._cond:
            if t < self._t:
                self._epoch += 1
            self._t = t
            self._seen = True
            self._cond.notify_all()

    def now(self) -> float:
        return self._t

    def started(self) -> bool:
        return self._seen

    def sleep_until(self, t: float, stop: threading.Event) -> bool:
        with self._cond:
            epoch = self._epoch
            while (self._t < t or not self._seen) and self._epoch == epoch:
                if stop.is_set():
                    return False
                self._cond.wait(0.05)
        return not stop.is_set()


def make_clock(kind: str):
    return SimClock() if kind == "sim" else WallClock()
