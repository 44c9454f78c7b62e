"""`wayfast bench soak --minutes M`: missions back to back in the sim for M wall minutes, as a long day
in the field would run them, watching what leaks.

The sim profile's whole stack (gateway included) runs under the real launcher on a port of its own.
Each mission is recorded through the gateway's API, as an operator's record button would. Every
`--sample-s` seconds (60) each service's resident memory and open file descriptors are read
(psutil). At the end every recording is read back whole with the mcap library's own reader.

Figures per service: RSS at the first and last sample, its growth in MB/h (least squares over the
samples after `--warmup-minutes`, when caches and arenas have filled), file descriptors (first, at the
end of the warm-up, last, max; the kinds held more of at the end than then) and restarts, with the
series and a plot (RSS, the part of it that is Zenoh's shared memory, descriptors). Targets at M = 60:
growth <= 20 MB/h, descriptors flat past the warm-up, no restart, every recording readable.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import threading
import time
from collections import Counter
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
FD_SLACK = 2  # descriptors a service may hold beyond its first sample past the warm-up (a socket being replaced)


def proc_sample(pid: int) -> Optional[dict]:
    """Resident memory (MB: all of it, and the part that is shared memory), open file descriptors of a
    running process; None if it is gone."""
    try:
        p = psutil.Process(pid)
        with p.oneshot():
            out = {"rss_mb": p.memory_info().rss / 2**20, "fds": p.num_fds(), "shmem_mb": 0.0}
    except psutil.Error:
        return None
    try:  # Linux: Zenoh's shared-memory pools (ours and the peers' we read) count in RSS as RssShmem
        with open(f"/proc/{pid}/status") as f:
            out["shmem_mb"] = next((int(line.split()[1]) / 1024 for line in f if line.startswith("RssShmem")), 0.0)
    except OSError:
        pass
    return out


def fd_kinds(pid: int) -> Counter:
    """What a process holds open, by kind: 'socket', 'pipe', 'anon_inode:[eventfd]', or a file's path.

    Sockets and pipes are counted by kind, not inode, so that the first and last sample of a process
    compare: a descriptor that leaks shows as a kind whose count grew."""
    kinds: Counter = Counter()
    fd_dir = Path(f"/proc/{pid}/fd")
    try:
        entries = list(fd_dir.iterdir())
    except OSError:
        return kinds
    for entry in entries:
        try:
            target = os.readlink(entry)
        except OSError:  # closed between the listing and the read
            continue
        kinds[target.split(":", 1)[0] if target.startswith(("socket:", "pipe:")) else target] += 1
    return kinds


def fds_grown(first: Counter, last: Counter) -> dict[str, int]:
    """The kinds of descriptor a process holds more of at its last sample than at its first."""
    return {kind: last[kind] - first[kind] for kind in sorted(last) if last[kind] > first[kind]}


def set_recording(api: str, token: str, on: bool) -> dict:
    """The gateway's record button, through its API."""
    request = urllib.request.Request(api, data=json.dumps({"recording": on}).encode(), method="POST",
                                     headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as reply:
        return json.loads(reply.read())


class Sampler:
    """Samples every child of the launcher every `period_s` on a thread of its own."""

    def __init__(self, launcher: Launcher, period_s: float, warmup_s: float):
        self.launcher, self.period_s, self.warmup_s = launcher, period_s, warmup_s
        self.t0 = time.monotonic()
        self.samples: dict[str, list[tuple[float, float, int]]] = {c.name: [] for c in launcher.children}
        self.shmem_mb: dict[str, list[float]] = {c.name: [] for c in launcher.children}
        self.fds_settled: dict[str, Counter] = {}  # what each held open at its first sample past the warm-up
        self.fds_last: dict[str, Counter] = {}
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
                self.shmem_mb[child.name].append(s["shmem_mb"])
                self.fds_last[child.name] = fd_kinds(proc.pid)
                if t >= self.warmup_s:
                    self.fds_settled.setdefault(child.name, self.fds_last[child.name])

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


def fds_after_warmup(samples: list[tuple[float, float, int]], warmup_s: float) -> Optional[int]:
    """Descriptors at the first sample past the warm-up: the baseline of 'flat'. In the warm-up a
    service maps each peer's Zenoh shared-memory segment (one descriptor each) at the first large
    message it reads from that peer; those stay open for the peer's life, as they should."""
    return next((s[2] for s in samples if s[0] >= warmup_s), None)


def service_figures(launcher: Launcher, sampler: Sampler, warmup_s: float) -> dict:
    out = {}
    for child in launcher.children:
        s = sampler.samples[child.name]
        if not s:
            out[child.name] = {"samples": 0, "restarts": child.restarts}
            continue
        growth = growth_mb_per_h(s, warmup_s)
        fds = [x[2] for x in s]
        settled = fds_after_warmup(s, warmup_s)
        out[child.name] = {
            "samples": len(s), "rss_mb_first": round(s[0][1], 1), "rss_mb_last": round(s[-1][1], 1),
            "rss_growth_mb_per_h": None if growth is None else round(growth, 1),
            "fds_first": fds[0], "fds_last": fds[-1], "fds_max": max(fds), "restarts": child.restarts,
            "fds_settled": settled,
            "fds_grown": fds_grown(sampler.fds_settled.get(child.name, Counter()),
                                   sampler.fds_last.get(child.name, Counter())),
            "rss_ok": growth is None or growth <= TARGET_RSS_MB_PER_H,
            "fds_flat": settled is None or fds[-1] <= settled + FD_SLACK,
            "series": {"t_s": [round(x[0], 1) for x in s], "rss_mb": [round(x[1], 1) for x in s], "fds": fds,
                       "shmem_mb": [round(x, 1) for x in sampler.shmem_mb[child.name]]},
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
        sampler = Sampler(launcher, args.sample_s, 60.0 * args.warmup_minutes)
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
        "minutes": args.minutes, "warmup_minutes": args.warmup_minutes, "scenario": args.scenario,
        "model": args.model, "missions": len(missions),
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
    plot = Path(args.plot) if args.plot else out / "soak.png"
    plot_services(report, plot)
    print(f"  plot: {plot}")
    return 0


def plot_services(report: dict, path: Path) -> None:
    """RSS and open descriptors of every service over the soak, the warm-up shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rss, ax_fds) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name, s in report["services"].items():
        series = s.get("series")
        if not series:
            continue
        minutes = np.asarray(series["t_s"]) / 60.0
        rss = np.asarray(series["rss_mb"])
        growth = s["rss_growth_mb_per_h"]
        line, = ax_rss.plot(minutes, rss - rss[0], label=f"{name} ({'-' if growth is None else f'{growth:.1f}'} MB/h)")
        if any(series["shmem_mb"]):
            ax_rss.plot(minutes, series["shmem_mb"], ls=":", color=line.get_color())
        ax_fds.step(minutes, series["fds"], where="post", label=name)
    for ax in (ax_rss, ax_fds):
        ax.axvspan(0, report["warmup_minutes"], color="0.9", label="warm-up (not in the growth)" if ax is ax_rss else None)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    ax_rss.set_ylabel("RSS since the first sample (MB)\n(dotted: Zenoh shared memory in it)")
    ax_fds.set_ylabel("open file descriptors")
    ax_fds.set_xlabel("wall minutes")
    ax_rss.set_title(f"soak: {report['minutes']:g} min, {report['missions']} missions ({report['scenario']})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def print_table(r: dict) -> None:
    print(f"\nsoak: {r['minutes']:g} min, {r['missions']} missions {r['outcomes']}")
    print(f"  {'service':<11} {'RSS MB first':>12} {'last':>7} {'MB/h':>7} {'fds first/warm/last':>19} {'restarts':>9}")
    for name, s in r["services"].items():
        if not s.get("samples"):
            print(f"  {name:<11} (never sampled) restarts {s['restarts']}")
            continue
        growth = "-" if s["rss_growth_mb_per_h"] is None else f"{s['rss_growth_mb_per_h']:.1f}"
        print(f"  {name:<11} {s['rss_mb_first']:>12.1f} {s['rss_mb_last']:>7.1f} {growth:>7} "
              f"{s['fds_first']:>7}/{'-' if s['fds_settled'] is None else s['fds_settled']:>4}/{s['fds_last']:<6} "
              f"{s['restarts']:>9}"
              + (f"  more open: {s['fds_grown']}" if s.get("fds_grown") else ""))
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
    p.add_argument("--plot", help="PNG of RSS and descriptors over time (default: soak.png under --out)")
    p.add_argument("overrides", nargs="*", help="per-service setting overrides: SERVICE.field=value")
    p.set_defaults(func=run)
