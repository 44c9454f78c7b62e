"""End to end in the simulation: the whole stack as processes, the gateway and recorder in this one.

Started as `python -m services.<name> --profile sim zenoh.connect=[...]` around a router on a
free port, like `wayfast up` does.
"""
import importlib.util
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.codec import decode
from common.config import ServiceSettings
from common.messages import Diagnostics
from common.session import open_session
from common.testing import connect_zenoh, endpoint, free_port
from gateway_helpers import TOKEN, running_gateway, wait_until

REPO = Path(__file__).resolve().parents[2]
STACK = ["sim", "estimator", "perception", "controller"]
# Small enough for a shared CPU; the stack's behaviour, not its speed, is under test.
LIGHT = {"controller": ["samples=256", "device=cpu", "cpu_threads=1"], "perception": ["device=cpu", "torch_threads=1"]}

pytestmark = pytest.mark.slow


def missing_services():
    return [s for s in STACK if importlib.util.find_spec(f"services.{s}.__main__") is None]


class Stack:
    def __init__(self, tmp_path: Path, port: int, services: list[str]):
        self.port, self.logs, self.procs, self.services = port, tmp_path / "logs", {}, services
        self.logs.mkdir(exist_ok=True)

    def start(self, name: str, module: str, *overrides: str) -> None:
        log = open(self.logs / f"{name}.log", "w")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1"}
        self.procs[name] = (subprocess.Popen([sys.executable, "-m", module, "--profile", "sim", *overrides],
                                             cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env,
                                             start_new_session=True), log)

    def up(self) -> None:
        self.start("router", "deploy.router", f"zenoh.listen=[{endpoint(self.port)}]")
        time.sleep(0.5)
        for s in self.services:
            self.start(s, f"services.{s}", f"zenoh.connect=[{endpoint(self.port)}]", *LIGHT.get(s, []))

    def check_alive(self) -> None:
        dead = {n: p.returncode for n, (p, _) in self.procs.items() if p.poll() is not None}
        assert not dead, f"services exited: {dead}; logs: {self.tails()}"

    def tails(self) -> str:
        return "\n".join(f"--- {f.name}\n" + "".join(f.read_text().splitlines(True)[-15:]) for f in self.logs.glob("*.log"))

    def down(self) -> None:
        for proc, _ in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 8
        for proc, log in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            log.close()


def run_stack(tmp_path, services):
    s = Stack(tmp_path, free_port(), services)
    s.up()
    return s


@pytest.fixture
def stack(tmp_path):
    """The whole stack: sim, estimator, perception and controller."""
    missing = missing_services()
    if missing:
        pytest.skip(f"services not written yet: {missing}")
    s = run_stack(tmp_path, STACK)
    try:
        yield s
    finally:
        s.down()


@pytest.fixture
def recorded_stack(tmp_path):
    """What a recording needs: the sim and the estimator; perception and controller when they exist."""
    missing = missing_services()
    if {"sim", "estimator"} & set(missing):
        pytest.skip(f"services not written yet: {missing}")
    s = run_stack(tmp_path, [n for n in STACK if n not in missing])
    try:
        yield s
    finally:
        s.down()


def mosaic_seen(mosaic, x: float, y: float):
    """Whether the ground mosaic has seen the cell at (x, y): True, False, or None beside a seen cell's edge."""
    from common.messages import OperatorMap

    n, res = mosaic.tile, mosaic.resolution
    col, row = round(x / res), round(y / res)
    around = set()
    for c in (col - 1, col, col + 1):
        for r in (row - 1, row, row + 1):
            tile = mosaic.tiles.get((c // n, r // n))
            around.add(tile is not None and tile[r - (r // n) * n, c - (c // n) * n] != OperatorMap.UNSEEN)
    return around.pop() if len(around) == 1 else None


def wait_alive(gw, services, timeout):
    return wait_until(lambda: all(any(h["service"] == s and h["alive"] for h in gw.health()) for s in services),
                      timeout=timeout, period=0.2)


def test_page_shows_the_robot_moving_to_a_clicked_goal(stack, tmp_path):
    from deploy.ui_shots import CHROMIUM, CHROMIUM_ARGS
    from playwright.sync_api import sync_playwright

    with running_gateway(connect_zenoh(stack.port), tmp_path, clock="sim", offline_after_s=3.0) as gw:
        assert wait_alive(gw, STACK, 90), stack.tails()
        assert wait_until(lambda: gw.state.get() is not None, timeout=60, period=0.2), f"no state\n{stack.tails()}"
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page(viewport={"width": 1300, "height": 900})
                assert page.goto(f"http://127.0.0.1:{gw.port}/").status == 401
                assert page.goto(f"http://127.0.0.1:{gw.port}/?token={TOKEN}").status == 200
                page.wait_for_selector("#robot-online:text('robot online')", timeout=30_000)
                # the controller's latch, known before anyone pressed anything (a cold start: the controller
                # may still be loading when the robot's state is already online)
                page.wait_for_selector("#estop-state:text('e-stop released')", timeout=30_000)
                # The controller has seen the ground ahead (its first operator/map), as an operator would wait
                # for: on a loaded machine perception's first maps can come after a goal sent at once.
                page.wait_for_function("window.wayfast.tiles.size > 0", timeout=60_000)
                start = page.evaluate("({...window.wayfast.marker})")
                # A goal 3 m ahead of the robot, clicked on the top-down view.
                px, py = page.evaluate(
                    """() => { const s = window.wayfast.state, m = document.getElementById('map'), r = m.getBoundingClientRect();
                               const [cx, cy] = window.wayfast.worldToCanvas(s.x + 3 * Math.cos(s.yaw), s.y + 3 * Math.sin(s.yaw));
                               return [cx * r.width / m.width, cy * r.height / m.height]; }""")
                page.locator("#map").click(position={"x": px, "y": py})
                page.wait_for_selector("#goal-status[data-status=active]", timeout=30_000)
                moved = (f"Math.hypot(window.wayfast.state.x - {start['x']}, window.wayfast.state.y - {start['y']}) > 0.5")
                page.wait_for_function(moved, timeout=90_000)
                page.wait_for_selector("#goal-status[data-status=reached]", timeout=120_000)
                page.screenshot(path=str(tmp_path / "sim_operator.png"))

                # The ground the controller saw lies under the path it drove, and the page draws it there:
                # where the gateway's mosaic (what the page was sent) has seen cells, the canvas shows ground,
                # not the hatching of unseen ground; where it has none, the hatching. Judged away from a
                # seen cell's edge; how much of the path perception saw depends on how loaded the machine is.
                trail = page.evaluate("window.wayfast.trailPoints()")
                assert len(trail) > 10, trail
                for box in ("#show-trail", "#show-rollouts", "#show-route"):
                    page.uncheck(box)
                page.evaluate("window.wayfast.fitAll()")
                page.evaluate("new Promise(done => requestAnimationFrame(() => requestAnimationFrame(done)))")
                # Most of a 7x7-pixel box round each point: a grid line or the edge of a cell is not the verdict.
                drawn = page.evaluate("""(pts) => { const c = document.getElementById('map').getContext('2d');
                    const unseen = (d, i) => window.wayfast.unseenRgb.some((u) => Math.abs(d[i] - u[0])
                                                 + Math.abs(d[i + 1] - u[1]) + Math.abs(d[i + 2] - u[2]) <= 12);
                    return pts.map(([x, y]) => { const [px, py] = window.wayfast.worldToCanvas(x, y);
                      const d = c.getImageData(Math.round(px) - 3, Math.round(py) - 3, 7, 7).data;
                      let ground = 0;
                      for (let i = 0; i < d.length; i += 4) ground += unseen(d, i) ? 0 : 1;
                      return ground > 49 / 2; }); }""", trail)
                end = trail[-1]
                seen = [None if math.hypot(x - end[0], y - end[1]) < 0.6 else mosaic_seen(gw.mosaic, x, y)
                        for x, y, _ in trail]  # the robot and the goal's marker stand at the end
                judged = [(d, s) for d, s in zip(drawn, seen) if s is not None]
                # Cells seen under the path, so the comparison below is not only of hatching. How many depends
                # on perception's rate on a loaded machine and the start lies behind the camera: a CI run with
                # 2 cores saw 8 of 25 points.
                assert sum(s for _, s in judged) >= 5, (seen, drawn)
                assert all(d == s for d, s in judged), list(zip(seen, drawn))
                # A reload shows the same trail (the robot stands at its goal).
                page.reload()
                page.wait_for_function(f"window.wayfast.trailPoints().length >= {len(trail)}", timeout=10_000)
                again = page.evaluate("window.wayfast.trailPoints()")
                assert again[:len(trail)] == trail
            finally:
                browser.close()
        stack.check_alive()


def test_recording_30s_matches_the_publishers_diagnostics(recorded_stack, tmp_path):
    from services.gateway.mcap_log import read_messages
    from services.gateway.recorder import Recorder
    from services.gateway import operator
    from common.messages import GoalRequest

    stack = recorded_stack
    path = tmp_path / "sim30.mcap"
    session = open_session(ServiceSettings(zenoh=connect_zenoh(stack.port)).zenoh)
    try:
        with running_gateway(connect_zenoh(stack.port), tmp_path, clock="sim") as gw:
            assert wait_alive(gw, stack.services, 90), stack.tails()
            assert wait_until(lambda: gw.state.get() is not None, timeout=60, period=0.2), stack.tails()
            if "controller" in stack.services:  # a moving robot
                s = gw.state.get().pose
                operator.goal(session, "wf1", GoalRequest(action="set", x=s.x + 4.0, y=s.y, client="test"), timeout=10)
        recorder = Recorder(session, "wf1", str(path), chunk_size=256 * 1024)
        time.sleep(30.0)
        recorder.close()
        stack.check_alive()
    finally:
        session.close()

    by_key: dict[str, list] = {}
    for r in read_messages(path):
        by_key.setdefault(r.key, []).append(r)
    assert not any("/truth/" in k for k in by_key)
    diags: dict[str, list[tuple[int, Diagnostics]]] = {}
    for key, recs in by_key.items():
        if "/diagnostics/" in key:
            for r in recs:
                d = decode(r.payload, Diagnostics, r.encoding)
                diags.setdefault(d.service, []).append((r.log_time_ns, d))

    rows, checked = [], 0
    # Published with CongestionControl.DROP (a newer one supersedes them): plan, maps, operator view, and the
    # sim's clock, which never stalls physics (services/sim/node.py); on two loaded cores one clock in a few
    # hundred was dropped before the recorder saw it (clean-clone runs of 8aa03c0 and 9bba1a0).
    DROPPED_WHEN_CONGESTED = {"plan", "traversability", "operator/image", "clock"}
    for service, snaps in diags.items():
        for rate_name in sorted({k for _, d in snaps for k in d.rates_hz if k.startswith("pub/")}):
            relative = rate_name[len("pub/"):]
            if relative.startswith("diagnostics/") or relative.startswith("truth/"):
                continue
            key = f"wayfast/wf1/{relative}"
            # Each snapshot's rate covers the time since the one before it.
            expected = sum(d.rates_hz.get(rate_name, 0.0) * (t - t_prev) / 1e9
                           for (t_prev, _), (t, d) in zip(snaps, snaps[1:]))
            window = [r for r in by_key.get(key, []) if snaps[0][0] < r.log_time_ns <= snaps[-1][0]]
            seqs = [r.sequence for r in by_key.get(key, [])]
            rows.append((key, len(window), expected, len(seqs), seqs[-1] - seqs[0] + 1 if seqs else 0))
            if relative in DROPPED_WHEN_CONGESTED:  # the network may drop these before any recorder sees them
                assert 0.8 * expected - 3.0 <= len(window) <= expected + 3.0, rows[-1]
            else:
                assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{key}: the recorder lost messages"
                assert abs(len(window) - expected) <= max(3.0, 0.03 * expected), rows[-1]
            checked += 1
    print("\nkey, recorded in diagnostics window, from diagnostics, recorded total, publisher seq span")
    for row in rows:
        print(*row)
    assert checked >= 5, rows  # the sim's clock and sensors, the estimator's state, (perception's map, the controller's cmd_vel and plan)
