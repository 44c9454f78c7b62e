"""`wayfast up` supervises real service processes: start, restart after a kill, pause, clean stop."""
import io
import json
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from common.testing import free_port
from deploy.launcher import Launcher


def _profile(tmp_path, port, services):
    path = tmp_path / "test.yaml"
    path.write_text(
        f"robot: lt\nzenoh: {{connect: ['tcp/127.0.0.1:{port}']}}\nservices: {services}\n"
        f"router:\n  zenoh: {{mode: router, listen: ['tcp/127.0.0.1:{port}'], connect: []}}\n"
    )
    return path


def _children(proc):
    return [p for p in psutil.Process(proc.pid).children(recursive=True)]


def _wait(cond, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.1)
    return None


def test_up_restarts_a_killed_service_and_stops_everything(tmp_path):
    port = free_port()
    profile = _profile(tmp_path, port, "[router]")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    up = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", "--profile", str(profile),
                           "--log-dir", str(tmp_path / "logs")],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        kids = _wait(lambda: [p for p in _children(up) if "deploy.router" in " ".join(p.cmdline())], 30)
        assert kids and len(kids) == 1
        time.sleep(1.0)
        status = subprocess.run([sys.executable, "-m", "deploy.cli", "status", "--profile", str(profile),
                                 "--wait", "1.5", "--json", str(tmp_path / "s.json")],
                                capture_output=True, text=True, timeout=60)
        report = json.loads((tmp_path / "s.json").read_text())
        assert report["router"]["up"] and report["router"]["status"] == "ok", status.stdout + status.stderr
        victim = kids[0]
        victim.send_signal(signal.SIGSEGV)  # as a C library's fault would: its threads' stacks are logged
        restarted = _wait(lambda: [p for p in _children(up) if p.pid not in {k.pid for k in kids}
                                   and "deploy.router" in " ".join(p.cmdline())], 30)
        assert restarted, "the killed service was not restarted"
        everything = _children(up)
        started = time.monotonic()
        up.send_signal(signal.SIGINT)
        up.wait(timeout=10)
        assert time.monotonic() - started < 5.0
        time.sleep(0.2)
        assert not [p for p in everything if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
        out = up.stdout.read()
        assert "restarting in" in out and "[    router]" in out
        log = (tmp_path / "logs" / "router.log").read_text()
        assert "Fatal Python error: Segmentation fault" in log and "most recent call first" in log, log[-2000:]
    finally:
        if up.poll() is None:
            up.kill()
        for p in psutil.Process().children(recursive=True):
            p.kill()


def test_services_stop_when_the_launcher_is_killed(tmp_path):
    port = free_port()
    profile = _profile(tmp_path, port, "[router]")
    up = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", "--profile", str(profile),
                           "--log-dir", str(tmp_path / "logs")], stdout=subprocess.DEVNULL)
    try:
        kids = _wait(lambda: _children(up), 30)
        assert kids
        time.sleep(1.0)
        up.kill()  # no chance to clean up: the services must notice on their own
        up.wait()
        gone = _wait(lambda: all(not p.is_running() or p.status() == psutil.STATUS_ZOMBIE for p in kids), 10)
        assert gone, "a service outlived its killed launcher"
    finally:
        for p in kids or []:
            if p.is_running():
                p.kill()


def test_a_paused_service_stays_down_until_resumed(tmp_path):
    launcher = Launcher(str(_profile(tmp_path, free_port(), "[router]")), log_dir=tmp_path / "logs",
                        console=io.StringIO())
    launcher.start()
    try:
        router = launcher.children[0]
        first = psutil.Process(router.proc.pid)
        launcher.pause("router")
        assert not first.is_running()
        launcher.poll()  # a service that died is restarted here; a paused one is not
        assert router.proc is None
        assert launcher.resume("router") and not launcher.resume("router")
        assert router.proc.pid != first.pid and router.proc.poll() is None and router.restarts == 0
    finally:
        launcher.stop()
    assert router.proc is None


def test_a_child_runs_within_its_cpu_budget(tmp_path):
    core, nice = max(os.sched_getaffinity(0)), os.getpriority(os.PRIO_PROCESS, 0) + 2
    profile = _profile(tmp_path, free_port(), "[router]")
    profile.write_text(profile.read_text() + f"  cpu: {{threads: 1, cores: [{len(os.sched_getaffinity(0)) - 1}]}}\n")
    launcher = Launcher(str(profile), overrides=[f"router.cpu.nice={nice}"], log_dir=tmp_path / "logs",
                        console=io.StringIO())
    launcher.start()
    try:
        child = psutil.Process(launcher.children[0].proc.pid)
        assert child.cpu_affinity() == [core] and child.nice() == nice
        assert child.environ()["OMP_NUM_THREADS"] == "1" and child.environ()["OPENBLAS_NUM_THREADS"] == "1"
    finally:
        launcher.stop()


def test_status_reports_down_services(tmp_path):
    port = free_port()
    profile = _profile(tmp_path, port, "[router, estimator]")
    router = subprocess.Popen([sys.executable, "-m", "deploy.router", "--profile", str(profile)])
    try:
        time.sleep(1.5)
        out = subprocess.run([sys.executable, "-m", "deploy.cli", "status", "--profile", str(profile),
                              "--wait", "1.5"], capture_output=True, text=True, timeout=60)
        lines = {l.split()[0]: l for l in out.stdout.splitlines()[1:] if l.strip()}
        assert " up " in lines["router"] and "DOWN" in lines["estimator"], out.stdout + out.stderr
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=10)
    assert router.returncode == 0


def test_unknown_profile_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "up", "--profile", "nope"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode != 0 and "profile 'nope' not found" in out.stderr


def test_each_run_starts_with_an_empty_run_folder_its_services_are_told_of(tmp_path):
    """$WAYFAST_RUN_DIR outlives a service's restarts (the controller keeps its e-stop latch there) but not
    the run: what a run before left there (an e-stop engaged at a demo last week) is gone."""
    profile = _profile(tmp_path, free_port(), "[router]")
    left = tmp_path / "logs" / "run" / "controller-estop.json"
    left.parent.mkdir(parents=True)
    left.write_text('{"engaged": true}')
    launcher = Launcher(str(profile), log_dir=tmp_path / "logs", console=io.StringIO())
    launcher.start()
    try:
        assert not left.exists() and left.parent.is_dir()
        child = launcher.children[0]
        assert psutil.Process(child.proc.pid).environ()["WAYFAST_RUN_DIR"] == str(left.parent.resolve())
    finally:
        launcher.stop()
