"""`wayfast bench sim`: steady speed ratio per terrain at 1 m/s, on slopes, whether driving in at 1 m/s
traps the robot, and the service's real-time factor."""
from __future__ import annotations

import math
import time

import numpy as np

from tqdm import tqdm

from services.sim.settings import SimSettings
from services.sim.terrain import GROUND_CLASSES, Obstacle, Scenario, make_scenario
from services.sim.world import SimWorld

COMMAND_SPEED = 1.0
SETTLE_S = 4.0
WINDOW_S = 2.0
TURN_RATE = 0.5  # rad/s, with 0.5 m/s forward, for the yaw-rate ratio
SLOPES_DEG = (0, 5, 10, 15, 20)
RUN_UP_M = 2.0  # firm ground before the class, so the robot drives in at speed
TRAP_WINDOW_S = 10.0


def speed_ratio(world: SimWorld, v: float = COMMAND_SPEED, settle: float = SETTLE_S, window: float = WINDOW_S) -> float:
    """Distance covered in `window` after `settle` seconds at a straight command, over the commanded distance."""
    world.apply_command(v, 0.0)
    world.step(settle)
    p0 = world.pose()
    world.step(window)
    p1 = world.pose()
    return math.hypot(p1.x - p0.x, p1.y - p0.y) / (v * window)


def yaw_ratio(world: SimWorld) -> float:
    world.apply_command(0.5, TURN_RATE)
    world.step(SETTLE_S / 2)
    yaw0 = world.pose().yaw
    world.step(WINDOW_S / 2)
    turned = math.remainder(world.pose().yaw - yaw0, 2 * math.pi)
    return turned / (TURN_RATE * WINDOW_S / 2)


def incline(world: SimWorld, degrees: float) -> None:
    """Make the world a uniform slope rising along +x by rotating gravity (exact for a plane), then
    restart the episode so the robot settles on it. Only the physics sees the slope: pose, IMU
    and camera stay level."""
    theta, g = math.radians(degrees), float(np.linalg.norm(world.model.opt.gravity))
    world.model.opt.gravity[:] = (-g * math.sin(theta), 0.0, -g * math.cos(theta))
    world.reset()


def slope_table(settings: SimSettings, degrees=SLOPES_DEG) -> dict[str, dict[str, float]]:
    """Steady speed ratio at 1 m/s straight up a slope of each class, per angle (degrees as keys)."""
    physics = settings.model_copy(update={"render": False})
    table: dict[str, dict[str, float]] = {}
    for ground in tqdm(GROUND_CLASSES, desc="slopes", leave=False):
        world = SimWorld(f"uniform:{ground}", 0, physics)
        table[ground] = {}
        for angle in degrees:
            incline(world, angle)
            table[ground][str(angle)] = speed_ratio(world)
        world.close()
    return table


def run_in(ground: str, settings: SimSettings) -> Scenario:
    """A uniform world of `ground` with RUN_UP_M of grass ahead of the start."""
    scenario = make_scenario(f"uniform:{ground}", 0, settings.world_size, settings.terrain_cell)
    n = scenario.classes.shape[0]
    x = scenario.origin + (np.arange(n) + 0.5) * scenario.cell
    scenario.classes[:, x < scenario.start[0] + RUN_UP_M] = GROUND_CLASSES.index("grass")
    return scenario


def trapped_table(settings: SimSettings, v: float = COMMAND_SPEED) -> dict[str, bool]:
    """Per class: is a robot that drives in at v from firm ground trapped within TRAP_WINDOW_S of entering?"""
    physics = settings.model_copy(update={"render": False})
    trapped = {}
    for ground in tqdm(GROUND_CLASSES, desc="trapped", leave=False):
        world = SimWorld(run_in(ground, settings), 0, physics)
        world.apply_command(v, 0.0)
        world.step(RUN_UP_M / v + TRAP_WINDOW_S)
        trapped[ground] = world.episode.trapped
        world.close()
    return trapped


def traction_table(settings: SimSettings) -> tuple[dict[str, float], dict[str, float]]:
    physics = settings.model_copy(update={"render": False})
    mu, nu = {}, {}
    for ground in tqdm(GROUND_CLASSES + ("tree",), desc="traction", leave=False):
        if ground == "tree":
            scenario = make_scenario("uniform:grass", 0, settings.world_size, settings.terrain_cell)
            scenario.obstacles.append(Obstacle("tree", scenario.start[0] + 2.0, scenario.start[1], height=4.0, radius=0.2))
            world = SimWorld(scenario, 0, physics)
        else:
            world = SimWorld(f"uniform:{ground}", 0, physics)
        mu[ground] = speed_ratio(world)
        if ground != "tree":
            world.reset()
            nu[ground] = yaw_ratio(world)
        world.close()
    return mu, nu


def physics_rtf(settings: SimSettings, sim_seconds: float) -> float:
    """Baseline: the same world and tick, physics only (no rendering, no Zenoh)."""
    world = SimWorld(settings.scenario, settings.seed, settings.model_copy(update={"render": False}))
    tick = 1.0 / settings.clock_hz
    world.apply_command(COMMAND_SPEED, 0.2)
    t0 = time.perf_counter()
    for _ in range(int(sim_seconds / tick)):
        world.step(tick)
    wall = time.perf_counter() - t0
    world.close()
    return sim_seconds / wall


def service_rtf(settings: SimSettings, sim_seconds: float) -> tuple[float, dict[str, int]]:
    """The sim service in fast mode on loopback Zenoh, with a subscriber taking every key."""
    from collections import Counter

    from common.config import ZenohSettings
    from common.node import Node
    from common.session import open_session
    from common.testing import connect_zenoh, free_port, listen_zenoh
    from services.sim.node import SimService

    port = free_port()
    node = Node("sim", settings.model_copy(update={"fast": True, "zenoh": ZenohSettings(**listen_zenoh(port))}))
    client = open_session(ZenohSettings(**connect_zenoh(port)))
    received: Counter = Counter()
    sub = client.declare_subscriber(f"{node.keys.prefix}/**", lambda s: received.update([str(s.key_expr)]))
    try:
        service = SimService(node)
        if not service.ready.wait(60):
            raise RuntimeError("the sim did not start")
        start_sim, start_wall = service.world.time, time.perf_counter()
        with tqdm(total=sim_seconds, desc="service rtf", unit="sim s", leave=False) as bar:
            done = 0.0
            while done < sim_seconds:
                time.sleep(0.2)
                now = service.world.time - start_sim
                bar.update(min(now, sim_seconds) - done)
                done = now
        rtf = (service.world.time - start_sim) / (time.perf_counter() - start_wall)
    finally:
        sub.undeclare()
        node.close()
        client.close()
    prefix = node.keys.prefix + "/"
    return rtf, {k[len(prefix):]: v for k, v in received.items() if "diagnostics" not in k}


def run_bench(settings: SimSettings, sim_seconds: float) -> dict:
    mu, nu = traction_table(settings)
    slopes, trapped = slope_table(settings), trapped_table(settings)
    baseline = physics_rtf(settings, sim_seconds)
    rtf, counts = service_rtf(settings, sim_seconds)
    return {"rtf": rtf, "rtf_physics_only": baseline, "rtf_ratio_to_physics": rtf / baseline,
            "traction": mu, "yaw_traction": nu, "trapped": trapped, "slope": slopes, "scenario": settings.scenario, "sim_seconds": sim_seconds,
            "messages": counts}


def print_table(result: dict) -> None:
    angles = list(next(iter(result["slope"].values())))
    print(f"{'terrain':<10} {'speed ratio @1 m/s':>19} {'yaw ratio @0.5/0.5':>19} {'trapped':>8}  "
          + " ".join(f"{a + ' deg':>7}" for a in angles))
    for ground, ratio in result["traction"].items():
        yaw = result["yaw_traction"].get(ground)
        trapped = result["trapped"].get(ground)
        slopes = result["slope"].get(ground, {})
        print(f"{ground:<10} {ratio:>19.3f} {'' if yaw is None else f'{yaw:.3f}':>19} "
              f"{'' if trapped is None else ('yes' if trapped else 'no'):>8}  " + " ".join(f"{slopes[a]:>7.2f}" for a in slopes))
    print(f"\nreal-time factor on {result['scenario']} ({result['sim_seconds']:.0f} sim s):")
    print(f"  physics only (baseline)            {result['rtf_physics_only']:8.2f}")
    print(f"  physics + rendering + publishing   {result['rtf']:8.2f}  ({result['rtf_ratio_to_physics']:.3f} of baseline)")
