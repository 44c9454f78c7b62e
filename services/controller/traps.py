"""`wayfast bench traps`: the optimizer and navigator (no Zenoh) in closed loop on synthetic grid worlds
built round the local minima where MPPI stands still, against the same worlds with the controller as
it was before it knew them (`BASELINE`), measured in the same run; `--ablate` adds today's
controller less one of its escapes at a time.

Situations (each seeded, `WORLDS_PER_SITUATION` of each):
  ridge            a strip of low-traction ground (mu, nu ~0.3) across the whole way to the goal
  obstacle_start   a start 0.6 m from obstacle cells of a coarse (0.5 m) grid, the goal past them
  slow_goal        a goal in a patch of slow ground (mu ~0.25)
  dead_end         a pocket of obstacles open toward the robot, the goal behind it
  low_nu_turn      a corridor's closed end ahead, the goal behind, nu ~0.3: turn in place, slowly
  deep_snow        a patch of deep snow under a crust on the line to the goal, which the map reads as
                   firm (mu 0.9): driving on in it, the robot sinks until it is entrapped (`Sinkage`)

The robot is common.robot_model's step with the world's mu and nu at its position; its map is the
whole world (perfect perception), given as a numpy grid through `GridMuMap.from_array`. A mission
succeeds when the goal is reached within `MISSION_S` without the robot's centre entering an obstacle
cell. A stall is `STALL_WINDOW_S` without `STALL_DISTANCE` of net motion or `STALL_YAW` of net turn,
short of the goal; it is reported when the navigator said so (a plan `stalled`, a `stalled` or
`entrapped` status) during it, silent otherwise.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from common.messages import GoalRequest, Pose3, State
from common.robot_model import step_numpy
from services.controller.behaviour import Navigator
from services.controller.maps import GridMuMap
from services.controller.optimizer import MppiOptimizer
from services.controller.settings import ControllerSettings

WORLDS_PER_SITUATION = 4
MISSION_S = 60.0
STALL_WINDOW_S = 5.0
STALL_DISTANCE = 0.2  # m
STALL_YAW = 0.3  # rad
OBSTACLE_MU = 0.0
SUBSTEPS = 5

# The controller before it knew these traps: no cost to go, no stall judge, nu one number per call,
# no back-out from entrapment.
BASELINE = dict(q_cost_to_go=0.0, stall_window_s=0.0, map_nu=False, backout_tries=0)
# `--ablate`: today's controller less one of them at a time.
ABLATIONS = {f"without {name}": {name: BASELINE[name]} for name in BASELINE}


@dataclass
class World:
    situation: str
    seed: int
    mu: np.ndarray  # [rows, cols], row along +y, col along +x
    nu: Optional[np.ndarray]
    origin: tuple[float, float]  # world (x, y) of cell (0, 0)'s centre
    resolution: float
    start: tuple[float, float, float]
    goal: tuple[float, float]
    tolerance: float = 0.3
    deep: Optional[np.ndarray] = None  # cells of deep snow, where the robot sinks (`Sinkage`); mu is the crust's

    def cell(self, x: float, y: float) -> tuple[int, int]:
        col = int(round((x - self.origin[0]) / self.resolution))
        row = int(round((y - self.origin[1]) / self.resolution))
        return min(max(row, 0), self.mu.shape[0] - 1), min(max(col, 0), self.mu.shape[1] - 1)

    def at(self, x: float, y: float) -> tuple[float, float]:
        r, c = self.cell(x, y)
        return float(self.mu[r, c]), float(1.0 if self.nu is None else self.nu[r, c])


class Sinkage:
    """The harness's stand-in for slip-sinkage (the sim's terramechanics is where the physics lives):
    driven forward in deep cells the wheels dig in, sinkage z (a fraction of the ground clearance)
    grows at SINK_RATE per second, and traction falls to mu (1 - z), 0 once the chassis bears (z = 1).
    Reversing runs in the robot's own ruts: the ground's mu. Out of deep cells z is 0 again."""

    SINK_RATE = 0.5  # of the clearance per second driven forward

    def __init__(self, world: World):
        self.world, self.z = world, 0.0

    def traction(self, x: float, y: float, v: float, dt: float) -> tuple[float, float]:
        """(mu, nu) the robot drives at from (x, y) under command v for dt, sinking as it does."""
        mu, nu = self.world.at(x, y)
        if self.world.deep is None or not self.world.deep[self.world.cell(x, y)]:
            self.z = 0.0
            return mu, nu
        if v <= 0:
            return mu, nu
        self.z = min(1.0, self.z + self.SINK_RATE * dt)
        return mu * (1.0 - self.z), nu * (1.0 - self.z)


def _grid(x0: float, y0: float, x1: float, y1: float, resolution: float):
    """An empty world (mu 1) over [x0, x1] x [y0, y1] and its cell centres' coordinates."""
    cols, rows = int(round((x1 - x0) / resolution)) + 1, int(round((y1 - y0) / resolution)) + 1
    xs, ys = np.meshgrid(x0 + resolution * np.arange(cols), y0 + resolution * np.arange(rows))
    return np.ones((rows, cols), np.float32), xs, ys


def ridge(rng: np.random.Generator, seed: int) -> World:
    """The robot stands at the edge of the ridge, facing along it: it must turn on nu ~0.3 ground, then cross
    ground whose mu varies cell by cell about 0.3, some of it below clearance_mu (deep snow, mud)."""
    mu, xs, ys = _grid(-12.0, -12.0, 16.0, 12.0, 0.5)
    width = rng.uniform(2.0, 3.0)
    across = (xs >= -0.25) & (xs <= width)
    mu[across] = rng.uniform(0.12, 0.45, size=int(across.sum()))
    nu = np.ones_like(mu)
    nu[across] = rng.uniform(0.25, 0.35)
    goal = (width + rng.uniform(2.0, 4.0), rng.uniform(-2.0, 2.0))
    yaw = rng.choice([-1.0, 1.0]) * math.pi / 2 + rng.uniform(-0.2, 0.2)
    return World("ridge", seed, mu, nu, (-12.0, -12.0), 0.5, (0.0, 0.0, yaw), goal)


def obstacle_start(rng: np.random.Generator, seed: int) -> World:
    """A start between obstacle cells 0.6 m to either side (centre to centre, a 0.5 m grid), the goal past
    the passage's bend: bilinear lookup spreads each obstacle cell over its neighbours."""
    y0 = 0.6 - 0.5 * 24  # rows of cell centres 0.6 m either side of the start
    mu, xs, ys = _grid(-6.0, y0, 20.0, y0 + 24.0, 0.5)
    length = rng.uniform(2.0, 4.0)
    side = rng.choice([-1.0, 1.0])
    walls = (np.abs(np.abs(ys) - 1.1) <= 0.51) & (xs >= -3.0) & (xs <= length)
    mu[walls] = OBSTACLE_MU
    mu[(np.abs(ys) <= 1.61) & (xs >= -3.6) & (xs <= -2.9)] = OBSTACLE_MU  # closed behind the start
    goal = (length + rng.uniform(1.5, 3.0), side * rng.uniform(2.0, 4.0))
    return World("obstacle_start", seed, mu, None, (-6.0, y0), 0.5, (0.0, 0.0, rng.uniform(-0.1, 0.1)), goal)


def slow_goal(rng: np.random.Generator, seed: int) -> World:
    mu, xs, ys = _grid(-6.0, -12.0, 20.0, 12.0, 0.5)
    goal = (rng.uniform(6.0, 8.0), rng.uniform(-2.0, 2.0))
    patch = np.hypot(xs - goal[0], ys - goal[1]) <= rng.uniform(2.0, 3.0)
    mu[patch] = rng.uniform(0.22, 0.3)
    nu = np.ones_like(mu)
    nu[patch] = rng.uniform(0.3, 0.5)
    return World("slow_goal", seed, mu, nu, (-6.0, -12.0), 0.5, (0.0, 0.0, rng.uniform(-0.3, 0.3)), goal)


def dead_end(rng: np.random.Generator, seed: int) -> World:
    mu, xs, ys = _grid(-8.0, -14.0, 22.0, 14.0, 0.25)
    back, half = rng.uniform(4.0, 5.0), rng.uniform(2.0, 3.0)
    wall = ((xs >= back) & (xs <= back + 1.0) & (np.abs(ys) <= half + 1.0)) | (
        (xs >= 1.5) & (xs <= back + 1.0) & (np.abs(ys) >= half) & (np.abs(ys) <= half + 1.0))
    mu[wall] = OBSTACLE_MU
    goal = (back + rng.uniform(3.0, 4.0), rng.uniform(-1.0, 1.0))
    return World("dead_end", seed, mu, None, (-8.0, -14.0), 0.25, (0.0, 0.0, rng.uniform(-0.2, 0.2)), goal)


def low_nu_turn(rng: np.random.Generator, seed: int) -> World:
    mu, xs, ys = _grid(-14.0, -10.0, 10.0, 10.0, 0.25)
    half = rng.uniform(1.0, 1.3)  # a corridor along x, closed just ahead of the robot
    end = rng.uniform(1.2, 1.8)
    corridor_wall = ((np.abs(ys) >= half) & (np.abs(ys) <= half + 1.0) & (xs >= -4.0) & (xs <= end + 1.0)) | (
        (xs >= end) & (xs <= end + 1.0) & (np.abs(ys) <= half + 1.0))
    mu[corridor_wall] = OBSTACLE_MU
    nu = np.full_like(mu, rng.uniform(0.25, 0.35))
    goal = (-rng.uniform(5.0, 7.0), rng.uniform(-1.0, 1.0))
    return World("low_nu_turn", seed, mu, nu, (-14.0, -10.0), 0.25, (0.0, 0.0, rng.uniform(-0.3, 0.3)), goal)


def deep_snow(rng: np.random.Generator, seed: int) -> World:
    mu, xs, ys = _grid(-6.0, -12.0, 20.0, 12.0, 0.25)
    centre = (rng.uniform(4.0, 5.0), rng.uniform(-0.3, 0.3))
    deep = np.hypot(xs - centre[0], ys - centre[1]) <= rng.uniform(0.9, 1.1)
    mu[deep] = 0.9
    goal = (centre[0] + rng.uniform(5.0, 7.0), rng.uniform(-1.0, 1.0))
    return World("deep_snow", seed, mu, None, (-6.0, -12.0), 0.25, (0.0, 0.0, rng.uniform(-0.1, 0.1)), goal,
                 deep=deep)


SITUATIONS: dict[str, Callable[[np.random.Generator, int], World]] = {
    f.__name__: f for f in (ridge, obstacle_start, slow_goal, dead_end, low_nu_turn, deep_snow)}


def suite(worlds_per_situation: int = WORLDS_PER_SITUATION, seed: int = 0) -> list[World]:
    worlds = []
    for i, make in enumerate(SITUATIONS.values()):
        for j in range(worlds_per_situation):
            s = seed + 1000 * i + j
            worlds.append(make(np.random.default_rng(s), s))
    return worlds


@dataclass
class Mission:
    situation: str
    seed: int
    reached: bool
    collided: bool
    seconds: float
    final_distance: float
    status: str
    detail: str
    stalls_reported: int
    stalls_silent: int
    backouts: int  # out of entrapment
    ms_per_step: list
    path: np.ndarray  # [N, 3] the robot's poses, one per control period


def _state(pose, world: World, stamp: float, traction: Optional[tuple[float, float]] = None) -> State:
    """The estimate a perfect estimator would give: the traction the robot last drove at."""
    mu, nu = traction or world.at(pose[0], pose[1])
    s = State(pose=Pose3(x=float(pose[0]), y=float(pose[1]), yaw=float(pose[2])), mu=max(mu, 0.0), nu=nu,
              covariance=np.eye(6))
    s.header.stamp = stamp
    return s


def run_mission(world: World, settings: ControllerSettings, seconds: float = MISSION_S) -> Mission:
    """One mission in closed loop; the navigator as the node drives it, at the control rate."""
    optimizer = MppiOptimizer(settings, "cpu")
    nav = Navigator(settings, optimizer)
    nu = world.nu if settings.map_nu else None
    mu_map = optimizer.prepare_map(GridMuMap.from_array(world.mu, world.origin, world.resolution, nu=nu))
    pose = np.array(world.start, float)
    reply = nav.request(GoalRequest(action="set", x=world.goal[0], y=world.goal[1], tolerance=world.tolerance),
                        _state(pose, world, 0.0))
    if not reply.accepted:
        raise ValueError(f"{world.situation} {world.seed}: goal refused: {reply.reason}")
    period = 1.0 / settings.control_rate_hz
    poses, said_stalled, ms = [pose.copy()], [], []
    reported = silent = 0
    window = int(round(STALL_WINDOW_S / period))
    collided, k = False, 0
    sinkage, traction = Sinkage(world), None
    for k in range(int(seconds / period)):
        now = k * period
        t0 = time.perf_counter()
        d = nav.tick(now, _state(pose, world, now, traction), 0.0, mu_map, 0.0, False)
        ms.append(1e3 * (time.perf_counter() - t0))
        said_stalled.append(bool(d.plan is not None and getattr(d.plan, "stalled", None))
                            or "stalled" in nav.detail or "entrapped" in nav.detail)
        if nav.status != "active":
            break
        for _ in range(SUBSTEPS):
            traction = sinkage.traction(pose[0], pose[1], d.v, period / SUBSTEPS)
            pose = step_numpy(pose, np.array([d.v, d.omega]), *traction, period / SUBSTEPS)
        poses.append(pose.copy())
        if world.at(pose[0], pose[1])[0] <= OBSTACLE_MU:
            collided = True
            break
        if len(poses) > window and k % window == 0:  # one verdict per window, so a long stall counts each window
            a, b = poses[-window - 1], poses[-1]
            still = math.hypot(b[0] - a[0], b[1] - a[1]) < STALL_DISTANCE and abs(
                math.remainder(b[2] - a[2], math.tau)) < STALL_YAW
            if still:
                if any(said_stalled[-window:]):
                    reported += 1
                else:
                    silent += 1
    end = poses[-1]
    return Mission(world.situation, world.seed, nav.status == "reached" and not collided, collided,
                   (k + 1) * period, math.hypot(world.goal[0] - end[0], world.goal[1] - end[1]), nav.status,
                   nav.detail, reported, silent, nav.backouts, ms, np.array(poses))


def _summary(missions: list[Mission]) -> dict:
    return {
        "success_rate": sum(m.reached for m in missions) / len(missions),
        "stalls_reported": sum(m.stalls_reported for m in missions),
        "stalls_silent": sum(m.stalls_silent for m in missions),
        "ms_per_step_p50": float(np.median(np.concatenate([m.ms_per_step for m in missions]))),
        "by_situation": {name: sum(m.reached for m in missions if m.situation == name)
                         / max(1, sum(m.situation == name for m in missions)) for name in SITUATIONS},
    }


def plot(worlds: list[World], results: dict[str, list[Mission]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_row = max(1, len(worlds) // len(SITUATIONS))
    rows = math.ceil(len(worlds) / per_row)
    fig, axes = plt.subplots(rows, per_row, figsize=(3.2 * per_row, 3.0 * rows), squeeze=False)
    colours = {"wayfast": "tab:blue", "baseline": "tab:red"}
    for i, world in enumerate(worlds):
        ax = axes[i // per_row][i % per_row]
        h, w = world.mu.shape
        r = world.resolution
        extent = (world.origin[0] - r / 2, world.origin[0] + (w - 0.5) * r,
                  world.origin[1] - r / 2, world.origin[1] + (h - 0.5) * r)
        ax.imshow(world.mu, origin="lower", extent=extent, cmap="viridis", vmin=0, vmax=1)
        if world.deep is not None:
            ax.contourf(world.deep.astype(float), levels=[0.5, 1.5], origin="lower", extent=extent, colors="none",
                        hatches=["////"])
        for name, missions in results.items():
            m = missions[i]
            ax.plot(m.path[:, 0], m.path[:, 1], color=colours.get(name, "k"), lw=1.2,
                    label=f"{name}: {'reached' if m.reached else m.status}")
        ax.plot(*world.start[:2], "wo", ms=4)
        ax.add_patch(plt.Circle(world.goal, world.tolerance, color="w", fill=False))
        xs = np.concatenate([[world.start[0], world.goal[0]], *[ms[i].path[:, 0] for ms in results.values()]])
        ys = np.concatenate([[world.start[1], world.goal[1]], *[ms[i].path[:, 1] for ms in results.values()]])
        ax.set_xlim(xs.min() - 3, xs.max() + 3)
        ax.set_ylim(ys.min() - 3, ys.max() + 3)
        ax.set_title(f"{world.situation} {world.seed}", fontsize=8)
        ax.legend(fontsize=6, loc="lower left")
        ax.tick_params(labelsize=6)
    for j in range(len(worlds), rows * per_row):
        axes[j // per_row][j % per_row].axis("off")
    fig.suptitle("bench traps: mu (0 dark, 1 yellow; hatched: deep snow), the robot's path, the goal's radius",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(json_path: Optional[str] = None, worlds_per_situation: int = WORLDS_PER_SITUATION, samples: int = 2048,
        threads: int = 1, png_path: Optional[str] = None, ablate: bool = False) -> dict:
    worlds = suite(worlds_per_situation)
    variants = {"wayfast": {}, "baseline": BASELINE, **(ABLATIONS if ablate else {})}
    configs = {name: ControllerSettings(samples=samples, device="cpu", threads=threads, **changes)
               for name, changes in variants.items()}
    results: dict[str, list[Mission]] = {}
    for name, settings in configs.items():
        results[name] = []
        for i, world in enumerate(worlds):
            m = run_mission(world, settings)
            results[name].append(m)
            print(f"[{name} {i + 1}/{len(worlds)}] {world.situation} seed {world.seed}: "
                  f"{'reached' if m.reached else m.status} in {m.seconds:.1f} s ({m.detail}; "
                  f"{m.final_distance:.2f} m to go, stalls {m.stalls_reported} reported {m.stalls_silent} silent)",
                  flush=True)
    ours, base = _summary(results["wayfast"]), _summary(results["baseline"])
    out = {"worlds": len(worlds), "success_rate": ours["success_rate"], "baseline_success_rate": base["success_rate"],
           "stalls_reported": ours["stalls_reported"], "stalls_silent": ours["stalls_silent"],
           "ms_per_step_p50": ours["ms_per_step_p50"], "samples": samples, "threads": threads,
           "by_situation": ours["by_situation"], "baseline": base,
           "ablations": {name: _summary(results[name]) for name in variants if name.startswith("without")},
           "missions": {name: [{k: v for k, v in m.__dict__.items() if k not in ("ms_per_step", "path")} for m in ms]
                        for name, ms in results.items()}}
    print(f"\n{'situation':16s} {'wayfast':>8s} {'baseline':>9s}")
    for name in SITUATIONS:
        print(f"{name:16s} {ours['by_situation'][name]:8.2f} {base['by_situation'][name]:9.2f}")
    print(f"{'all':16s} {ours['success_rate']:8.2f} {base['success_rate']:9.2f}")
    for name, summary in out["ablations"].items():
        print(f"{name}: success {summary['success_rate']:.2f}, stalls {summary['stalls_reported']} reported "
              f"{summary['stalls_silent']} silent; " + ", ".join(f"{k} {v:.2f}" for k, v in summary["by_situation"].items()))
    print(f"stalls: {ours['stalls_reported']} reported, {ours['stalls_silent']} silent "
          f"(baseline {base['stalls_reported']} / {base['stalls_silent']}); "
          f"{ours['ms_per_step_p50']:.1f} ms per step p50 (baseline {base['ms_per_step_p50']:.1f})")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(out, f, indent=2)
    if png_path:
        plot(worlds, {name: results[name] for name in ("wayfast", "baseline")}, png_path)
    return out
