"""A field network on one machine: robot, laptop and stranger hosts as Linux network namespaces.

Each host is a namespace with one veth link into a `switch` namespace that bridges them, so
traffic between hosts crosses real links with their own addresses (and nothing reaches any
other network). The robot's link can be taken down (link loss) or rate-limited with tc tbf
(a constrained radio link), and its byte counters measure what crosses. Needs root
(iproute2), as in CI.
"""
from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    cmd = (["ip", "netns", "exec", ns] if ns else []) + list(args)
    return subprocess.run(cmd, check=check, capture_output=True, text=True)


@dataclass
class FieldNetwork:
    prefix: str = "wf"
    subnet: str = "10.213.0"
    hosts: dict[str, int] = field(default_factory=lambda: {"robot": 1, "laptop": 2, "stranger": 3})
    created: list[str] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def address(self, host: str) -> str:
        return f"{self.subnet}.{self.hosts[host]}"

    @property
    def switch(self) -> str:
        return f"{self.prefix}-switch"

    def _dev(self, host: str) -> str:
        return f"{self.prefix}{self.hosts[host]}"  # short: interface names are at most 15 characters

    def up(self) -> "FieldNetwork":
        if os.geteuid() != 0:
            raise PermissionError("network namespaces need root")
        self.down()
        for name in [self.switch, *(self.ns(h) for h in self.hosts)]:
            _ip("ip", "netns", "add", name)
            self.created.append(name)
            _ip("ip", "link", "set", "lo", "up", ns=name)
        _ip("ip", "link", "add", "br0", "type", "bridge", ns=self.switch)
        _ip("ip", "link", "set", "br0", "up", ns=self.switch)
        for host in self.hosts:
            dev, ns = self._dev(host), self.ns(host)
            _ip("ip", "link", "add", dev, "netns", ns, "type", "veth", "peer", "name", f"{dev}s", "netns", self.switch)
            _ip("ip", "link", "set", f"{dev}s", "master", "br0", ns=self.switch)
            _ip("ip", "link", "set", f"{dev}s", "up", ns=self.switch)
            _ip("ip", "addr", "add", f"{self.address(host)}/24", "dev", dev, ns=ns)
            _ip("ip", "link", "set", dev, "up", ns=ns)
        return self

    def down(self) -> None:
        names = {self.switch, *(self.ns(h) for h in self.hosts)}
        existing = _ip("ip", "netns", "list", check=False).stdout.split()
        for name in names:
            if name in existing:
                _ip("ip", "netns", "pids", name, check=False)
                for pid in _ip("ip", "netns", "pids", name, check=False).stdout.split():
                    subprocess.run(["kill", "-9", pid], check=False)
                _ip("ip", "netns", "del", name, check=False)
        self.created.clear()

    def link(self, host: str, up: bool) -> None:
        """Take a host's link to the switch down (radio loss) or back up."""
        _ip("ip", "link", "set", f"{self._dev(host)}s", "up" if up else "down", ns=self.switch)

    def cap(self, host: str, rate: str | None, burst: str = "32kbit", latency: str = "400ms") -> None:
        """Limit what the host sends and receives on its link (tc tbf both ways); None removes the cap."""
        for ns, dev in ((self.ns(host), self._dev(host)), (self.switch, f"{self._dev(host)}s")):
            _ip("tc", "qdisc", "del", "dev", dev, "root", ns=ns, check=False)
            if rate:
                _ip("tc", "qdisc", "add", "dev", dev, "root", "tbf", "rate", rate, "burst", burst, "latency", latency, ns=ns)

    def bytes(self, host: str) -> tuple[int, int]:
        """(received, transmitted) bytes on the host's link since it was created."""
        base = Path("/sys/class/net") / self._dev(host) / "statistics"
        out = _ip("cat", str(base / "rx_bytes"), str(base / "tx_bytes"), ns=self.ns(host)).stdout.split()
        return int(out[0]), int(out[1])

    def popen(self, host: str, argv: list[str], **kwargs) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.ns(host), *argv], **kwargs)

    def __enter__(self):
        return self.up()

    def __exit__(self, *exc):
        self.down()
