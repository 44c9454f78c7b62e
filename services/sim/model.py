"""The MJCF of a scenario: ground patches, obstacles, tall grass and the skid-steer robot.

Each ground patch (a rectangle of one class) is a height field cut from the scenario's relief, its
edges on the relief's samples, so neighbouring patches meet without a seam; a flat world's patches
are boxes. Obstacles and tufts stand on the lowest ground under them.

Collision filtering (a pair collides when one's contype shares a bit with the other's conaffinity):
ground patches have contype 1, solid obstacles contype 2, both conaffinity 0, so only robot-world
pairs are ever tested. The wheels touch the ground as spheres (conaffinity 1: analytic, smooth
sphere-box contacts) and obstacles as their true cylinders (conaffinity 2); the chassis touches
both (conaffinity 3). Tall grass and the robot's visual shells are 0 / 0 (seen by the camera,
never touched). The wheel spheres have contact priority, so their friction, which SimWorld sets at
every step from the patch's class and the wheel's slip, is the contact's.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from common.geometry import PinholeCamera, camera_mount
from services.sim.settings import SimSettings
from services.sim.terrain import CLASS_ID, GROUND_CLASSES, RELIEF_STEP, Scenario

# Procedural textures (MuJoCo builtin "flat" with random marks): base colour, mark colour, density.
APPEARANCE = {
    "grass": ((0.24, 0.52, 0.17), (0.15, 0.38, 0.10), 0.35),
    "dirt": ((0.52, 0.40, 0.27), (0.40, 0.30, 0.20), 0.30),
    "snow": ((0.93, 0.95, 0.98), (0.80, 0.85, 0.92), 0.20),
    "deepsnow": ((0.97, 0.98, 1.00), (0.88, 0.91, 0.96), 0.06),  # fresh, untracked: smoother than "snow"
    "mud": ((0.30, 0.22, 0.14), (0.18, 0.13, 0.09), 0.45),
    "sand": ((0.86, 0.76, 0.52), (0.74, 0.64, 0.42), 0.30),
    "tallgrass": ((0.42, 0.52, 0.20), (0.33, 0.42, 0.14), 0.35),
    "tallgrass_blades": ((0.58, 0.66, 0.26), (0.40, 0.50, 0.16), 0.50),
    "tree": ((0.36, 0.26, 0.16), (0.26, 0.18, 0.10), 0.30),
    "rock": ((0.46, 0.46, 0.45), (0.34, 0.34, 0.33), 0.40),
    "wall": ((0.72, 0.68, 0.62), (0.60, 0.56, 0.52), 0.15),
    "building": ((0.62, 0.56, 0.50), (0.50, 0.45, 0.40), 0.15),
}
# Painted textures (`desiccation_cracks`): mud dried to dirt's colour on top, a little paler, broken into
# plates by dark cracks where the wet mud shows; plates a few to tens of cm across, as dried mud in the field.
CRACKED = {"crustedmud": dict(plate_rgb=(0.58, 0.46, 0.33), crack_rgb=(0.22, 0.16, 0.10), plates_per_m=6.0,
                              crack_width_m=0.015)}
TEXTURE_PX_PER_M = 256  # painted textures span one metre of ground
PATCH_THICKNESS = 0.05
TALLGRASS_CELL = 1.0  # one tuft of blades per this many metres (the renderer draws every geom)
BORDER_HEIGHT = 1.0
OBSTACLE_FRICTION = 0.6
# Soft at first touch (impedance from 0): a sliding, spinning wheel stays on the ground instead of
# chattering, at the price of ~4 mm of penetration, which reads as sinkage.
WHEEL_SOLIMP = "0 0.95 0.01 0.5 2"


@dataclass
class BuiltModel:
    xml: str
    assets: dict[str, bytes]  # files the xml names (painted textures), for MjModel.from_xml_string
    camera: PinholeCamera
    T_base_camera: np.ndarray
    world_geom_classes: np.ndarray  # CLASS_ID of each world-body geom, in MJCF order (= geom id)


def desiccation_cracks(plate_rgb, crack_rgb, plates_per_m: float, crack_width_m: float,
                       px_per_m: int = TEXTURE_PX_PER_M, seed: int = 0) -> np.ndarray:
    """A seamless one-metre tile of dried mud: Voronoi plates (seeded points on a torus) whose shade
    varies a little plate to plate, split by cracks of crack_width_m along the cells' edges. A pixel's
    distance to the edge between its nearest seed p1 and second nearest p2 is (d2^2 - d1^2) / (2 |p2 - p1|)."""
    rng = np.random.default_rng(seed)
    n = max(2, int(round(plates_per_m ** 2)))
    seeds = rng.uniform(0.0, 1.0, (n, 2))
    tiled = (seeds[None, :, :] + np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], float)[:, None, :]).reshape(-1, 2)
    u = (np.arange(px_per_m) + 0.5) / px_per_m
    pixels = np.stack(np.meshgrid(u, u), -1).reshape(-1, 1, 2)
    d2 = ((pixels - tiled[None]) ** 2).sum(-1)
    rows = np.arange(len(d2))
    nearest = np.argpartition(d2, 1, axis=1)[:, :2]  # the two nearest, nearest first
    gap = np.linalg.norm(tiled[nearest[:, 1]] - tiled[nearest[:, 0]], axis=1)
    to_edge = (d2[rows, nearest[:, 1]] - d2[rows, nearest[:, 0]]) / (2.0 * gap)
    shade = rng.uniform(0.93, 1.05, n)[nearest[:, 0] % n] * rng.uniform(0.97, 1.03, len(d2))
    plate = np.clip(np.asarray(plate_rgb)[None, :] * shade[:, None], 0.0, 1.0)
    crack = to_edge < crack_width_m / 2.0
    rgb = np.where(crack[:, None], np.asarray(crack_rgb)[None, :], plate)
    return (rgb.reshape(px_per_m, px_per_m, 3) * 255.0 + 0.5).astype(np.uint8)


@functools.lru_cache(maxsize=None)
def painted_png(name: str) -> bytes:
    """CRACKED[name]'s tile as PNG, painted once per process (a second or so): every new world uses it."""
    import cv2

    rgb = desiccation_cracks(**CRACKED[name])
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"could not encode the {name} texture as PNG")
    return data.tobytes()


def _v(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def camera_intrinsics(settings: SimSettings) -> PinholeCamera:
    cam = settings.camera
    return PinholeCamera.from_hfov(cam.width, cam.height, math.radians(cam.hfov_deg))


def _ground_base(scenario: Scenario, x: float, y: float, reach: float) -> float:
    """The lowest ground within `reach` of (x, y), where something standing there is set."""
    offsets = np.linspace(-reach, reach, 3)
    xs, ys = np.meshgrid(x + offsets, y + offsets)
    return float(scenario.height_at(xs, ys).min())


def _patch(scenario: Scenario, index: int, x0: float, y0: float, x1: float, y1: float, attributes: str
           ) -> tuple[str, str]:
    """(asset, geom) of one ground patch: a box in a flat world, else a height field over its samples."""
    if scenario.heights is None:
        return "", (f'<geom name="ground{index}" type="box" pos="{_v(((x0 + x1) / 2, (y0 + y1) / 2, -PATCH_THICKNESS / 2))}" '
                    f'size="{_v(((x1 - x0) / 2, (y1 - y0) / 2, PATCH_THICKNESS / 2))}" {attributes}/>')
    c0, c1, r0, r1 = (int(round((v - scenario.origin) / RELIEF_STEP)) for v in (x0, x1, y0, y1))
    heights = scenario.heights[r0:r1 + 1, c0:c1 + 1]
    low, high = float(heights.min()), float(heights.max())
    x0, x1, y0, y1 = (scenario.origin + RELIEF_STEP * v for v in (c0, c1, r0, r1))
    # MuJoCo reads elevation rows from +y down and scales them to [0, 1] of the size's height.
    asset = (f'<hfield name="relief{index}" nrow="{heights.shape[0]}" ncol="{heights.shape[1]}" '
             f'size="{_v(((x1 - x0) / 2, (y1 - y0) / 2, max(high - low, 1e-6), PATCH_THICKNESS))}" '
             f'elevation="{_v(heights[::-1].ravel())}"/>')
    geom = (f'<geom name="ground{index}" type="hfield" hfield="relief{index}" '
            f'pos="{_v(((x0 + x1) / 2, (y0 + y1) / 2, low))}" {attributes}/>')
    return asset, geom


def build_mjcf(scenario: Scenario, settings: SimSettings) -> BuiltModel:
    rob, cam = settings.vehicle, settings.camera
    camera = camera_intrinsics(settings)
    fovy = math.degrees(2 * math.atan(0.5 * cam.height / camera.fy))
    T_base_camera = camera_mount(cam.forward, cam.up, cam.pitch_down)
    # MuJoCo cameras look along -z with y up: the optical frame with y and z flipped.
    R_chassis_mjcam = T_base_camera[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    cam_pos = T_base_camera[:3, 3] - np.array([0.0, 0.0, rob.wheel_radius])  # chassis origin: axle height
    extent = scenario.size
    half = scenario.size / 2.0

    assets = ['<texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.92" rgb2="0.9 0.94 1" '
              'width="32" height="32"/>']
    for name, (rgb, mark, density) in APPEARANCE.items():
        assets.append(f'<texture name="t_{name}" type="2d" builtin="flat" mark="random" random="{density}" '
                      f'rgb1="{_v(rgb)}" markrgb="{_v(mark)}" width="128" height="128"/>')
        assets.append(f'<material name="m_{name}" texture="t_{name}" texrepeat="1 1" texuniform="true" '
                      f'specular="0" shininess="0" reflectance="0"/>')
    files = {}
    for name in CRACKED:
        files[f"{name}.png"] = painted_png(name)
        assets.append(f'<texture name="t_{name}" type="2d" file="{name}.png"/>')
        assets.append(f'<material name="m_{name}" texture="t_{name}" texrepeat="1 1" texuniform="true" '
                      f'specular="0" shininess="0" reflectance="0"/>')
    assets.append('<material name="m_chassis" rgba="0.85 0.35 0.1 1" specular="0.2"/>')
    assets.append('<material name="m_wheel" rgba="0.08 0.08 0.08 1" specular="0"/>')
    assets.append('<material name="m_target" rgba="1 0 0 1"/>')

    world = []
    classes = []  # class id of each world geom in order, for the per-pixel class render
    for i, (cls, x0, y0, x1, y1) in enumerate(scenario.ground_rectangles()):
        name = GROUND_CLASSES[cls]
        phys = settings.terrain[name]
        asset, geom = _patch(scenario, i, x0, y0, x1, y1, f'material="m_{name}" '
                             f'friction="{phys.friction:.4g} 0.005 0.0001" contype="1" conaffinity="0"')
        if asset:
            assets.append(asset)
        world.append(geom)
        classes.append(CLASS_ID[name])
    # Tall grass: tufts of blades the camera sees (colour and depth) that never collide.
    rng = np.random.default_rng([scenario.seed, 7])
    tg = GROUND_CLASSES.index("tallgrass")
    n = int(round(scenario.size / TALLGRASS_CELL))
    centres = scenario.origin + (np.arange(n) + 0.5) * TALLGRASS_CELL
    xs, ys = np.meshgrid(centres, centres)
    tufts = scenario.terrain_index(xs, ys) == tg
    for x, y in zip(xs[tufts], ys[tufts]):
        h = rng.uniform(0.6, 1.0)
        jitter = rng.uniform(-0.05, 0.05, size=2)
        base = _ground_base(scenario, x, y, TALLGRASS_CELL / 2)
        world.append(f'<geom type="box" pos="{_v((x + jitter[0], y + jitter[1], base + h / 2))}" '
                     f'size="{_v((TALLGRASS_CELL / 2, TALLGRASS_CELL / 2, h / 2))}" euler="0 0 {rng.uniform(-0.3, 0.3):.3f}" '
                     f'material="m_tallgrass_blades" contype="0" conaffinity="0"/>')
        classes.append(CLASS_ID["tallgrass"])
    for ob in scenario.obstacles:
        solid = f'friction="{OBSTACLE_FRICTION}" contype="2" conaffinity="0"'
        z = _ground_base(scenario, ob.x, ob.y, ob.bounding_radius()) + ob.height / 2
        if ob.kind == "tree":
            world.append(f'<geom type="cylinder" pos="{_v((ob.x, ob.y, z))}" size="{_v((ob.radius, ob.height / 2))}" '
                         f'material="m_tree" {solid}/>')
            classes.append(CLASS_ID["tree"])
        else:
            world.append(f'<geom type="box" pos="{_v((ob.x, ob.y, z))}" size="{_v((ob.half_x, ob.half_y, ob.height / 2))}" '
                         f'euler="0 0 {ob.yaw:.6g}" material="m_{ob.kind}" {solid}/>')
            classes.append(CLASS_ID[ob.kind])
    low, high = (0.0, 0.0) if scenario.heights is None else (float(scenario.heights.min()), float(scenario.heights.max()))
    border_half = (high + BORDER_HEIGHT - low) / 2
    for sx, sy, hx, hy in ((half, 0, 0.1, half), (-half, 0, 0.1, half), (0, half, half, 0.1), (0, -half, half, 0.1)):
        world.append(f'<geom type="box" pos="{_v((sx, sy, low + border_half))}" size="{_v((hx, hy, border_half))}" '
                     f'material="m_wall" friction="{OBSTACLE_FRICTION}" contype="2" conaffinity="0"/>')
        classes.append(CLASS_ID["wall"])

    wheels = {"fl": (1, 1), "fr": (1, -1), "rl": (-1, 1), "rr": (-1, -1)}
    chassis_mass = rob.mass - 4 * rob.wheel_mass
    body_h = 0.14
    wheel_bodies = []
    for name, (fx, sy) in wheels.items():
        wheel_bodies.append(
            f'<body name="wheel_{name}" pos="{_v((fx * rob.wheelbase / 2, sy * rob.track / 2, 0))}">'
            f'<joint name="{name}" type="hinge" axis="0 1 0" damping="0.01" armature="0.01"/>'
            f'<geom name="wheel_{name}" type="sphere" size="{rob.wheel_radius}" mass="{rob.wheel_mass}" priority="1" '
            f'solimp="{WHEEL_SOLIMP}" '
            f'friction="{settings.terrain["grass"].friction} 0.005 0.0001" '
            f'contype="0" conaffinity="1" rgba="0 0 0 0" group="3"/>'
            f'<geom type="cylinder" size="{_v((rob.wheel_radius, rob.wheel_width / 2))}" euler="1.5708 0 0" mass="0" '
            f'material="m_wheel" friction="{OBSTACLE_FRICTION}" contype="0" conaffinity="2"/></body>')
    robot = (
        f'<body name="chassis" pos="{_v((*scenario.start[:2], scenario.height_at(*scenario.start[:2]) + rob.wheel_radius + 0.003))}" euler="0 0 {scenario.start[2]:.6g}">'
        '<freejoint name="root"/>'
        f'<geom name="chassis" type="box" pos="0 0 {body_h / 2 - 0.02:.4g}" size="{_v((rob.length / 2, (rob.track - rob.wheel_width) / 2 - 0.01, body_h / 2))}" '
        f'mass="{chassis_mass}" material="m_chassis" friction="0.5" contype="0" conaffinity="3"/>'
        f'<geom type="box" pos="{_v((cam_pos[0], 0, cam_pos[2] - 0.05))}" size="0.02 0.05 0.05" mass="0" rgba="0.2 0.2 0.2 1" '
        'contype="0" conaffinity="0"/>'
        '<site name="imu" pos="0 0 0.05"/>'
        f'<camera name="rgbd" pos="{_v(cam_pos)}" xyaxes="{_v(R_chassis_mjcam[:, 0])} {_v(R_chassis_mjcam[:, 1])}" fovy="{fovy:.6g}"/>'
        + "".join(wheel_bodies) + "</body>"
    )
    actuators = "".join(
        f'<velocity name="{name}" joint="{name}" kv="{rob.wheel_velocity_gain}" '
        f'forcerange="{-rob.wheel_torque_limit} {rob.wheel_torque_limit}"/>' for name in wheels)
    xml = f"""<mujoco model="wayfast_{scenario.name}_{scenario.seed}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{settings.timestep}" integrator="implicitfast" cone="elliptic"/>
  <visual>
    <global offwidth="1024" offheight="1024"/>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6"/>
    <map znear="{0.05 / extent:.6g}" zfar="{4.0:.6g}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <statistic extent="{extent}" center="0 0 0"/>
  <asset>{''.join(assets)}</asset>
  <worldbody>
    <light directional="true" dir="-0.3 -0.2 -1" castshadow="false" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    {''.join(world)}
    {robot}
  </worldbody>
  <actuator>{actuators}</actuator>
  <sensor><gyro name="gyro" site="imu"/><accelerometer name="accel" site="imu"/></sensor>
</mujoco>"""
    return BuiltModel(xml, files, camera, T_base_camera, np.array(classes, np.uint8))
