"""The rendered RGB-D camera agrees with the intrinsics and extrinsics it publishes."""
import math

import numpy as np
import pytest

from common.geometry import PinholeCamera, camera_mount, transform_points, se3_inverse, world_to_pixels
from common.messages import Pose3
from services.sim.model import CRACKED, desiccation_cracks
from services.sim.settings import SimSettings
from services.sim.terrain import CLASS_ID, NO_CLASS, Obstacle, make_scenario
from services.sim.world import SimWorld


@pytest.fixture(scope="module")
def target_world():
    """A grass world, the robot yawed, and a small rock 2 m ahead and 0.3 m to its left."""
    scenario = make_scenario("uniform:grass", 0)
    start = Pose3(x=-5.0, y=3.0, yaw=0.6)
    c, s = math.cos(start.yaw), math.sin(start.yaw)
    ahead, left = 2.0, 0.3
    target = (start.x + c * ahead - s * left, start.y + s * ahead + c * left)
    scenario.obstacles.append(Obstacle("rock", *target, height=0.08, half_x=0.04, half_y=0.04, yaw=0.0))
    scenario.obstacles.append(Obstacle("tree", start.x + 9 * c, start.y + 9 * s, height=4.0, radius=0.3))
    world = SimWorld(scenario, 0, SimSettings(), start=start)
    yield world, np.array([target[0], target[1], 0.04])
    world.close()


def test_camera_message_layout(target_world):
    world, _ = target_world
    frame = world.rgbd()
    cam = world.settings.camera
    assert frame.rgb.shape == (240, 424, 3) and frame.depth.shape == (240, 424)
    assert frame.camera.width == 424 and frame.camera.height == 240
    hfov = 2 * math.atan(0.5 * frame.camera.width / frame.camera.fx)
    assert math.degrees(hfov) == pytest.approx(69.0, abs=0.01)
    assert np.allclose(frame.T_base_camera, camera_mount(cam.forward, cam.up, cam.pitch_down))
    valid = frame.depth[frame.depth > 0]
    assert valid.min() >= 300 and valid.max() <= 5000
    assert (frame.depth[0] == 0).any()  # the far field beyond 5 m has no return
    # the bottom row sees the ground about 0.5 m ahead of the base
    assert 400 < np.median(frame.depth[-1]) < 700


def test_world_point_projects_to_its_rendered_pixel(target_world):
    world, target = target_world
    frame = world.rgbd()
    camera = PinholeCamera(**frame.camera.model_dump())
    uv, visible = world_to_pixels(target, camera, world.T_world_base(), frame.T_base_camera)
    assert visible
    classes = world.render_classes()
    vs, us = np.nonzero(classes == CLASS_ID["rock"])
    assert len(us) > 20
    assert np.hypot(us.mean() - uv[0], vs.mean() - uv[1]) < 2.0
    # and the depth there is the target's distance along the optical axis (its front face)
    z_cam = transform_points(se3_inverse(world.T_world_base() @ frame.T_base_camera), target)[2]
    d = frame.depth[int(round(uv[1])), int(round(uv[0]))] * frame.depth_scale
    assert d == pytest.approx(z_cam - 0.04, abs=0.03)


def test_class_render_sees_ground_obstacles_and_sky(target_world):
    world, _ = target_world
    classes = world.render_classes()
    seen = set(np.unique(classes))
    assert {CLASS_ID["grass"], CLASS_ID["rock"], CLASS_ID["tree"]} <= seen
    assert CLASS_ID["grass"] in set(classes[-1])
    assert NO_CLASS not in set(classes[-1])


def test_tall_grass_is_seen_in_depth_but_not_solid():
    scenario = make_scenario("uniform:grass", 0)
    scenario.classes[18:22, 6:9] = 5  # a tall grass patch ~3 m ahead of the start
    world = SimWorld(scenario, 0, SimSettings(render=True))
    try:
        classes = world.render_classes()
        frame = world.rgbd()
        grass_pixels = classes == CLASS_ID["tallgrass"]
        assert grass_pixels.mean() > 0.1
        # the blades stand up: the depth to them is well short of the ground behind them
        assert np.median(frame.depth[grass_pixels]) < 3500
        world.apply_command(1.0, 0.0)
        world.step(5.0)
        assert world.pose().x > scenario.start[0] + 3.5  # drove into and through it
        assert world.episode.collisions == 0
    finally:
        world.close()



def _heap_left_free_by_each_reset(worlds: int, frames: int) -> list[float]:
    """MB of private memory a heap trim gives back right after each new world (in a fresh process)."""
    from common.memory import trim_heap

    def rss_anon() -> float:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) / 1024 for line in f if line.startswith("RssAnon"))

    world = SimWorld("mixed", 0)
    out = []
    try:
        for seed in range(1, worlds + 1):
            for _ in range(frames):
                world.step(0.05)
                world.rgbd()
            world.reset("mixed", seed)
            held = rss_anon()
            trim_heap()
            out.append(held - rss_anon())
    finally:
        world.close()
    return out


def test_a_new_world_gives_back_the_memory_of_the_last():
    """bench soak: the sim grew 154 MB/h over missions, each a new world. The freed pages of the last
    world's model and GL context stayed in the process (17-40 MB a world), and its resident size
    climbed to the largest it had held; a trim after each build gives them back."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        left_free = pool.apply(_heap_left_free_by_each_reset, (4, 5))
    assert max(left_free) < 5.0, [round(x, 1) for x in left_free]


def test_dried_mud_tile_is_seeded_and_seamless():
    paint = CRACKED["crustedmud"]
    tile = desiccation_cracks(**paint)
    assert np.array_equal(tile, desiccation_cracks(**paint))
    crack = np.all(tile == np.round(np.asarray(paint["crack_rgb"]) * 255), axis=-1)
    assert 0.03 < crack.mean() < 0.3
    # cracks run on across the tile's edges as they do between its inner rows and columns
    for axis in (0, 1):
        inner = np.mean(np.take(crack, range(1, crack.shape[axis]), axis) == np.take(crack, range(crack.shape[axis] - 1), axis))
        wrap = np.mean(np.take(crack, 0, axis) == np.take(crack, -1, axis))
        assert wrap > inner - 0.05


@pytest.mark.parametrize("ground, cracked", [("crustedmud", True), ("dirt", False)])
def test_crusted_mud_is_seen_broken_by_dark_cracks_and_dirt_is_not(ground, cracked):
    world = SimWorld(make_scenario(f"uniform:{ground}", 0), 0, SimSettings(render=True))
    try:
        near = world.rgbd().rgb[-80:].astype(float).mean(-1)  # the ground within ~1.5 m
    finally:
        world.close()
    dark = near < 0.6 * np.median(near)
    assert (dark.mean() > 0.03) == cracked
