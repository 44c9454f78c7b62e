"""`wayfast bench stack`: the whole sim-profile stack driving, as each service keeps up with its target.

The sim profile's robot stack (router, sim, estimator, perception, controller; no operator) runs as
separate processes on a loopback port of its own, each within its CPU budget (common.cpu), the sim
at real time. Missions (deploy.mission) drive one after another until `--seconds` sim seconds of
driving are done. Meanwhile the benchmark listens as any client would:
- every service's diagnostics: its main rate against the target it declares, its CPU use;
- every `cmd_vel`: the stamp of the camera frame behind the map it was planned on, against the sim
  clock when it arrives: frame_to_cmd_ms_p50/p99 (camera frame -> traversability -> command);
- where that time goes: each map's age when it arrives (frame_to_map_ms_p50); the frame's age when
  perception's model takes it, its inference and the controller's solve, as their diagnostics report
  them; and how long a map is planned on until the next replaces it (map_to_cmd_ms_p50);
- the controller's stops for a stale map and perception's frames dropped as too old (counters).
Setting overrides (`perception.cpu.threads=2`) compare budgets on the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import threading
from collections import defaultdict
from pathlib import Path
from typing import Optional

import numpy as np

from common import keys as K
from common.config import read_profile
from common.keys import Keys
from common.messages import Clock, CmdVel, Diagnostics, TraversabilityMap
from deploy.commands import KEEPS_UP_SHARE
from deploy.mission import decoding, run_mission, stack_on_free_port

# The targets on a 2-core machine.
TARGET_PERCEPTION_HZ = 5.0
TARGET_FRAME_TO_CMD_MS_P50 = 250.0
MAX_PLAUSIBLE_LATENCY_S = 10.0  # a command's frame from before a sim reset (clock went back) is no sample


class StackWatch:
    """What a client sees of the running stack: diagnostics per service, cmd_vel frame latencies."""

    def __init__(self, session, keys: Keys):
        self.lock = threading.Lock()
        self.sim_time: Optional[float] = None
        self.recording = False
        self.latencies_ms: list[float] = []
        self.map_ages_ms: dict[float, float] = {}  # source stamp -> the map's age when it arrived
        self.held_ms: list[float] = []
        self.commands = self.planned_commands = 0
        self.diagnostics: dict[str, list[Diagnostics]] = defaultdict(list)
        self._subs = [session.declare_subscriber(keys(K.CLOCK), decoding(Clock, self._on_clock)),
                      session.declare_subscriber(keys(K.CMD_VEL), decoding(CmdVel, self._on_cmd)),
                      session.declare_subscriber(keys(K.TRAVERSABILITY), decoding(TraversabilityMap, self._on_map)),
                      session.declare_subscriber(keys(K.diagnostics("*")), decoding(Diagnostics, self._on_diag))]

    def _on_map(self, m: TraversabilityMap) -> None:
        if not self.recording or self.sim_time is None:
            return
        age = self.sim_time - m.source_stamp
        if 0.0 <= age < MAX_PLAUSIBLE_LATENCY_S:
            with self.lock:
                self.map_ages_ms[m.source_stamp] = 1e3 * age

    def _on_clock(self, m: Clock) -> None:
        self.sim_time = m.time

    def _on_cmd(self, m: CmdVel) -> None:
        if not self.recording or self.sim_time is None:
            return
        with self.lock:
            self.commands += 1
            if m.source_stamp is None:
                return
            self.planned_commands += 1
            age = self.sim_time - m.source_stamp  # on the sim clock, as the stack measures time
            if 0.0 <= age < MAX_PLAUSIBLE_LATENCY_S:
                self.latencies_ms.append(1e3 * age)
                if m.source_stamp in self.map_ages_ms:
                    self.held_ms.append(1e3 * age - self.map_ages_ms[m.source_stamp])

    def _on_diag(self, m: Diagnostics) -> None:
        if self.recording:
            with self.lock:
                self.diagnostics[m.service].append(m)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def counter_delta(reports: list[Diagnostics], name: str) -> int:
    """How much a running counter grew over the reports (a restarted service starts from 0 again)."""
    values = [r.counters.get(name, 0) for r in reports]
    return int(sum(b - a if b >= a else b for a, b in zip(values, values[1:])))


def service_figures(reports: list[Diagnostics]) -> dict:
    """Mean main rate against its target, and CPU use, over a service's reports."""
    out: dict = {"reports": len(reports)}
    cpu = [r.detail["cpu_percent"] for r in reports if "cpu_percent" in r.detail]
    out["cpu_percent_mean"] = round(float(np.mean(cpu)), 1) if cpu else None
    budgets = [r.detail["cpu_budget"] for r in reports if "cpu_budget" in r.detail]
    out["cpu_budget"] = budgets[-1] if budgets else None
    targets = [r.detail.get("rate_targets_hz") or {} for r in reports]
    out["rates"] = {}
    for rate in sorted({k for t in targets for k in t}):
        hz = float(np.mean([r.rates_hz.get(rate, 0.0) for r in reports]))
        target = float(np.mean([t[rate] for t in targets if rate in t]))
        out["rates"][rate] = {"hz": round(hz, 2), "target_hz": round(target, 2),
                              "share": round(hz / target, 3) if target > 0 else None,
                              "keeps_up": target <= 0 or hz >= KEEPS_UP_SHARE * target}
    return out


def p50(values) -> Optional[float]:
    return round(float(np.percentile(values, 50)), 1) if len(values) else None


def reported_p50(reports: list[Diagnostics], latency: str) -> Optional[float]:
    """The median of a service's per-period median of one latency."""
    return p50([r.latencies_ms[latency] for r in reports if latency in r.latencies_ms])


def figures(watch: StackWatch, driven_s: float, missions: list[dict]) -> dict:
    with watch.lock:
        lat = np.asarray(watch.latencies_ms)
        map_ages, held = list(watch.map_ages_ms.values()), list(watch.held_ms)
        reports = {name: list(rs) for name, rs in watch.diagnostics.items()}
        commands, planned = watch.commands, watch.planned_commands
    services = {name: service_figures(rs) for name, rs in sorted(reports.items())}
    perception = reports.get("perception", [])
    controller = reports.get("controller", [])
    maps_hz = services.get("perception", {}).get("rates", {}).get(f"pub/{K.TRAVERSABILITY}", {}).get("hz")
    report = {
        "driven_s": round(driven_s, 1), "missions": missions, "services": services,
        "frame_to_cmd_ms_p50": p50(lat),
        "frame_to_cmd_ms_p99": round(float(np.percentile(lat, 99)), 1) if lat.size else None,
        "frame_to_cmd_samples": int(lat.size), "commands": commands, "commands_planned_on_a_map": planned,
        "frame_to_map_ms_p50": p50(map_ages), "frame_age_ms_p50": reported_p50(perception, "frame_age"),
        "inference_ms_p50": reported_p50(perception, "inference"),
        "map_to_cmd_ms_p50": p50(held), "solve_ms_p50": reported_p50(controller, "solve"),
        "stale_map_stops": counter_delta(controller, "stops/stale_map"),
        "dropped_frames": counter_delta(perception, "frames/stale"),
        "frames_overwritten": counter_delta(perception, "frames/overwritten"),
        "perception_hz": maps_hz,
        "load_average": os.getloadavg(),
    }
    report["targets_met"] = {
        f"perception_hz >= {TARGET_PERCEPTION_HZ:g}": maps_hz is not None and maps_hz >= TARGET_PERCEPTION_HZ,
        f"frame_to_cmd_ms_p50 <= {TARGET_FRAME_TO_CMD_MS_P50:g}": report["frame_to_cmd_ms_p50"] is not None
        and report["frame_to_cmd_ms_p50"] <= TARGET_FRAME_TO_CMD_MS_P50,
    }
    return report


def print_table(r: dict) -> None:
    print(f"\nstack over {r['driven_s']:.0f} s of driving ({len(r['missions'])} missions), "
          f"load average {', '.join(f'{x:.1f}' for x in r['load_average'])}")
    print(f"  {'service':<11} {'rate':<22} {'Hz':>6} {'target':>7} {'share':>6} {'cpu %':>6}  budget")
    for name, s in r["services"].items():
        rows = s["rates"].items() or [("-", None)]
        for rate, f in rows:
            flag = "" if f is None or f["keeps_up"] else "  LOW"
            print(f"  {name:<11} {rate:<22} {'-' if f is None else format(f['hz'], '6.1f'):>6} "
                  f"{'-' if f is None else format(f['target_hz'], '7.1f'):>7} "
                  f"{'-' if f is None or f['share'] is None else format(f['share'], '6.0%'):>6} "
                  f"{'-' if s['cpu_percent_mean'] is None else format(s['cpu_percent_mean'], '6.0f'):>6}  "
                  f"{s['cpu_budget'] or '-'}{flag}")
    fmt = lambda v: "-" if v is None else f"{v:.0f}"
    print(f"  frame -> cmd: p50 {fmt(r['frame_to_cmd_ms_p50'])} ms, p99 {fmt(r['frame_to_cmd_ms_p99'])} ms "
          f"({r['frame_to_cmd_samples']} of {r['commands']} commands planned on a map)")
    print(f"    of which frame -> map p50 {fmt(r['frame_to_map_ms_p50'])} ms (the frame waiting {fmt(r['frame_age_ms_p50'])}, "
          f"inference {fmt(r['inference_ms_p50'])}), "
          f"map -> cmd p50 {fmt(r['map_to_cmd_ms_p50'])} ms (solve {fmt(r['solve_ms_p50'])})")
    print(f"  stale-map stops {r['stale_map_stops']}, dropped frames (too old) {r['dropped_frames']}, "
          f"frames overwritten while the model ran {r['frames_overwritten']}")
    print("  targets: " + ", ".join(f"{k} {'met' if ok else 'MISSED'}" for k, ok in r["targets_met"].items()))


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stack = [s for s in read_profile(args.profile).get("services", []) if s != "gateway"]  # no operator needed
    with stack_on_free_port(args.profile, out, stack, args.overrides,
                            sim={"realtime_factor": args.rtf, "scenario": args.scenario}) as (launcher, session, keys):
        watch = StackWatch(session, keys)
        try:
            missions: list[dict] = []
            driven, seed = 0.0, args.seed
            watch.recording = True
            while driven < args.seconds:
                launcher.poll()
                result = run_mission(session, keys, args.scenario, seed, args.model,
                                     time_limit_s=args.seconds - driven, progress=print,
                                     realtime_factor=args.rtf)
                driven += result.time_s
                missions.append({"seed": seed, "outcome": result.outcome, "sim_s": round(result.time_s, 1),
                                 "wall_s": round(result.wall_s, 1)})
                seed += 1
            watch.recording = False
            report = figures(watch, driven, missions)
        finally:
            watch.close()
    print_table(report)
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    return 0


def register(benches) -> None:
    p = benches.add_parser("stack", help="the sim stack driving: each service's rate against its target, "
                                         "frame-to-command latency, stale-map stops, dropped frames")
    p.add_argument("--profile", default="sim")
    p.add_argument("--seconds", type=float, default=60.0, help="sim seconds of driving")
    p.add_argument("--rtf", type=float, default=1.0, help="sim real-time factor")
    p.add_argument("--scenario", default="mixed")
    p.add_argument("--seed", type=int, default=100, help="first mission's seed (the next mission takes the next)")
    p.add_argument("--model", default="default", help="perception model (default: the shipped TravNet)")
    p.add_argument("--out", default="out/bench_stack", help="services' logs")
    p.add_argument("--json", dest="json_path")
    p.add_argument("overrides", nargs="*", help="per-service setting overrides: SERVICE.field=value")
    p.set_defaults(func=run)
