"""Robot and laptop as separate hosts of a FieldNetwork, each running its own `wayfast up`.

Certificates, credentials and the robot-field / laptop-field profiles are generated for the
namespaces' addresses (deploy.certs, deploy.field), so the two stacks talk only through the
robot's link, over TLS with user/password and the router's access control. Processes started
here (stacks and probes) are stopped with SIGINT, like a person pressing Ctrl-C, then killed
if they linger, and the namespaces are removed. Needs root.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Optional

from common.config import ServiceSettings, load_settings
from deploy.certs import generate
from deploy.field import write_profiles
from deploy.netns import FieldNetwork

GATEWAY_PORT = 8080  # inside the laptop namespace: nothing else listens there


class Probe:
    """A deploy.link_probe process in one host: its JSON lines, collected as they come."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.rows: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.rows.append(json.loads(line))
            except json.JSONDecodeError:
                pass

    def latest(self) -> Optional[dict]:
        return self.rows[-1] if self.rows else None

    def stop(self, timeout: float = 10.0, let_finish: bool = False) -> list[dict]:
        """Its rows, once it ended: asked to stop (SIGINT) at once, or after `timeout` if let_finish."""
        if let_finish:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=2.0)
        return self.rows


class FieldRig:
    def __init__(self, work: str | Path, robot_overrides: tuple[str, ...] = (), laptop_overrides: tuple[str, ...] = (),
                 token: str = "field-rig-token", prefix: Optional[str] = None):
        self.work = Path(work)
        self.robot_overrides, self.laptop_overrides = list(robot_overrides), list(laptop_overrides)
        self.token = token
        self.net = FieldNetwork(prefix=prefix or f"wf{os.getpid() % 100000}")  # two runs never share hosts
        self.procs: list[subprocess.Popen] = []
        self.robot: Optional[subprocess.Popen] = None
        self.laptop: Optional[subprocess.Popen] = None

    # ------------------------------------------------------------------ setup
    def up(self) -> "FieldRig":
        self.net.up()
        self.secrets = self.work / "secrets"
        self.creds = generate(self.secrets, {"robot": [self.net.address("robot")],
                                             "laptop": [self.net.address("laptop")]}, ["operator", "robot"])
        self.robot_profile, self.laptop_profile = write_profiles(self.secrets, self.net.address("robot"))
        return self

    def start_robot(self, services: str = "router,sim,estimator,perception,controller") -> subprocess.Popen:
        self.robot = self._up("robot", self.robot_profile, ["--only", services, *self.robot_overrides])
        return self.robot

    def start_laptop(self) -> subprocess.Popen:
        self.laptop = self._up("laptop", self.laptop_profile, [
            "gateway.host=127.0.0.1", f"gateway.port={GATEWAY_PORT}", f"gateway.token={self.token}",
            f"gateway.record_dir={self.work / 'recordings'}", *self.laptop_overrides])
        return self.laptop

    def _up(self, host: str, profile: Path, args: list[str]) -> subprocess.Popen:
        logs = self.work / "logs" / host
        logs.mkdir(parents=True, exist_ok=True)
        console = open(logs / "console.log", "w")
        proc = self.spawn(host, ["-m", "deploy.cli", "up", "--profile", str(profile), "--log-dir", str(logs), *args],
                          stdout=console, stderr=subprocess.STDOUT)
        console.close()  # the child holds its own copy
        return proc

    # ------------------------------------------------------------------ processes in hosts
    def spawn(self, host: str, argv: list[str], **kwargs) -> subprocess.Popen:
        proc = self.net.popen(host, [sys.executable, *argv], **kwargs)
        self.procs.append(proc)
        return proc

    def zenoh(self, host: str):
        """The Zenoh settings a session on that host uses: a client of the host's own router, as the
        robot's services (user `robot`) or the laptop's (user `operator`) authenticate there."""
        profile = self.laptop_profile if host == "laptop" else self.robot_profile
        return load_settings(ServiceSettings, "operator" if host == "laptop" else "estimator", profile).zenoh

    def operator_link(self):
        """The laptop router's way to the robot (TLS, the operator's user and password) as a client's settings."""
        link = load_settings(ServiceSettings, "router", self.laptop_profile).zenoh
        return link.model_copy(update={"mode": "client", "listen": [], "dictionary_file": None})

    def probe(self, host: str, *extra: str) -> Probe:
        args = ["-m", "deploy.link_probe", self.zenoh(host).model_dump_json(), *extra]
        if host == "robot":  # on board, diagnostics cost the field link nothing and say why the robot stands
            args.append("--diagnostics")
        if host == "laptop":
            args += ["--gateway", f"http://127.0.0.1:{GATEWAY_PORT}", "--token", self.token]
        return Probe(self.spawn(host, args, stdout=subprocess.PIPE, text=True))

    def cli(self, host: str, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
        """A `wayfast` command on a host with that host's profile (the operator CLI on the laptop)."""
        profile = self.laptop_profile if host == "laptop" else self.robot_profile
        cmd = ["ip", "netns", "exec", self.net.ns(host), sys.executable, "-m", "deploy.cli", *args,
               "--profile", str(profile)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)

    def wait_for(self, probe: Probe, test, timeout: float, what: str) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            row = probe.latest()
            if row is not None and test(row):
                return row
            for proc, name in ((self.robot, "robot"), (self.laptop, "laptop")):
                if proc is not None and proc.poll() is not None:
                    raise RuntimeError(f"the {name} stack exited ({proc.returncode}); see {self.work / 'logs' / name}")
            time.sleep(0.1)
        raise TimeoutError(f"{what}: not within {timeout:.0f} s (last: {probe.latest()})\n{self.log_tails()}")

    def log_tails(self, lines: int = 6) -> str:
        """The last lines of every service's log: what a timeout's message needs to say why."""
        parts = []
        for log in sorted((self.work / "logs").rglob("*.log")):
            tail = log.read_text(errors="replace").splitlines()[-lines:]
            parts.append(f"--- {log.relative_to(self.work)}\n" + "\n".join(tail))
        return "\n".join(parts)

    # ------------------------------------------------------------------ teardown
    def stop(self, proc: subprocess.Popen, timeout: float = 15.0) -> Optional[int]:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return None

    def down(self) -> None:
        try:
            for proc in reversed(self.procs):
                self.stop(proc)
        finally:  # a second interrupt while the stacks stop must still take the namespaces down
            self.net.down()

    def __enter__(self) -> "FieldRig":
        return self.up()

    def __exit__(self, *exc) -> None:
        self.down()
