"""Traction from the physics: straight runs at 1 m/s on uniform worlds (no rendering)."""
import math

import numpy as np
import pytest

from common.messages import Pose3
from services.sim.bench import RUN_UP_M, TRAP_WINDOW_S, incline, run_in, slope_table, speed_ratio
from services.sim.settings import DeepLayer, SimSettings
from services.sim.terrain import (GROUND_CLASSES, NOMINAL_MU, NOMINAL_SLOPE_MU, RELIEF_STEP, SLOPE_DEG, Obstacle,
                                  make_scenario)
from services.sim.world import SimWorld


def steady_speed(world: SimWorld, v: float = 1.0, settle: float = 3.0, window: float = 2.0) -> float:
    world.apply_command(v, 0.0)
    world.step(settle)
    p0 = world.pose()
    world.step(window)
    p1 = world.pose()
    return math.hypot(p1.x - p0.x, p1.y - p0.y) / window


@pytest.fixture
def settings():
    return SimSettings(render=False)


def test_grass_keeps_commanded_speed(settings):
    world = SimWorld("uniform:grass", 0, settings)
    assert steady_speed(world) >= 0.9
    mu, _ = world.traction()
    assert mu >= 0.9


def test_snow_and_mud_slip_with_wheels_spinning(settings):
    for ground in ("snow", "mud"):
        world = SimWorld(f"uniform:{ground}", 0, settings)
        speed = steady_speed(world)
        assert speed <= 0.4, ground
        assert speed > 0.05, ground  # bogged down, not stopped
        wheels = world.wheels()
        # the wheels turn at (nearly) the commanded rate: the robot slips, it is not torque-starved
        assert np.all(wheels.measured >= 0.9 * wheels.commanded), ground
        assert world.traction()[0] <= 0.45


def test_sand_gives_partial_traction(settings):
    assert 0.5 <= steady_speed(SimWorld("uniform:sand", 0, settings)) <= 0.7


def test_tall_grass_is_passable(settings):
    world = SimWorld("uniform:tallgrass", 0, settings)
    speed = steady_speed(world)
    assert 0.7 <= speed < 0.98  # it drags, mildly


def test_driving_into_a_tree_stops(settings):
    scenario = make_scenario("uniform:grass", 0)
    start_x = scenario.start[0]
    tree = Obstacle("tree", start_x + 2.0, 0.0, height=4.0, radius=0.2)
    scenario.obstacles.append(tree)
    world = SimWorld(scenario, 0, settings)
    world.apply_command(1.0, 0.0)
    world.step(5.0)
    p0 = world.pose()
    world.step(1.0)
    p1 = world.pose()
    assert math.hypot(p1.x - p0.x, p1.y - p0.y) < 0.05
    assert p1.x < tree.x - tree.radius - 0.2  # the front bumper is against the trunk
    assert world.episode.collisions >= 1
    assert world.traction()[0] < 0.1


def test_turning_on_grass_follows_the_command(settings):
    world = SimWorld("uniform:grass", 0, settings)
    world.apply_command(0.5, 0.5)
    world.step(2.0)
    yaw0 = world.pose().yaw
    world.step(2.0)
    rate = (world.pose().yaw - yaw0) / 2.0
    assert 0.3 <= rate <= 0.55


def test_stuck_is_reported_without_progress(settings):
    settings.stuck_time = 2.0
    scenario = make_scenario("uniform:grass", 0)
    scenario.obstacles.append(Obstacle("wall", scenario.start[0] + 1.0, 0.0, height=1.0, half_x=0.1, half_y=2.0))
    world = SimWorld(scenario, 0, settings)
    world.apply_command(0.8, 0.0)
    world.step(1.0)
    assert not world.episode.stuck
    world.step(3.0)
    assert world.episode.stuck
    world.reset()
    assert not world.episode.stuck and world.episode.collisions == 0 and world.time == 0.0


@pytest.mark.parametrize("ground", GROUND_CLASSES)
def test_oracle_mu_matches_the_physics(settings, ground):
    """The truth map's mu per class is what the physics gives at 1 m/s."""
    assert steady_speed(SimWorld(f"uniform:{ground}", 0, settings)) == pytest.approx(NOMINAL_MU[ground], abs=0.05)


def test_sensors_follow_the_robot(settings):
    settings.compass_offset = 0.2
    world = SimWorld("uniform:grass", 0, settings)
    world.apply_command(0.6, 0.4)
    world.step(3.0)
    pose = world.pose()
    fixes = [world.gnss().position for _ in range(50)]
    assert np.allclose(np.mean(fixes, axis=0)[:2], (pose.x, pose.y), atol=0.02)
    assert 0.005 < np.std(np.array(fixes)[:, 0]) < 0.04  # sigma 2 cm
    imu = world.imu()
    assert math.remainder(imu.compass_yaw - pose.yaw - 0.2, 2 * math.pi) == pytest.approx(0.0, abs=0.05)
    assert imu.linear_acceleration[2] == pytest.approx(9.81, abs=0.5)  # gravity included
    assert imu.angular_velocity[2] == pytest.approx(world.body_velocity()[1], abs=0.05)
    wheels = world.wheels()
    assert wheels.commanded[1] > wheels.commanded[0]  # turning left: right wheels faster
    assert np.allclose(wheels.measured, wheels.commanded, atol=1.5)


def test_gnss_dropouts(settings):
    settings.gnss_dropout_rate = 0.5
    settings.gnss_dropout_duration = 1.0
    world = SimWorld("uniform:grass", 0, settings)
    fixes = []
    for _ in range(300):
        world.step(0.1)
        fixes.append(world.gnss() is not None)
    assert 0.2 < 1 - np.mean(fixes) < 0.5  # about rate * duration / (1 + rate * duration) of the time


def test_reset_rejects_a_start_inside_an_obstacle_or_outside(settings):
    scenario = make_scenario("forest", 1)
    world = SimWorld(scenario, 1, settings)
    tree = next(o for o in scenario.obstacles if o.kind == "tree")
    with pytest.raises(ValueError, match="inside an obstacle"):
        world.reset(scenario, start=Pose3(x=tree.x, y=tree.y))
    with pytest.raises(ValueError, match="outside"):
        world.reset(scenario, start=Pose3(x=30.0, y=0.0))
    world.reset(scenario, start=Pose3(x=scenario.start[0], y=scenario.start[1], yaw=1.0))
    assert world.pose().yaw == pytest.approx(1.0, abs=0.01)


def test_commands_are_clamped_and_non_finite_ones_stop(settings):
    world = SimWorld("uniform:grass", 0, settings)
    rob = settings.vehicle
    assert world.apply_command(10.0, -10.0) == (rob.max_speed, -rob.max_yaw_rate)
    assert world.apply_command(float("nan"), 0.3) == (0.0, 0.0)
    world.apply_command(1.0, 0.0)
    world.step(0.1)
    # the motor drivers ramp: no jump to full speed in 0.1 s
    assert world.body_velocity()[0] < 2 * rob.max_acceleration * 0.1 < 0.5


def test_terrain_parameters_are_settings_and_drive_the_physics():
    firm_snow = SimSettings(render=False, terrain={"snow": {"friction": 0.9, "shear_slip": 0.02, "rolling_resistance": 0.04}})
    assert firm_snow.terrain["mud"].friction == SimSettings().terrain["mud"].friction  # the rest keep their defaults
    assert steady_speed(SimWorld("uniform:snow", 0, firm_snow)) > 0.9
    with pytest.raises(ValueError, match="unknown ground class"):
        SimSettings(terrain={"lava": {"friction": 0.1}})


def test_deep_snow_traps_a_robot_driven_in_at_full_speed_and_grass_does_not(settings):
    """Driven in from firm ground at 1 m/s, the robot sinks past its clearance in deep snow, the belly
    takes its weight and it stays there; on grass the same run goes on."""
    for ground, trapped in (("deepsnow", True), ("grass", False)):
        world = SimWorld(run_in(ground, settings), 0, settings)
        entry = world.pose().x + RUN_UP_M
        world.apply_command(1.0, 0.0)
        world.step(RUN_UP_M + TRAP_WINDOW_S)
        assert world.episode.trapped is trapped and world.trapped() is trapped, ground
        if trapped:
            assert world.pose().x < entry + 0.5 and world.sinkage() > world._clearance
            assert world.traction()[0] < 0.05
            world.apply_command(-0.5, 0.0)  # high-centred, the wheels carry too little to back out
            world.step(5.0)
            assert world.trapped()
        else:
            assert world.pose().x > entry + 8.0 and world.sinkage() == 0.0


def test_slip_sinkage_decides_whether_a_deep_layer_traps(settings):
    """A stiffer deep layer whose static sinkage (~4 cm) is under the 6 cm clearance: without the slip
    term the robot creeps on above it; with it, the slipping wheels dig to the belly."""
    sunk = {}
    for slip_exponent in (0.0, 0.5):
        layer = DeepLayer(n=1.6, k_c=4370.0, k_phi=3.3e6, slip_exponent=slip_exponent)
        world = SimWorld("uniform:deepsnow", 0, settings.model_copy(
            update={"terrain": SimSettings(terrain={"deepsnow": {"deep": layer}}).terrain}))
        world.apply_command(1.0, 0.0)
        world.step(10.0)
        sunk[slip_exponent] = (world.sinkage(), world.episode.trapped)
    assert sunk[0.0][0] < 0.05 and not sunk[0.0][1]
    assert sunk[0.5][0] > 0.06 and sunk[0.5][1]
    with pytest.raises(ValueError, match="below 3"):
        DeepLayer(n=2.6, k_c=0.0, k_phi=1.0, slip_exponent=0.5)


def test_a_firm_slope_is_climbed_and_the_same_slope_in_snow_is_not(settings):
    for ground, climbs in (("grass", True), ("dirt", True), ("snow", False), ("mud", False)):
        world = SimWorld(f"uniform:{ground}", 0, settings)
        incline(world, 10.0)
        ratio = speed_ratio(world)
        assert (ratio > 0.9) if climbs else (ratio < 0.05), (ground, ratio)
        incline(world, 0.0)
        assert speed_ratio(world) == pytest.approx(NOMINAL_MU[ground], abs=0.05)


def ramp(ground: str, degrees: float, ahead: float | None = None):
    """A uniform world whose relief rises along +x at `degrees` (from `ahead` metres past the start)."""
    scenario = make_scenario(f"uniform:{ground}", 0)
    n = int(round(scenario.size / RELIEF_STEP)) + 1
    x = scenario.origin + RELIEF_STEP * np.arange(n)
    rise = x if ahead is None else np.maximum(0.0, x - scenario.start[0] - ahead)
    scenario.heights = np.tile(math.tan(math.radians(degrees)) * rise, (n, 1))
    return scenario


def test_up_a_relief_ramp_grass_climbs_and_snow_does_not_and_the_sensors_feel_the_slope(settings):
    for ground, climbs in (("grass", True), ("snow", False)):
        world = SimWorld(ramp(ground, 10.0), 0, settings)
        ratio = speed_ratio(world)
        assert (ratio > 0.9) if climbs else (ratio < 0.05), (ground, ratio)
        assert ratio == pytest.approx(NOMINAL_SLOPE_MU[ground][SLOPE_DEG.index(10.0)], abs=0.05)
        pose, imu, fix = world.pose(), world.imu(), world.gnss()
        ground_z = float(world.scenario.height_at(pose.x, pose.y))
        assert pose.z == pytest.approx(ground_z, abs=0.02)
        assert fix.position[2] == pytest.approx(ground_z, abs=0.1)
        assert imu.pitch == pytest.approx(-math.radians(10.0), abs=0.02)  # nose up (REP 103)
        assert abs(imu.roll) < 0.02
        world.close()


def test_the_camera_sees_the_relief():
    """Where the ground starts to rise 1 m ahead, the far rows of the image meet it sooner."""
    far = {}
    for degrees in (0.0, 8.0):
        world = SimWorld(ramp("grass", degrees, ahead=1.0), 0, SimSettings())
        _, depth = world.render_rgb_depth()
        rows = depth.shape[0]
        far[degrees] = float(np.median(depth[:rows // 3]))
        near = float(np.median(depth[-rows // 8:]))
        world.close()
        assert near < 1.2  # the flat ground at the robot's feet either way
    assert far[8.0] < 0.8 * far[0.0]


def test_the_truth_maps_slope_table_is_what_the_physics_gives(settings):
    """terrain.NOMINAL_SLOPE_MU (the truth map on slopes) against bench sim's slope table, every ground class."""
    measured = slope_table(settings, degrees=(5, 10))
    for ground, by_angle in measured.items():
        for angle, ratio in by_angle.items():
            expected = NOMINAL_SLOPE_MU[ground][SLOPE_DEG.index(float(angle))]
            assert ratio == pytest.approx(expected, abs=0.05), (ground, angle)
