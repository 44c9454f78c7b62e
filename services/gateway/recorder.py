"""Record Zenoh traffic under wayfast/<robot>/ to MCAP, and replay a recording with its timing.

The Zenoh callback only copies the sample into a bounded queue; a writer thread does the disk
work, so a slow disk drops (and counts) samples instead of stalling the network.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable, Optional

import zenoh

from common import keys as K
from services.gateway.mcap_log import McapLog, Recorded, read_messages

log = logging.getLogger("wayfast.gateway.recorder")

TRUTH = "truth/**"
# Live-only keys a replay leaves out unless asked: stale diagnostics would pass for running services.
REPLAY_SKIPPED = ("diagnostics/**",)


def _matches(key: str, patterns: list[zenoh.KeyExpr]) -> bool:
    ke = zenoh.KeyExpr(key)
    return any(p.intersects(ke) for p in patterns)


class Recorder:
    """Subscribes to `keys` (relative to wayfast/<robot>/) and writes every sample to `path`."""

    def __init__(self, session: zenoh.Session, robot: str, path: str, keys: Optional[list[str]] = None,
                 truth: bool = False, chunk_size: int = 256 * 1024, queue_size: int = 2000):
        self.keys = K.Keys(robot)
        self.relative_keys = list(keys or ["**"])
        self.path = str(path)
        self._excluded = [] if truth else [zenoh.KeyExpr(self.keys(TRUTH))]
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._log = McapLog(path, chunk_size=chunk_size,
                            metadata={"robot": robot, "keys": " ".join(self.relative_keys), "truth": truth})
        self.dropped = 0
        self.started_at = time.time()
        self._stopped = threading.Event()
        self._subscribers = [session.declare_subscriber(self.keys(k), self._on_sample) for k in self.relative_keys]
        self._writer = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self._writer.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._stopped.is_set() or sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        if self._excluded and _matches(key, self._excluded):
            return
        try:
            self._queue.put_nowait((key, str(sample.encoding), sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            self.dropped += 1

    def _write_loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            self._log.add(*item)

    @property
    def counts(self) -> dict[str, int]:
        return dict(self._log.counts)

    @property
    def messages(self) -> int:
        return sum(self._log.counts.values())

    def close(self) -> None:
        """Stop listening, write what is queued, finish the file."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:  # the session closed first
                pass
        self._queue.put(None)
        self._writer.join()
        self._log.close()
        if self.dropped:
            log.warning("recorder dropped %d samples (disk too slow)", self.dropped)


def replay(session: zenoh.Session, path: str, rate: float = 1.0, keys: Optional[list[str]] = None,
           robot: Optional[str] = None, stop: Optional[threading.Event] = None,
           on_message: Optional[Callable[[Recorded], None]] = None, wait_for_subscribers_s: float = 0.0) -> int:
    """Republish a recording with its original encodings, paced by log_time / rate. Returns the count sent.

    keys: relative key expressions to replay (default everything but diagnostics); robot: republish
    under wayfast/<robot>/ instead of the recorded robot's prefix. wait_for_subscribers_s: a fresh
    session learns its routes in its first moments, so wait up to this long for any subscriber.
    """
    if rate <= 0:
        raise ValueError("rate must be positive")
    stop = stop or threading.Event()
    publishers: dict[tuple[str, str], zenoh.Publisher] = {}
    sent = 0
    start_wall: Optional[float] = None
    first_log = 0
    selected = selection(keys)
    if wait_for_subscribers_s > 0:
        probe = session.declare_publisher(f"{K.ROOT}/{robot or '*'}/**")
        deadline = time.monotonic() + wait_for_subscribers_s
        while not probe.matching_status.matching and time.monotonic() < deadline and not stop.is_set():
            time.sleep(0.02)
        probe.undeclare()
    try:
        for rec in read_messages(path):
            relative = _relative(rec.key)
            if not selected(relative):
                continue
            key = f"{K.ROOT}/{robot}/{relative}" if robot and relative else rec.key
            if start_wall is None:
                start_wall, first_log = time.monotonic(), rec.log_time_ns
            due = start_wall + (rec.log_time_ns - first_log) / 1e9 / rate
            if stop.wait(max(0.0, due - time.monotonic())):
                break
            pub = publishers.get((key, rec.encoding))
            if pub is None:
                pub = session.declare_publisher(key, encoding=zenoh.Encoding(rec.encoding))
                publishers[(key, rec.encoding)] = pub
            pub.put(rec.payload)
            sent += 1
            if on_message is not None:
                on_message(rec)
    finally:
        for pub in publishers.values():
            pub.undeclare()
    return sent


def _relative(key: str) -> str:
    """'wayfast/wf1/sensors/imu' -> 'sensors/imu'; '' for a key outside wayfast/<robot>/."""
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 and parts[0] == K.ROOT else ""


def selection(keys: Optional[list[str]]) -> Callable[[str], bool]:
    """Which relative keys a replay sends: `keys` (expressions), else all but REPLAY_SKIPPED."""
    wanted = [zenoh.KeyExpr(k) for k in keys] if keys is not None else None
    skipped = [zenoh.KeyExpr(k) for k in REPLAY_SKIPPED]

    def selected(relative: str) -> bool:
        if not relative:
            return wanted is None
        if wanted is None:
            return not _matches(relative, skipped)
        return _matches(relative, wanted)

    return selected


def count_selected(path: str, keys: Optional[list[str]] = None) -> int:
    selected = selection(keys)
    return sum(1 for rec in read_messages(path) if selected(_relative(rec.key)))
