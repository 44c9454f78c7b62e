"""`wayfast up`: start a profile's services as separate processes, supervise and stop them.

Each service runs as `python -m services.<name> --profile P [overrides]` in its own process
group. Output is prefixed with the service name on the console and written to
logs/<name>.log. A service that exits unexpectedly is restarted with exponential backoff
(reset once it has stayed up for `stable_s`); one stopped on purpose with pause() stays down
until resume(). SIGINT/SIGTERM stop every service: SIGTERM first, SIGKILL for any still alive
after `grace_s`, so nothing is left running.

Each child runs within its CPU budget (common.cpu: threads, cores, nice, from the profile section,
the overrides and the defaults for this machine's core count): its thread counts are in its
environment before its libraries load, and its affinity and nice level are set the moment it exists.

$WAYFAST_RUN_DIR (logs/run) is a folder that outlives a service's restarts within one run of the
launcher, and no longer: each start() empties it. A service keeps there what it must not forget when it
is restarted (the controller's e-stop latch, and the goal it was driving to).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, TextIO

from common import cpu
from common.config import profile_section, read_profile, resolve_profile

MODULES = {"router": "deploy.router"}


def module_for(service: str) -> str:
    return MODULES.get(service, f"services.{service}")


@dataclass
class Child:
    name: str
    argv: list[str]
    budget: cpu.Budget
    proc: Optional[subprocess.Popen] = None
    restarts: int = 0
    started_at: float = 0.0
    next_start: float = 0.0
    backoff: float = 1.0
    paused: bool = False  # stopped by pause(): poll() does not restart it
    log_file: Optional[TextIO] = None
    reader: Optional[threading.Thread] = field(default=None, repr=False)


class Launcher:
    def __init__(self, profile: str, services: Optional[list[str]] = None, overrides: Optional[list[str]] = None,
                 log_dir: str | Path = "logs", grace_s: float = 4.0, stable_s: float = 30.0,
                 max_backoff_s: float = 30.0, console: TextIO = sys.stdout, env: Optional[dict] = None):
        path = resolve_profile(profile)
        if path is None:
            raise ValueError("a profile is needed")
        data = read_profile(path)
        names = services or data.get("services") or []
        if not names:
            raise ValueError(f"profile {path} lists no services")
        self.grace_s, self.stable_s, self.max_backoff_s = grace_s, stable_s, max_backoff_s
        self.console = console
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir = self.log_dir / "run"
        self._stop = threading.Event()
        self._print_lock = threading.Lock()
        # PYTHONFAULTHANDLER: a service that dies of a signal (a segfault in a C library) leaves every
        # thread's Python stack in its log, where the restart would otherwise leave only its exit code.
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1",
                    "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
                    "WAYFAST_SUPERVISOR_PID": str(os.getpid()), "WAYFAST_RUN_DIR": str(self.run_dir.resolve()),
                    **(env or {})}
        per_service: dict[str, list[str]] = {}
        for item in overrides or []:
            svc, _, rest = item.partition(".")
            per_service.setdefault(svc, []).append(rest)
        self.children = [
            Child(n, [sys.executable, "-m", module_for(n), "--profile", str(path), *per_service.get(n, [])],
                  cpu.budget_from_profile(n, profile_section(data, n, per_service.get(n))))
            for n in names
        ]

    def _emit(self, child: Child, line: str) -> None:
        with self._print_lock:
            self.console.write(f"[{child.name:>10}] {line}")
            self.console.flush()
        if child.log_file:
            child.log_file.write(line)
            child.log_file.flush()

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        for line in iter(proc.stdout.readline, ""):
            self._emit(child, line)

    def _start(self, child: Child) -> None:
        if child.log_file is None:
            child.log_file = open(self.log_dir / f"{child.name}.log", "a", buffering=1)
        child.proc = subprocess.Popen(child.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                      env={**self.env, **cpu.thread_env(child.budget)}, start_new_session=True)
        try:
            cpu.place(child.proc.pid, child.budget)  # now, so that its imports already run within it
        except ProcessLookupError:  # gone at once; poll() reports and restarts it
            pass
        child.started_at = time.monotonic()
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.reader.start()
        self._emit(child, f"started pid {child.proc.pid} ({child.budget.describe()}): {' '.join(child.argv[1:])}\n")

    def start(self) -> None:
        shutil.rmtree(self.run_dir, ignore_errors=True)
        self.run_dir.mkdir(parents=True)
        for child in self.children:
            self._start(child)
            if child.name == "router":
                time.sleep(0.5)  # let the rendezvous listen before the others connect

    def poll(self) -> None:
        """Restart children that died, with backoff."""
        now = time.monotonic()
        for child in self.children:
            if child.paused:
                continue
            proc = child.proc
            if proc is not None and proc.poll() is not None:
                up_for = now - child.started_at
                child.backoff = 1.0 if up_for > self.stable_s else min(child.backoff * 2, self.max_backoff_s)
                child.next_start = now + child.backoff
                self._emit(child, f"exited with code {proc.returncode} after {up_for:.1f} s; "
                                  f"restarting in {child.backoff:.0f} s\n")
                child.proc = None
            elif proc is None and now >= child.next_start and not self._stop.is_set():
                child.restarts += 1
                self._start(child)

    def run(self) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self._stop.set())
        self.start()
        try:
            while not self._stop.wait(0.2):
                self.poll()
        finally:
            self.stop()
        return 0

    def pause(self, name: str) -> None:
        """Stop one service and keep it down until resume()."""
        child = self._child(name)
        if child.paused:
            return
        child.paused = True
        self._terminate([child])
        self._emit(child, "paused\n")

    def resume(self, name: str) -> bool:
        """Start a paused service again; False if it was not paused."""
        child = self._child(name)
        if not child.paused:
            return False
        child.paused = False
        self._start(child)
        return True

    def _child(self, name: str) -> Child:
        for child in self.children:
            if child.name == name:
                return child
        raise KeyError(f"no service {name!r} in this launcher")

    def _terminate(self, children: list[Child]) -> None:
        """SIGTERM each child's process group, SIGKILL what is still alive after grace_s."""
        live = [c for c in children if c.proc is not None and c.proc.poll() is None]
        for child in reversed(live):
            os.killpg(child.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for child in live:
            try:
                child.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._emit(child, f"did not stop within {self.grace_s:.0f} s: killed\n")
        for child in children:
            if child.proc is not None:
                try:
                    os.killpg(child.proc.pid, signal.SIGKILL)  # the whole group: no grandchild survives
                except ProcessLookupError:
                    pass
                child.proc.wait()
                child.proc = None  # never signal that pid again: it may be reused
            if child.reader is not None:
                child.reader.join(timeout=1.0)

    def stop(self) -> None:
        self._stop.set()
        self._terminate(self.children)
        for child in self.children:
            if child.log_file:
                child.log_file.close()
                child.log_file = None


def interrupt_on_signals() -> None:
    """Make SIGINT and SIGTERM raise KeyboardInterrupt, so the `finally` of a foreground command (a
    benchmark, the demo, a collection) stops the stack it started before the process exits. SIGINT too:
    a shell starts background jobs with it ignored, and Python then keeps it ignored."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, interrupt)


def profile_on_port(profile: str, port: int, path: str | Path, **sections) -> Path:
    """A copy of `profile` whose router listens, and whose services connect, on loopback `port`
    (so a test or benchmark stack never meets another stack on the machine); `sections` update
    per-service settings."""
    import yaml

    data = read_profile(profile)
    endpoint = f"tcp/127.0.0.1:{port}"
    data["zenoh"] = {**data.get("zenoh", {}), "connect": [endpoint], "listen": []}
    data["router"] = {**data.get("router", {}), "zenoh": {"mode": "router", "listen": [endpoint], "connect": []}}
    for name, values in sections.items():
        data[name] = {**(data.get(name) or {}), **values}
    path = Path(path)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path
