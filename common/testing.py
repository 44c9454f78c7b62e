"""Helpers for tests and benchmarks: free loopback ports and Zenoh settings that stay on loopback."""
from __future__ import annotations

import socket


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def listen_zenoh(port: int) -> dict:
    """Zenoh settings (as a dict for ServiceSettings(zenoh=...)) for the side that listens."""
    return {"mode": "peer", "listen": [endpoint(port)], "connect": [], "multicast_scouting": False}


def connect_zenoh(port: int) -> dict:
    return {"mode": "peer", "listen": [], "connect": [endpoint(port)], "multicast_scouting": False}


def wait_until(predicate, timeout: float = 5.0, period: float = 0.02) -> bool:
    """Poll `predicate` until it holds or `timeout` seconds pass; its last value."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())
