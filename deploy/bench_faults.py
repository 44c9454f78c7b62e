"""`wayfast bench faults`: what a mission survives. One mission per fault, in the sim profile under the
real launcher; each fault is injected once, mid-mission, at a seeded time.

Faults, each in its own mission:
- kill -9 of perception, estimator, controller, router or gateway (the launcher restarts it);
- sensor faults the sim injects (`sim/fault`, services.sim.faults): GNSS lost 15 s, GNSS multipath
  jumps of 5-20 m, IMU NaN and saturation bursts, the camera repeating one frame, depth all zero, the
  clock stepping back 2 s;
- `state` and `traversability` duplicated (each message twice), reordered (each message followed by
  the one before it) and delayed (each message again, 0.6 s late, after newer ones), put by a client
  of the network beside the real publisher, for `MESSAGE_FAULT_S`;
- a corrupt checkpoint pushed live through `perception/model`.

Per fault: `stop_ms`, sim milliseconds from the fault to the base standing still on a zero command (as
the sim applies it: truth/traction's commanded speeds, so a dead controller counts once the base's own
cmd_vel timeout stops it); null if the robot never stood still before the mission ended. For faults
that make an input go stale, `stop_limit_ms` is that input's staleness limit plus one control period,
and `stopped_in_time` says whether the robot stood still within it. A map goes stale counting from its
own stamp, so where the last map made from a frame before the fault was published after it (perception's
latency, `map_latency_ms`), the limit starts there. `completed`: the goal was reached.
`crashed`: services the launcher had to restart, the killed one excepted. `status`: the last goal
status and its detail. GNSS faults add the estimate's position error before and during the fault.
"""
from __future__ import annotations

import argparse
import hashlib
import heapq
import json
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from common import keys as K
from common.messages import (Clock, GoalStatus, ModelReply, ModelRequest, SimFault, SimFaultReply, State,
                             TraversabilityMap, TruthPose, TruthTraction)
from common.node import query
from deploy.bench_fuzz import Diag
from deploy.launcher import Launcher
from deploy.mission import decoding, run_mission, stack_on_free_port
from services.controller.settings import ControllerSettings
from services.perception.settings import PerceptionSettings
from services.sim.faults import DEFAULT_CLOCK_STEP_S
from services.sim.settings import SimSettings

MESSAGE_FAULT_S = 10.0  # sim seconds a message fault lasts
DELAY_S = 0.6  # the late copies' delay: past the state's 0.5 s staleness limit
FAULT_AT_S = (4.0, 8.0)  # the fault's time after the goal is sent, drawn per mission
STILL = 1e-6  # |commanded speed| below this: standing still
ARRIVED_M = 1.0  # this close to the goal a stop is the arrival


@dataclass(frozen=True)
class Fault:
    name: str
    kind: str  # "kill", "sensor", "message", "model"
    target: str  # the service, the sim fault, or the key
    duration_s: float = 0.0
    stale: Optional[str] = None  # the input that goes stale: "state", "map" or "cmd_vel"


FAULTS: tuple[Fault, ...] = (
    Fault("kill_perception", "kill", "perception", stale="map"),
    Fault("kill_estimator", "kill", "estimator", stale="state"),
    Fault("kill_controller", "kill", "controller", stale="cmd_vel"),
    Fault("kill_router", "kill", "router"),
    Fault("kill_gateway", "kill", "gateway"),
    Fault("gnss_loss", "sensor", "gnss_loss", 15.0),
    Fault("gnss_jump", "sensor", "gnss_jump", 10.0),
    Fault("imu_nan", "sensor", "imu_nan", 3.0),
    Fault("imu_saturation", "sensor", "imu_saturation", 3.0),
    Fault("camera_frozen", "sensor", "camera_frozen", 10.0, stale="map"),
    Fault("depth_zero", "sensor", "depth_zero", 10.0),  # mapped still: perception cannot tell it from tall grass
    Fault("clock_back", "sensor", "clock_back", stale="state"),  # the estimator starts over on a clock step
    Fault("state_duplicated", "message", K.STATE, MESSAGE_FAULT_S),
    Fault("state_reordered", "message", K.STATE, MESSAGE_FAULT_S),
    Fault("state_delayed", "message", K.STATE, MESSAGE_FAULT_S),
    Fault("traversability_duplicated", "message", K.TRAVERSABILITY, MESSAGE_FAULT_S),
    Fault("traversability_reordered", "message", K.TRAVERSABILITY, MESSAGE_FAULT_S),
    Fault("traversability_delayed", "message", K.TRAVERSABILITY, MESSAGE_FAULT_S),
    Fault("corrupt_model", "model", "perception"),
)


def digest(payload: bytes) -> bytes:
    return hashlib.blake2b(payload, digest_size=16).digest()


class Replayer:
    """Puts copies of what the real publisher sends on one key: duplicated, reordered or delayed. The
    copies are byte for byte the publisher's (same stamp and sequence number), as a network that
    duplicates, reorders or holds back packets would deliver them."""

    def __init__(self, session, key: str, mode: str, delay_s: float = DELAY_S):
        self.mode, self.delay_s = mode, delay_s
        self.active = False
        self.sent = 0
        self._pub = session.declare_publisher(key)
        self._ours: set[bytes] = set()  # digests of our copies, which come back to our subscriber: never copied again
        self._previous: Optional[tuple[bytes, str]] = None
        self._late: list[tuple[float, int, bytes, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sub = session.declare_subscriber(key, self._on)
        self._thread = threading.Thread(target=self._send_late, name="late", daemon=True)
        self._thread.start()

    def _put(self, payload: bytes, encoding: str) -> None:
        with self._lock:
            self._ours.add(digest(payload))
            if len(self._ours) > 4096:
                self._ours.clear()
        self._pub.put(payload, encoding=encoding)
        self.sent += 1

    def _on(self, sample) -> None:
        payload, encoding = sample.payload.to_bytes(), str(sample.encoding)
        with self._lock:
            if digest(payload) in self._ours:
                return
        if not self.active:
            self._previous = None
            return
        if self.mode == "duplicated":
            self._put(payload, encoding)
        elif self.mode == "reordered":
            if self._previous is not None:
                self._put(*self._previous)
            self._previous = (payload, encoding)
        else:
            with self._lock:
                heapq.heappush(self._late, (time.monotonic() + self.delay_s, self.sent + len(self._late), payload,
                                            encoding))

    def _send_late(self) -> None:
        while not self._stop.wait(0.01):
            with self._lock:
                due = []
                while self._late and self._late[0][0] <= time.monotonic():
                    due.append(heapq.heappop(self._late))
            for _, _, payload, encoding in due:
                self._put(payload, encoding)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sub.undeclare()
        self._pub.undeclare()


class Observer:
    """The applied command and the truth pose (sim time), and the estimate's position error."""

    def __init__(self, session, keys: K.Keys):
        self.lock = threading.Lock()
        self.applied: list[tuple[float, float, float]] = []  # (stamp, v, omega) as the base applies them, off the goal
        self.errors: list[tuple[float, float]] = []  # (stamp, |estimate - truth| in xy)
        self.maps: list[tuple[float, float]] = []  # (stamp, source_stamp) of each traversability map
        self.ended = True  # no goal active (none yet, or reached, failed, canceled): a stop then is no fault's
        self.goal: Optional[tuple[float, float]] = None
        self._truth: Optional[TruthPose] = None
        self._now = 0.0  # sim time, from the clock (100 Hz): the fault's time, not the newest truth's (50 Hz)
        self._subs = [session.declare_subscriber(keys(K.CLOCK), decoding(Clock, self._on_clock)),
                      session.declare_subscriber(keys(K.TRUTH_TRACTION), decoding(TruthTraction, self._on_traction)),
                      session.declare_subscriber(keys(K.TRUTH_POSE), decoding(TruthPose, self._on_truth)),
                      session.declare_subscriber(keys(K.STATE), decoding(State, self._on_state)),
                      session.declare_subscriber(keys(K.TRAVERSABILITY), decoding(TraversabilityMap, self._on_map)),
                      session.declare_subscriber(keys(K.GOAL_STATUS), decoding(GoalStatus, self._on_status))]

    def _on_status(self, m: GoalStatus) -> None:
        self.ended = m.status != "active"

    def _on_traction(self, m: TruthTraction) -> None:
        truth, goal = self._truth, self.goal
        if self.ended or truth is None or goal is None or math.dist((truth.pose.x, truth.pose.y), goal) < ARRIVED_M:
            return  # standing still at the goal is arriving, not a fault's stop
        with self.lock:
            self.applied.append((m.header.stamp, m.commanded_v, m.commanded_omega))

    def _on_clock(self, m: Clock) -> None:
        self._now = m.time

    def _on_map(self, m: TraversabilityMap) -> None:
        with self.lock:
            self.maps.append((m.header.stamp, m.source_stamp))

    def _on_truth(self, m: TruthPose) -> None:
        self._truth = m

    def _on_state(self, m: State) -> None:
        truth = self._truth
        if truth is not None:
            with self.lock:
                self.errors.append((truth.header.stamp, math.hypot(m.pose.x - truth.pose.x, m.pose.y - truth.pose.y)))

    def reset(self, goal: tuple[float, float]) -> None:
        self.goal = goal
        with self.lock:
            self.applied.clear()
            self.errors.clear()
            self.maps.clear()

    def mark(self) -> tuple[int, float]:
        """Where the samples stand now: their count and the sim time."""
        with self.lock:
            return len(self.applied), max(self._now, self.applied[-1][0] if self.applied else 0.0)

    def first_stop_after(self, index: int) -> Optional[float]:
        """The stamp of the first zero command among the samples after the first `index`."""
        with self.lock:
            return next((s for s, v, w in self.applied[index:] if abs(v) < STILL and abs(w) < STILL), None)

    def map_latency(self, t_fault: float) -> float:
        """Seconds after the fault that the last map made from a frame before it was published (0 if before)."""
        with self.lock:
            published = [stamp for stamp, source in self.maps if source <= t_fault]
        return max(0.0, max(published) - t_fault) if published else 0.0

    def error_figures(self, t0: float, t1: float) -> dict:
        with self.lock:
            before = [e for s, e in self.errors if t0 - 3.0 <= s < t0]
            during = [e for s, e in self.errors if t0 <= s <= t1]
        return {"before_m": round(float(np.mean(before)), 2) if before else None,
                "max_during_m": round(float(max(during)), 2) if during else None}

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def kill(launcher: Launcher, name: str) -> None:
    child = next(c for c in launcher.children if c.name == name)
    if child.proc is None or child.proc.poll() is not None:
        raise RuntimeError(f"{name} is not running, nothing to kill")
    os.kill(child.proc.pid, signal.SIGKILL)


def corrupt_checkpoint(rng: np.random.Generator) -> bytes:
    """Bytes that start as a torch checkpoint (a zip archive) and then are noise: a truncated,
    overwritten upload."""
    return b"PK\x03\x04" + rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()


class Injector:
    """Injects one fault when the mission's clock reaches `at_s`."""

    def __init__(self, fault: Fault, at_s: float, launcher: Launcher, session, keys: K.Keys,
                 rng: np.random.Generator, observer: Observer):
        self.fault, self.at_s = fault, at_s
        self.launcher, self.session, self.keys, self.rng, self.observer = launcher, session, keys, rng, observer
        self.injected: Optional[tuple[int, float]] = None  # the observer's mark at injection
        self.error = ""
        self.replayer: Optional[Replayer] = None
        if fault.kind == "message":
            self.replayer = Replayer(session, keys(fault.target), fault.name.rsplit("_", 1)[1])

    def tick(self, t: float) -> None:
        if self.replayer is not None and self.injected is not None:
            self.replayer.active = t < self.at_s + self.fault.duration_s
        if self.injected is not None or t < self.at_s:
            return
        self.injected = self.observer.mark()
        f = self.fault
        if f.kind == "kill":
            kill(self.launcher, f.target)
        elif f.kind == "sensor":
            reply = query(self.session, self.keys(K.SIM_FAULT), SimFault(kind=f.target, duration_s=f.duration_s),
                          SimFaultReply)
            if not reply.ok:
                raise RuntimeError(f"the sim refused fault {f.target}: {reply.error}")
        elif f.kind == "message":
            self.replayer.active = True
        else:
            reply = query(self.session, self.keys(K.PERCEPTION_MODEL),
                          ModelRequest(action="swap", name="corrupt", checkpoint=corrupt_checkpoint(self.rng),
                                       client="bench faults"), ModelReply, timeout=60.0)
            self.error = "perception took a corrupt checkpoint" if reply.ok else ""

    def close(self) -> None:
        if self.replayer is not None:
            self.replayer.close()


def staleness_limits() -> dict[str, float]:
    """Seconds each input may age before the robot must stop (the services' defaults), the control
    period, and how long a frozen camera takes to tell (frozen_after_s, and one more frame)."""
    c, sim, p = ControllerSettings(), SimSettings(), PerceptionSettings()
    return {"state": c.stale_after_s, "map": c.map_stale_after_s, "cmd_vel": sim.cmd_timeout,
            "control_period": 1.0 / c.control_rate_hz, "frozen_detection": p.frozen_after_s + 1.0 / sim.rgbd_hz}


def stop_limit_ms(fault: Fault, limits: dict) -> Optional[float]:
    """The input's staleness limit plus one control period (None where no input goes stale); a frozen
    camera's adds the time to tell it is frozen."""
    if fault.stale is None:
        return None
    detection = limits["frozen_detection"] if fault.name == "camera_frozen" else 0.0
    return round(1e3 * (limits[fault.stale] + limits["control_period"] + detection), 1)


def run_fault(fault: Fault, args, launcher: Launcher, session, keys: K.Keys, observer: Observer, diag: Diag,
              rng: np.random.Generator, limits: dict) -> dict:
    at_s = float(rng.uniform(*FAULT_AT_S))
    refused = f"out_of_order/{fault.target}"
    refused0 = diag.counter(refused)
    restarts0 = {c.name: c.restarts for c in launcher.children}
    observer.reset(tuple(args.goal))
    injector = Injector(fault, at_s, launcher, session, keys, rng, observer)

    def on_tick(t: float) -> None:
        launcher.poll()
        injector.tick(t)

    try:
        result = run_mission(session, keys, args.scenario, args.seed, args.model, time_limit_s=args.time_limit,
                             progress=lambda line: print(f"  [{fault.name}] {line.strip()}", flush=True),
                             goal=tuple(args.goal), realtime_factor=args.rtf, on_tick=on_tick)
    finally:
        injector.close()
    wait_for_restarts(launcher, 20.0)
    index, t_fault = injector.injected or (0, None)
    stop = observer.first_stop_after(index) if t_fault is not None else None
    if stop is not None and fault.name == "clock_back":
        stop += DEFAULT_CLOCK_STEP_S  # stamps after the step are that much behind the physics
    limit = stop_limit_ms(fault, limits)
    latency = observer.map_latency(t_fault) if limit is not None and fault.stale == "map" and t_fault else None
    if latency is not None:
        limit = round(limit + 1e3 * latency, 1)
    out = {
        "at_s": round(at_s, 2),
        "injected": t_fault is not None,
        "stop_ms": None if stop is None else round(1e3 * (stop - t_fault), 1),
        "stop_limit_ms": limit,
        "completed": result.success,
        "outcome": result.outcome,
        "time_s": round(result.time_s, 1),
        "crashed": [c.name for c in launcher.children if c.restarts > restarts0[c.name] and c.name != fault.target],
        "status": last_status(result),
    }
    if latency is not None:
        out["map_latency_ms"] = round(1e3 * latency, 1)
    if limit is not None:
        out["stopped_in_time"] = out["stop_ms"] is not None and out["stop_ms"] <= limit
    if fault.name.startswith("gnss") and t_fault is not None:
        out["position_error"] = observer.error_figures(t_fault, t_fault + fault.duration_s)
    if injector.replayer is not None:
        time.sleep(1.5)  # a diagnostics period, for the receivers' counts
        out["copies_put"] = injector.replayer.sent
        out["refused_out_of_order"] = diag.counter(refused) - refused0  # by every latest-value receiver
    if injector.error:
        out["error"] = injector.error
    return out


def last_status(result) -> str:
    return result.outcome if not result.detail else f"{result.outcome}: {result.detail}"


def wait_for_restarts(launcher: Launcher, timeout: float) -> None:
    """Poll the launcher until every service runs again (a killed one comes back after its backoff)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        launcher.poll()
        if all(c.proc is not None and c.proc.poll() is None for c in launcher.children):
            return
        time.sleep(0.2)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = [f for f in FAULTS if not args.only or f.name in args.only]
    unknown = set(args.only or ()) - {f.name for f in FAULTS}
    if unknown:
        raise SystemExit(f"unknown faults {sorted(unknown)}; known: {', '.join(f.name for f in FAULTS)}")
    rng = np.random.default_rng(args.seed)
    limits = staleness_limits()
    report: dict = {"faults": {}, "scenario": args.scenario, "seed": args.seed, "model": args.model}
    with stack_on_free_port(args.profile, out, None, args.overrides,
                            sim={"realtime_factor": args.rtf, "scenario": args.scenario}) as (launcher, session, keys):
        observer, diag = Observer(session, keys), Diag(session, keys)
        try:
            for i, fault in enumerate(chosen):
                print(f"[{i + 1}/{len(chosen)}] {fault.name}", flush=True)
                r = run_fault(fault, args, launcher, session, keys, observer, diag, rng, limits)
                report["faults"][fault.name] = r
                print(f"  -> stop {r['stop_ms']} ms (limit {r['stop_limit_ms']}), {r['status']}, "
                      f"crashed {r['crashed'] or 'none'}", flush=True)
        finally:
            observer.close()
    timed = [r["stop_ms"] for f, r in zip(chosen, report["faults"].values()) if f.stale and r["stop_ms"] is not None]
    report["worst_stop_ms"] = max(timed) if timed else None
    report["missions"] = len(report["faults"])
    print_table(report)
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    return 0


def print_table(r: dict) -> None:
    print(f"\n{'fault':<27} {'stop ms':>8} {'limit':>6} {'done':>5}  crashed / status")
    for name, f in r["faults"].items():
        stop = "-" if f["stop_ms"] is None else f"{f['stop_ms']:.0f}"
        limit = "-" if f["stop_limit_ms"] is None else f"{f['stop_limit_ms']:.0f}"
        print(f"{name:<27} {stop:>8} {limit:>6} {'yes' if f['completed'] else 'no':>5}  "
              f"{','.join(f['crashed']) or '-'} / {f['status']}")
    worst = r["worst_stop_ms"]
    print(f"{r['missions']} missions; worst stop on a stale input: {'-' if worst is None else f'{worst:.0f} ms'}")


def register(benches) -> None:
    p = benches.add_parser("faults", help="one mission per fault (killed services, sensor faults, bad messages, a "
                                          "corrupt model): time to a stopped robot, completion, crashes")
    p.add_argument("--profile", default="sim")
    p.add_argument("--scenario", default="uniform:grass")
    p.add_argument("--seed", type=int, default=0, help="the world's seed, and the faults' times")
    p.add_argument("--model", default="geometric", help="perception model (the shipped TravNet: default)")
    p.add_argument("--rtf", type=float, default=1.0, help="sim real-time factor")
    p.add_argument("--goal", type=float, nargs=2, default=(-2.0, 0.0), metavar=("X", "Y"),
                   help="every mission's goal (default: 15 m ahead of uniform:grass's start)")
    p.add_argument("--time-limit", type=float, default=60.0, help="sim seconds a mission may take")
    p.add_argument("--only", nargs="*", help="these faults only (names as in the report)")
    p.add_argument("--out", default="out/bench_faults", help="services' logs")
    p.add_argument("--json", dest="json_path")
    p.add_argument("overrides", nargs="*", help="per-service setting overrides: SERVICE.field=value")
    p.set_defaults(func=run)
