"""The base every service node stands on: a Zenoh session, typed keys, health and diagnostics.

A node is a session and a few declarations:

    node = Node("controller", settings)
    cmd = node.publisher(keys.CMD_VEL, CmdVel)
    state = node.latest(keys.STATE, State)
    node.every(0.05, lambda: cmd.put(CmdVel(v=0, omega=0)))
    node.spin()          # until SIGINT/SIGTERM or node.stop(); then everything is closed

Payloads that fail to decode are counted (`rejected/<key>`), logged at most once a second per
key, and never reach the callback. A callback that raises is counted (`errors/<key>`) and logged;
the node keeps running.

Each diagnostics message also carries the process's CPU use (`detail.cpu_percent`, percent of one
core) and the target of each rate the service declared with `rate_target` (`detail.rate_targets_hz`,
in wall Hz: a sim clock running at half real time halves them) and the budget of each latency it
declared with `latency_target` (`detail.latency_targets_ms`), so `wayfast status` and the operator's
page can tell a service that keeps up from one that does not; and what the network may send it
(`detail.inputs` and `detail.queryables`: key -> schema id), which `wayfast bench fuzz` sends garbage.
"""
from __future__ import annotations

import logging
import signal
import threading
import time
from collections import defaultdict
from typing import Callable, Generic, Optional, TypeVar

import psutil
import zenoh

from common import cpu
from common import keys as K
from common.clock import SimClock, make_clock
from common.codec import DecodeError, decode, encode, encoding_for
from common.config import ServiceSettings
from common.messages import Clock, Diagnostics, Message
from common.session import open_session

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)
log = logging.getLogger("wayfast.node")


class Stats:
    """Thread-safe counters, rates and latencies, summarized once per diagnostics period."""

    def __init__(self):
        self._lock = threading.Lock()
        self.counters: dict[str, int] = defaultdict(int)
        self._events: dict[str, int] = defaultdict(int)
        self._latency: dict[str, list[float]] = defaultdict(list)
        self._since = time.monotonic()

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def event(self, name: str, latency_ms: Optional[float] = None) -> None:
        with self._lock:
            self._events[name] += 1
            if latency_ms is not None:
                lat = self._latency[name]
                if len(lat) < 1000:
                    lat.append(latency_ms)

    def snapshot(self) -> tuple[dict[str, float], dict[str, float], dict[str, int]]:
        with self._lock:
            now = time.monotonic()
            dt = max(now - self._since, 1e-6)
            rates = {k: v / dt for k, v in self._events.items()}
            lat = {k: sorted(v)[len(v) // 2] for k, v in self._latency.items() if v}
            self._events.clear()
            self._latency.clear()
            self._since = now
            return rates, lat, dict(self.counters)


class TypedPublisher(Generic[M]):
    def __init__(self, node: "Node", relative: str, cls: type[M], publisher: zenoh.Publisher):
        self.node, self.relative, self.cls, self._pub = node, relative, cls, publisher
        self._seq = 0
        self._lock = threading.Lock()

    def put(self, msg: M, stamp: Optional[float] = None) -> None:
        if not isinstance(msg, self.cls):
            raise TypeError(f"{self.relative} publishes {self.cls.__name__}, not {type(msg).__name__}")
        with self._lock:
            self._seq += 1
            msg.header.seq = self._seq
            msg.header.stamp = self.node.clock.now() if stamp is None else stamp
            if not msg.header.frame_id:
                msg.header.frame_id = self.node.frame_id
            payload = encode(msg)
            self._pub.put(payload)
        self.node.stats.event(f"pub/{self.relative}")
        self.node.stats.count(f"published/{self.relative}")  # a running total, to compare with recordings

    def has_subscribers(self) -> bool:
        """Whether anyone on the network subscribes: costly products are made only when wanted."""
        return self._pub.matching_status.matching

    def undeclare(self) -> None:
        self._pub.undeclare()


# Seconds a message may be older than the newest held and still be a late one of the same timeline.
REORDER_WINDOW_S = 1.0


class Latest(Generic[M]):
    """Latest-value delivery: keeps only the newest message; readers never queue behind the network."""

    def __init__(self, clock):
        self._clock = clock
        self._msg: Optional[M] = None
        self._received_at = 0.0
        self._fresh = False
        self._cond = threading.Condition()

    def _set(self, msg: M) -> bool:
        """Hold `msg` unless it is a little older than the one held (a duplicate, or one the network
        reordered or held back); False if refused. A new timeline gets in: a message older by more than
        REORDER_WINDOW_S, or any message once the held one is stamped that much after the clock's now
        (the clock stepped back: a sim reset, an NTP step; a stamp a little ahead is a publisher whose
        clock ran ahead of ours)."""
        with self._cond:
            held = self._msg
            if held is not None and held.header.stamp <= self._clock.now() + REORDER_WINDOW_S and (
                    held.header.stamp - REORDER_WINDOW_S < msg.header.stamp < held.header.stamp
                    or (msg.header.stamp == held.header.stamp and msg.header.seq == held.header.seq)):
                return False
            self._msg, self._received_at, self._fresh = msg, self._clock.now(), True
            self._cond.notify_all()
            return True

    def get(self) -> Optional[M]:
        return self._msg

    def age(self) -> float:
        """Seconds (node clock) since the latest message's stamp; inf before the first."""
        msg = self._msg
        return float("inf") if msg is None else self._clock.now() - msg.header.stamp

    def take(self, timeout: float | None = None) -> Optional[M]:
        """Wait (wall seconds) for a message newer than the last one taken; None on timeout."""
        with self._cond:
            if not self._fresh:
                self._cond.wait(timeout)
            if not self._fresh:
                return None
            self._fresh = False
            return self._msg

    def clear(self) -> None:
        with self._cond:
            self._msg, self._fresh = None, False


class Node:
    def __init__(self, service: str, settings: ServiceSettings, session: Optional[zenoh.Session] = None,
                 announce: bool = True):
        self.service = service
        self.settings = settings
        self.keys = K.Keys(settings.robot)
        self.frame_id = service
        self.log = logging.getLogger(f"wayfast.{service}")
        self.stats = Stats()
        self.status = "ok"
        self.detail: dict = {}
        self._stop = threading.Event()
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._declared: list = []
        self._last_reject_log: dict[str, float] = {}
        self._rate_targets: dict[str, float] = {}
        self._latency_targets: dict[str, float] = {}
        # What the network may send this service: relative key -> schema id (subscriptions, queryables).
        self.inputs: dict[str, str] = {}
        self.queryables: dict[str, str] = {}
        self._process = psutil.Process()
        self._process.cpu_percent(None)  # the first reading only starts the interval
        self._owns_session = session is None
        self.session = session if session is not None else open_session(settings.zenoh)
        self.clock = make_clock(settings.clock)
        if isinstance(self.clock, SimClock):
            sim_clock = self.clock
            self.subscribe(K.CLOCK, Clock, lambda m: sim_clock.update(m.time), record=False)
        self._token = None
        if announce:
            self.announce()
        self._pace_since = (time.monotonic(), self.clock.now())
        self._diag = self.publisher(K.diagnostics(service), Diagnostics, drop_when_congested=True,
                                    priority=zenoh.Priority.DATA_LOW)  # never stalls a service on a slow link
        self.every(settings.diagnostics_period_s, self._publish_diagnostics, name="diagnostics", wall=True)

    # ------------------------------------------------------------------ declarations
    def publisher(self, relative: str, cls: type[M], *, drop_when_congested: bool = False,
                  priority: zenoh.Priority = zenoh.Priority.DATA, express: bool = False) -> TypedPublisher[M]:
        pub = self.session.declare_publisher(
            self.keys(relative),
            encoding=zenoh.Encoding(encoding_for(cls)),
            congestion_control=zenoh.CongestionControl.DROP if drop_when_congested else zenoh.CongestionControl.BLOCK,
            priority=priority,
            express=express,
        )
        typed = TypedPublisher(self, relative, cls, pub)
        self._declared.append(pub)
        return typed

    def _decoder(self, relative: str, cls: type[M], record: bool = True):
        def decode_sample(sample: zenoh.Sample) -> Optional[M]:
            try:
                msg = decode(sample.payload.to_bytes(), cls, str(sample.encoding))
            except DecodeError as exc:
                self.reject(relative, str(exc))
                return None
            if record:
                self.stats.event(f"sub/{relative}", 1e3 * (self.clock.now() - msg.header.stamp))
            return msg

        return decode_sample

    def reject(self, relative: str, reason: str) -> None:
        """Count and (rate-limited) log an input that never reaches the algorithm."""
        self.stats.count(f"rejected/{relative}")
        now = time.monotonic()
        if now - self._last_reject_log.get(relative, 0.0) > 1.0:
            self._last_reject_log[relative] = now
            self.log.warning("rejected %s: %s", relative, reason)

    def subscribe(self, relative: str, cls: type[M], callback: Callable[[M], None], *, record: bool = True):
        decode_sample = self._decoder(relative, cls, record)
        self.inputs[relative] = cls.schema_id()

        def on_sample(sample: zenoh.Sample) -> None:
            msg = decode_sample(sample)
            if msg is None or self._stop.is_set():
                return
            try:
                callback(msg)
            except Exception:
                self.stats.count(f"errors/{relative}")
                self.log.exception("callback for %s failed", relative)

        sub = self.session.declare_subscriber(self.keys(relative), on_sample)
        self._declared.append(sub)
        return sub

    def latest(self, relative: str, cls: type[M], on_update: Optional[Callable[[M], None]] = None) -> Latest[M]:
        box: Latest[M] = Latest(self.clock)

        def update(msg: M) -> None:
            if not box._set(msg):
                self.stats.count(f"out_of_order/{relative}")
                return
            if on_update is not None:
                on_update(msg)

        self.subscribe(relative, cls, update)
        return box

    def announce(self) -> None:
        """Declare the `health/<service>` liveliness token: the service is up. A service run by
        run_service announces once it is built (its models loaded, its kernels compiled), so whoever
        watches the token (a mission, `wayfast status`, the gateway, the learner) sees it up only once it serves."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.health(self.service))

    def watch_health(self, service: str, callback: Callable[[bool], None]) -> None:
        """callback(alive) whenever a `health/<service>` liveliness token appears or goes (tokens already up count)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(sample.kind == zenoh.SampleKind.PUT)
            except Exception:  # a callback's bug must not take the Zenoh thread down
                self.log.exception("health watch on %s failed", service)

        self._declared.append(self.session.liveliness().declare_subscriber(
            self.keys.health(service), on_sample, history=True))

    def queryable(self, relative: str, request_cls: type[M], handler: Callable[[M], Message]):
        """Serve `relative`: decode the request, call handler, reply with its message (or an error)."""
        self.queryables[relative] = request_cls.schema_id()
        def on_query(query: zenoh.Query) -> None:
            if query.payload is None:
                self.reject(relative, "query without payload")
                query.reply_err(f"{relative} needs a {request_cls.schema_id()} payload")
                return
            try:
                request = decode(query.payload.to_bytes(), request_cls, str(query.encoding))
            except DecodeError as exc:
                self.reject(relative, str(exc))
                query.reply_err(f"rejected: {exc}")
                return
            self.stats.event(f"query/{relative}")
            try:
                reply = handler(request)
                query.reply(query.key_expr, encode(reply), encoding=zenoh.Encoding(encoding_for(type(reply))))
            except Exception as exc:
                self.stats.count(f"errors/{relative}")
                self.log.exception("query handler for %s failed", relative)
                query.reply_err(f"internal error: {exc}")

        q = self.session.declare_queryable(self.keys(relative), on_query)
        self._declared.append(q)
        return q

    def query(self, relative: str, request: Message, reply_cls: type[R], timeout: float = 5.0,
              priority: Optional[zenoh.Priority] = None) -> R:
        return query(self.session, self.keys(relative), request, reply_cls, timeout, priority)

    # ------------------------------------------------------------------ timers and lifetime
    def every(self, period: float, fn: Callable[[], None], *, name: str = "timer", wall: bool = False) -> None:
        """Call fn every `period` seconds of the node clock (wall time if `wall`) on its own thread."""
        clock = make_clock("wall") if wall else self.clock

        def loop() -> None:
            next_t = clock.now() + period
            while not self._stop.is_set():
                if not clock.sleep_until(next_t, self._stop):
                    break
                now = clock.now()
                next_t += period
                if next_t <= now or next_t > now + period:  # fell behind, or the clock went back (a sim reset)
                    next_t = now + period
                try:
                    fn()
                except Exception:
                    self.stats.count(f"errors/{name}")
                    self.log.exception("%s failed", name)

        self.thread(loop, name=name)

    def thread(self, target: Callable[[], None], *, name: str) -> threading.Thread:
        t = threading.Thread(target=target, name=f"{self.service}:{name}", daemon=True)
        self._threads.append(t)
        t.start()
        return t

    @property
    def stopping(self) -> threading.Event:
        return self._stop

    def set_status(self, status: str, **detail) -> None:
        if status != self.status:  # transitions only: a service sets its status every cycle
            level = logging.INFO if status == "ok" else logging.WARNING
            self.log.log(level, "status %s -> %s %s", self.status, status, detail or "")
        self.status = status
        self.detail.update(detail)

    def rate_target(self, rate: str, hz: float) -> None:
        """Declare what `rate` (a name in rates_hz, e.g. `pub/cmd_vel`) should reach, in node-clock Hz."""
        self._rate_targets[rate] = hz

    def latency_target(self, latency: str, ms: float) -> None:
        """Declare the budget of `latency` (a name in latencies_ms, e.g. `solve`), in milliseconds."""
        self._latency_targets[latency] = ms

    def _clock_pace(self) -> float:
        """Node-clock seconds per wall second since the last call (1 on wall time; 0 while a sim is paused)."""
        wall0, node0 = self._pace_since
        self._pace_since = wall, now = time.monotonic(), self.clock.now()
        return max(0.0, (now - node0) / max(wall - wall0, 1e-6))

    def _publish_diagnostics(self) -> None:
        rates, lat, counters = self.stats.snapshot()
        pace = self._clock_pace()
        detail = {**self.detail, "cpu_percent": round(self._process.cpu_percent(None), 1)}
        if self._rate_targets:
            detail["rate_targets_hz"] = {k: round(hz * pace, 2) for k, hz in self._rate_targets.items()}
        if self._latency_targets:
            detail["latency_targets_ms"] = dict(self._latency_targets)
        detail["inputs"], detail["queryables"] = dict(self.inputs), dict(self.queryables)
        self._diag.put(Diagnostics(service=self.service, status=self.status, rates_hz=rates,
                                   latencies_ms=lat, counters=counters, detail=detail))

    def stop(self) -> None:
        self._stop.set()

    def spin(self) -> None:
        """Block until SIGINT/SIGTERM (or stop()), then close everything."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self._stop.set())
        try:
            while not self._stop.wait(0.2):
                pass
        finally:
            self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        try:
            if self._token is not None:
                self._token.undeclare()
        except Exception:
            pass
        if self._owns_session:
            self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class QueryError(RuntimeError):
    """A query that got no reply, an error reply, or an undecodable reply."""


def query(session: zenoh.Session, key: str, request: Message, reply_cls: type[R], timeout: float = 5.0,
          priority: Optional[zenoh.Priority] = None) -> R:
    """One request, its reply. `priority` for a bulky request (a model push) that must not hold back on the
    link what goes at the default priority or above (goals, the e-stop)."""
    extra = {"priority": priority} if priority is not None else {}
    replies = session.get(key, payload=encode(request), encoding=zenoh.Encoding(encoding_for(type(request))),
                          timeout=timeout, **extra)
    for reply in replies:
        if reply.ok is not None:
            try:
                return decode(reply.ok.payload.to_bytes(), reply_cls, str(reply.ok.encoding))
            except DecodeError as exc:
                raise QueryError(f"bad reply from {key}: {exc}") from exc
        raise QueryError(f"{key}: {reply.err.payload.to_string()}")
    raise QueryError(f"no reply from {key} within {timeout:.1f} s (is the service up?)")


def run_service(service: str, settings: ServiceSettings, build: Callable[[Node], object]) -> None:
    """The body of every service's __main__: logging, a node, the service's wiring, spin."""
    logging.basicConfig(level=settings.log_level, format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s")
    budget = cpu.budget_of(service, settings)
    cpu.apply(budget)  # before the session and the service start their threads: they inherit it
    node = Node(service, settings, announce=False)  # up to the network once built, not while it builds
    node.detail["cpu_budget"] = budget.describe()
    _stop_when_orphaned(node)
    try:
        app = build(node)
        node.announce()
        node.log.info("%s up on %s", service, node.keys.prefix)
        node.spin()
    finally:
        closer = getattr(locals().get("app"), "close", None)
        if callable(closer):
            closer()
        node.close()


def _stop_when_orphaned(node: Node) -> None:
    """Under a supervisor (`wayfast up`), stop when it dies, even by SIGKILL: no orphan keeps driving."""
    import os

    supervisor = os.environ.get("WAYFAST_SUPERVISOR_PID")
    if not supervisor:
        return

    def watch() -> None:
        while not node.stopping.wait(0.5):
            if os.getppid() != int(supervisor):
                node.log.warning("supervisor %s is gone: stopping", supervisor)
                node.stop()

    node.thread(watch, name="supervisor-watch")


def service_main(service: str, settings_cls: type[ServiceSettings], build: Callable[[Node], object], argv=None) -> None:
    """`python -m services.<service> [--profile P] [field=value ...]`."""
    import argparse

    from common.config import load_settings

    parser = argparse.ArgumentParser(prog=f"python -m services.{service}")
    parser.add_argument("--profile", default=None, help="profile name in deploy/profiles or a YAML path")
    parser.add_argument("overrides", nargs="*", help="setting overrides, field=value (dotted for nested)")
    args = parser.parse_args(argv)
    run_service(service, load_settings(settings_cls, service, args.profile, args.overrides), build)
