"""`wayfast bench soak --minutes M`: missions back to back in the sim for M wall minutes, as a long day
in the field would run them, watching what leaks.

The sim profile's whole stack (gateway included) runs under the real launcher on a port of its own.
Each mission is recorded through the gateway's API, as an operator's record button would. Every
`--sample-s` seconds (60) each service's resident memory and open file descriptors are read
(psutil). At the end every recording is read back whole with the mcap library's own reader.

Figures per service: RSS at the first and last sample, its growth in MB/h (least squares over the
samples after `--warmup-minutes`, when caches and arenas have filled), file descriptors (first, last,
max) and restarts. Targets at M = 60: growth <= 20 MB/h, file descriptors flat, no restart, every
recording readable.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import threading
import time
from pathlib import Path
from typing import Optional

import urllib.request

import numpy as np
import psutil
from mcap.reader import make_reader

from common.testing import free_port
from deploy.launcher import Launcher
from deploy.mission import run_mission, stack_on_free_port

TARGET_RSS_MB_PER_H = 20.0
FD_SLACK = 2  # descriptors a service may hold open beyond its first sample (a socket being replaced)


def proc_sample(pid: int) -> Optional[dict]:
    """Resident memory (MB) and open file descriptors of a running process; None if it is gone."""
    try:
        p = psutil.Process(pid)
        with p.oneshot():
            return {"rss_mb": p.memory_info().rss / 2**20, "fds": p.num_fds()}
    except psutil.Error:
        return None


def set_recording(api: str, token: str, on: bool) -> dict:
    """The gateway's record button, through its API."""
    request = urllib.request.Request(api, data=json.dumps({"recording": on}).encode(), method="POST",
                                     headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as reply:
        return json.loads(reply.read())


class Sampler:
    """Samples every child of the launcher every `period_s` on a thread of its own."""

    def __init__(self, launcher: Launcher, period_s: float):
        self.launcher, self.period_s = launcher, period_s
        self.t0 = time.monotonic()
        self.samples: dict[str, list[tuple[float, float, int]]] = {c.name: [] for c in launcher.children}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="soak-sampler", daemon=True)
        self._thread.start()

    def sample(self) -> None:
        t = time.monotonic() - self.t0
        for child in self.launcher.children:
            proc = child.proc
            s = proc_sample(proc.pid) if proc is not None and proc.poll() is None else None
            if s is not None:
                self.samples[child.name].append((t, s["rss_mb"], s["fds"]))

    def _run(self) -> None:
        self.sample()
        while not self._stop.wait(self.period_s):
            self.sample()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.sample()


def growth_mb_per_h(samples: list[tuple[float, float, int]], warmup_s: float) -> Optional[float]:
    """Least-squares slope of RSS over the samples after the warm-up, in MB per hour."""
    t = np.array([s[0] for s in samples if s[0] >= warmup_s])
    rss = np.array([s[1] for s in samples if s[0] >= warmup_s])
    if t.size < 3 or np.ptp(t) <= 0:
        return None
    return float(np.polyfit(t / 3600.0, rss, 1)[0])


def readable(path: str) -> dict:
    """Read the whole file with mcap's reader: its summary and every message."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            count = sum(1 for _ in reader.iter_messages())
        return {"path": path, "readable": summary is not None, "messages": count}
    except Exception as exc:  # any failure to read is the finding
        return {"path": path, "readable": False, "error": f"{type(exc).__name__}: {exc}"}


def service_figures(launcher: Launcher, sampler: Sampler, warmup_s: float) -> dict:
    out = {}
    for child in launcher.children:
        s = sampler.samples[child.name]
        if not s:
            out[child.name] = {"samples": 0, "restarts": child.restarts}
            continue
        growth = growth_mb_per_h(s, warmup_s)
        fds = [x[2] for x in s]
        out[child.name] = {
            "samples": len(s), "rss_mb_first": round(s[0][1], 1), "rss_mb_last": round(s[-1][1], 1),
            "rss_growth_mb_per_h": None if growth is None else round(growth, 1),
            "fds_first": fds[0], "fds_last": fds[-1], "fds_max": max(fds), "restarts": child.restarts,
            "rss_ok": growth is None or growth <= TARGET_RSS_MB_PER_H,
            "fds_flat": fds[-1] <= fds[0] + FD_SLACK,
        }
    return out


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    web_port, token = free_port(), secrets.token_urlsafe(12)
    record_dir = out / "recordings"
    api = f"http://127.0.0.1:{web_port}/api/record"
    missions: list[dict] = []
    recordings: list[str] = []
    with stack_on_free_port(args.profile, out, None, args.overrides,
                            sim={"realtime_factor": args.rtf, "scenario": args.scenario},
                            gateway={"port": web_port, "token": token, "record_dir": str(record_dir)}) as (
            launcher, session, keys):
        sampler = Sampler(launcher, args.sample_s)
        deadline = time.monotonic() + 60.0 * args.minutes
        seed = args.seed
        try:
            while time.monotonic() < deadline:
                launcher.poll()
                set_recording(api, token, True)
                try:
                    result = run_mission(session, keys, args.scenario, seed, args.model, time_limit_s=args.time_limit,
                                         progress=lambda line: print(f"  {line.strip()}", flush=True),
                                         realtime_factor=args.rtf, on_tick=lambda t: launcher.poll())
                finally:
                    stopped = set_recording(api, token, False)
                    if stopped.get("path"):
                        recordings.append(stopped["path"])
                missions.append({"seed": seed, "outcome": result.outcome, "sim_s": round(result.time_s, 1)})
                left = (deadline - time.monotonic()) / 60.0
                print(f"mission {len(missions)} (seed {seed}): {result.outcome} in {result.time_s:.0f} s; "
                      f"{max(left, 0):.1f} min left", flush=True)
                seed += 1
        finally:
            sampler.stop()
        services = service_figures(launcher, sampler, 60.0 * args.warmup_minutes)
    reads = [readable(p) for p in recordings]
    report = {
        "minutes": args.minutes, "scenario": args.scenario, "model": args.model, "missions": len(missions),
        "outcomes": {o: sum(m["outcome"] == o for m in missions) for o in sorted({m["outcome"] for m in missions})},
        "services": services,
        "recordings": len(reads), "recordings_readable": sum(r["readable"] for r in reads),
        "recording_messages": sum(r.get("messages", 0) for r in reads),
        "unreadable": [r for r in reads if not r["readable"]],
        "load_average": os.getloadavg(),
    }
    report["targets_met"] = {
        f"rss growth <= {TARGET_RSS_MB_PER_H:g} MB/h": all(s.get("rss_ok", True) for s in services.values()),
        "file descriptors flat": all(s.get("fds_flat", True) for s in services.values()),
        "no restart": all(s["restarts"] == 0 for s in services.values()),
        "every recording readable": report["recordings_readable"] == report["recordings"] > 0,
    }
    print_table(report)
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    return 0


def print_table(r: dict) -> None:
    print(f"\nsoak: {r['minutes']:g} min, {r['missions']} missions {r['outcomes']}")
    print(f"  {'service':<11} {'RSS MB first':>12} {'last':>7} {'MB/h':>7} {'fds':>9} {'restarts':>9}")
    for name, s in r["services"].items():
        if not s.get("samples"):
            print(f"  {name:<11} (never sampled) restarts {s['restarts']}")
            continue
        growth = "-" if s["rss_growth_mb_per_h"] is None else f"{s['rss_growth_mb_per_h']:.1f}"
        print(f"  {name:<11} {s['rss_mb_first']:>12.1f} {s['rss_mb_last']:>7.1f} {growth:>7} "
              f"{s['fds_first']:>4}->{s['fds_last']:<4} {s['restarts']:>9}")
    print(f"  recordings: {r['recordings_readable']} of {r['recordings']} readable, {r['recording_messages']} messages")
    print("  targets: " + ", ".join(f"{k} {'met' if ok else 'MISSED'}" for k, ok in r["targets_met"].items()))


def register(benches) -> None:
    p = benches.add_parser("soak", help="missions back to back for --minutes: per service RSS and file descriptors, "
                                        "restarts, every recording read back")
    p.add_argument("--minutes", type=float, default=60.0, help="wall minutes of missions")
    p.add_argument("--profile", default="sim")
    p.add_argument("--scenario", default="mixed")
    p.add_argument("--seed", type=int, default=0, help="first mission's seed (the next mission takes the next)")
    p.add_argument("--model", default="default", help="perception model (default: the shipped TravNet)")
    p.add_argument("--rtf", type=float, default=1.0, help="sim real-time factor")
    p.add_argument("--time-limit", type=float, default=120.0, help="sim seconds a mission may take")
    p.add_argument("--sample-s", type=float, default=60.0, help="seconds between samples of RSS and descriptors")
    p.add_argument("--warmup-minutes", type=float, default=5.0, help="samples before this are left out of the growth")
    p.add_argument("--out", default="out/bench_soak", help="services' logs and the recordings")
    p.add_argument("--json", dest="json_path")
    p.add_argument("overrides", nargs="*", help="per-service setting overrides: SERVICE.field=value")
    p.set_defaults(func=run)
