"""SimWorld: the simulated field robot in MuJoCo (physics, sensors, truth), with no Zenoh in it.

Terrain physics model
---------------------
Slip comes out of the physics, never from a scripted speed factor. Two mechanisms act together,
with the per-class parameters of settings.TerrainPhysics:

1. Contact friction with shear mobilization (Janosi-Hanamoto). Every ground patch is a height
   field cut from the world's relief (terrain.py; a box in a flat world) whose class has a Coulomb
   coefficient `friction`. Soil shear strength builds up with slip, so at
   every physics step the friction of each wheel's contact (the wheel geom has priority, so MuJoCo
   uses its coefficient) is set to
       mu_i = friction_c * (0.05 + 0.95 * (1 - exp(-s_i / shear_slip_c))),
       s_i  = |v_contact - omega_i r x_wheel| / max(|omega_i r|, |v_contact|, 0.05 m/s),
   the combined longitudinal and lateral slip of wheel i on class c. Firm ground (grass, dirt)
   mobilizes its friction at ~2 % slip; snow, mud and sand need tens of percent.
2. Terramechanics-style motion resistance (compaction and sinkage), applied as MuJoCo forces
   (`xfrc_applied`) on each wheel touching the ground, against its horizontal velocity v_i:
       F_i = -N_i * rolling_resistance_c * v_i / (|v_i| + 0.01 m/s),   N_i = m g / 4,
   and on tall grass the stems drag the chassis: F = -m g * vegetation_resistance * v / |v|.

3. Sinkage in a deep layer (classes with settings.DeepLayer: deep snow), where no firm base
   bounds it. Each wheel i carries a sinkage state z_i. Its equilibrium is Bekker's rigid-wheel
   sinkage (Bekker, Introduction to Terrain-Vehicle Systems, 1969; Wong, Theory of Ground
   Vehicles, ch. 2), its exponent growing with slip as Ding et al. fit it ("Experimental study and
   analysis on driving wheels' performance for planetary exploration rovers moving in deformable
   soil", J. Terramechanics 48, 2011), at most the wheel's diameter:
       z_eq = (3 W_i / ((3 - n_s) (k_c + b k_phi) sqrt(D)))^(2 / (2 n_s + 1)),   n_s = n + n_1 s_i,
   for wheel load W_i, width b and diameter D. The soil is cut as the rim turns, so z_i goes to
   z_eq over one contact chord l = sqrt(D z) of rim travel, and a wheel spinning in place keeps
   digging; a wheel rises out of its rut (z_eq < z_i, or firm ground) only as it moves on:
       dz_i/dt = (z_eq - z_i) |omega_i r| / l   (z_eq > z_i),   (z_eq - z_i) |v_i| / l   otherwise.
   The compaction resistance of the rut (Bekker) replaces the lumped rolling resistance:
       R_i = (k_c + b k_phi) z_i^(n+1) / (n + 1).
   Past the ground clearance c the belly bears (high-centring): sunk h = mean(z_i) - c into the
   layer, it carries F_b = min(m g, A (k_c / w + k_phi) h^n) of the weight (belly area A, width w)
   and drags friction_c F_b + w (k_c / w + k_phi) h^(n+1) / (n + 1); the wheels keep the rest of
   the load, and their friction (the coefficient MuJoCo multiplies by the full normal force) is
   scaled by that share. The robot is `trapped` while the belly carries half its weight or more.
   Sinkage is a state of the model, not of the geometry: the bodies stay on the surface, so the
   camera does not drop into the snow; the model does not remember ruts, so a wheel reversing
   along its own meets the same resistance as fresh snow.

The wheels are velocity actuators with a torque limit (wheel_velocity_gain, wheel_torque_limit) and
a ramp (max_acceleration), so on soft ground they keep turning at the commanded rate while the
robot moves at the slip where the mobilized traction equals the resistance:
    1 - exp(-s / shear_slip) ~= rolling_resistance / friction,   speed ratio = 1 - s,
which does not depend on the commanded speed (as drawbar pull versus slip in terramechanics).
Turning scrubs the wheels sideways against the same friction and resistance, so yaw rate suffers
most on soft ground. Defaults at 1 m/s straight (`wayfast bench sim` measures them): grass and dirt
~0.96, snow ~0.28, mud ~0.25, sand ~0.63, tall grass ~0.83, deep snow 0 (trapped within seconds); trees, rocks, walls and buildings are
solid geoms the robot stops against. Wheel contacts are soft at first touch (model.WHEEL_SOLIMP),
~4 mm of penetration that reads as sinkage and keeps sliding wheels from chattering.

Sensors are all in sim time and seeded: GNSS, IMU (gyro/accel noise and per-episode bias,
roll/pitch, compass yaw = true yaw + constant offset), an RGB-D camera rendered offscreen
(one pass per frame, see camera_render.py; MUJOCO_GL=egl, shadows off) and wheel speeds. Truth (pose, traction as actual
over commanded speed, terrain class, top-down traversability grid, per-pixel classes) is for
evaluation only.
"""
from __future__ import annotations

import math
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Optional

import mujoco
import numpy as np

from common.geometry import PinholeCamera, pose_to_matrix
from common.messages import CameraInfo, GnssFix, Imu, Pose3, RgbdFrame, TraversabilityMap, WheelSpeeds
from common.memory import trim_heap
from common.robot_model import wrap_angle
from services.sim.camera_render import OffscreenCamera, RenderWorker
from services.sim.model import build_mjcf
from services.sim.settings import SimSettings
from services.sim.terrain import (CLASS_ID, GROUND_CLASSES, NO_CLASS, OBSTACLE_CLASSES, RELIEF_STEP, Scenario,
                                  make_scenario)

WHEELS = ("fl", "fr", "rl", "rr")
ROLLING_SMOOTHING = 0.01  # m/s: below this the resistance fades out instead of chattering
SLIP_SPEED_FLOOR = 0.05  # m/s: slip is measured against at least this speed
MIN_MOBILIZATION = 0.05  # share of the friction available at zero slip
MIN_COMMAND = 0.05  # |v| (m/s) or |omega| (rad/s) below which traction is reported as 1
MIN_CHORD_SINKAGE = 1e-3  # m: the contact chord of a wheel just touching the layer
TRAPPED_BELLY_SHARE = 0.5  # trapped while the belly carries this share of the weight or more


def rotation_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """ZYX angles (roll, pitch, yaw) of a rotation matrix."""
    return (math.atan2(R[2, 1], R[2, 2]), -math.asin(max(-1.0, min(1.0, R[2, 0]))), math.atan2(R[1, 0], R[0, 0]))


@dataclass
class EpisodeState:
    scenario: str
    seed: int
    start: tuple[float, float, float]
    goal: Optional[tuple[float, float]]
    collisions: int = 0
    in_collision: bool = False
    stuck: bool = False
    progress_xy: tuple[float, float] = (0.0, 0.0)
    progress_time: float = 0.0
    trapped: bool = False  # high-centred at some time in the episode


class SimWorld:
    """The robot in a scenario. Not thread-safe: drive it from one thread (its camera draws on a render
    thread of its own, see camera_render.RenderWorker). Call close() to free the GL context."""

    def __init__(self, scenario: str | Scenario = "mixed", seed: int = 0, settings: Optional[SimSettings] = None,
                 start: Optional[Pose3] = None, goal: Optional[tuple[float, float]] = None,
                 render: Optional[bool] = None):
        self.settings = settings or SimSettings()
        self.rendering = self.settings.render if render is None else render
        self.model: Optional[mujoco.MjModel] = None
        self._renderer: Optional[RenderWorker] = None
        self._scenario_key: Optional[tuple] = None
        self.reset(scenario, seed, start, goal)

    # ------------------------------------------------------------------ episodes
    def reset(self, scenario: str | Scenario | None = None, seed: Optional[int] = None,
              start: Optional[Pose3] = None, goal: Optional[tuple[float, float]] = None) -> None:
        """Start an episode: rebuild the world when scenario or seed change, place the robot, time = 0."""
        s = self.settings
        if isinstance(scenario, Scenario):
            target, key = scenario, ("object", id(scenario))
        else:
            name = scenario if scenario is not None else self.scenario.name
            seed = seed if seed is not None else (self.scenario.seed if self._scenario_key else s.seed)
            key = (name, seed)
            target = self.scenario if key == self._scenario_key else make_scenario(
                name, seed, s.world_size, s.terrain_cell, s.max_slope_deg)
        start_xyyaw = (start.x, start.y, start.yaw) if start is not None else target.start
        half = target.size / 2.0 - 0.5
        if not (abs(start_xyyaw[0]) < half and abs(start_xyyaw[1]) < half):
            raise ValueError(f"start ({start_xyyaw[0]:.2f}, {start_xyyaw[1]:.2f}) is outside the {target.size:.0f} m world")
        if target.terrain_at(start_xyyaw[0], start_xyyaw[1]) in OBSTACLE_CLASSES:
            raise ValueError(f"start ({start_xyyaw[0]:.2f}, {start_xyyaw[1]:.2f}) is inside an obstacle")
        if key != self._scenario_key:
            self.scenario = target
            self._build()
            self._scenario_key = key
        sc = self.scenario
        if goal is None:
            goal = sc.goal
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        ground = float(sc.height_at(start_xyyaw[0], start_xyyaw[1]))
        d.qpos[0:3] = (start_xyyaw[0], start_xyyaw[1], ground + s.vehicle.wheel_radius + 0.003)
        d.qpos[3:7] = (math.cos(start_xyyaw[2] / 2), 0.0, 0.0, math.sin(start_xyyaw[2] / 2))
        self._command = (0.0, 0.0)
        self._wheel_target = np.zeros(4)
        d.ctrl[:] = 0.0
        self._sinkage = [0.0] * 4
        self._belly_load = 0.0
        mujoco.mj_forward(m, d)
        self._advance(s.settle_time)
        d.time = 0.0
        self._mu, self._nu = 1.0, 1.0
        self.rng = np.random.default_rng([sc.seed, 1234])
        self._gyro_bias = self.rng.normal(0.0, s.gyro_bias_sigma, 3)
        self._accel_bias = self.rng.normal(0.0, s.accel_bias_sigma, 3)
        self._gnss_dropout_until = -1.0
        self._gnss_last = 0.0
        x, y = float(d.qpos[0]), float(d.qpos[1])
        self.episode = EpisodeState(sc.name, sc.seed, start_xyyaw, goal, progress_xy=(x, y), progress_time=0.0)

    def _build(self) -> None:
        s = self.settings
        built = build_mjcf(self.scenario, s)
        self.model = mujoco.MjModel.from_xml_string(built.xml, built.assets)
        self.data = mujoco.MjData(self.model)
        self.camera: PinholeCamera = built.camera
        self.T_base_camera = built.T_base_camera
        m = self.model
        self._chassis = m.body("chassis").id
        self._wheel_bodies = np.array([m.body(f"wheel_{w}").id for w in WHEELS])
        self._wheel_qvel = np.array([m.jnt_dofadr[m.joint(w).id] for w in WHEELS])
        self._wheel_geoms = np.array([m.geom(f"wheel_{w}").id for w in WHEELS])
        self._gyro_adr = m.sensor_adr[m.sensor("gyro").id]
        self._accel_adr = m.sensor_adr[m.sensor("accel").id]
        n_world = len(built.world_geom_classes)
        if not (m.geom_bodyid[:n_world] == 0).all():
            raise RuntimeError("world geoms are not the first geoms of the model")
        self.geom_class = np.full(m.ngeom + 1, CLASS_ID["robot"], np.uint8)
        self.geom_class[:n_world] = built.world_geom_classes
        self.geom_class[-1] = NO_CLASS  # index -1: nothing (sky)
        obstacle_ids = [CLASS_ID[c] for c in OBSTACLE_CLASSES]
        self._is_obstacle = np.isin(self.geom_class[:-1], obstacle_ids) & (m.geom_contype > 0)
        self._robot_mass = float(m.body_subtreemass[self._chassis])
        # Per-class physics tables, indexed by the class grid's values.
        self._phys = [(p.friction, p.shear_slip, p.rolling_resistance, p.vegetation_resistance)
                      for p in (s.terrain[c] for c in GROUND_CLASSES)]
        self._deep = [s.terrain[c].deep for c in GROUND_CLASSES]
        belly = m.geom("chassis")
        self._clearance = s.vehicle.wheel_radius + float(belly.pos[2] - belly.size[2])
        self._belly_width = 2.0 * float(belly.size[1])
        self._belly_area = 4.0 * float(belly.size[0] * belly.size[1])
        self._grid_rows = self.scenario.classes.tolist()
        self._grid_n = len(self._grid_rows)
        heights = self.scenario.heights
        self._height_rows = None if heights is None else heights.tolist()
        self._truth_grid = self.scenario.traversability_grid(s.truth_map_resolution)
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.rendering:
            self._renderer = RenderWorker(m, "rgbd", s.camera.width, s.camera.height)
        trim_heap()  # the last world's model and GL context are freed: without this the sim keeps their pages

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ commands and stepping
    @property
    def time(self) -> float:
        return float(self.data.time)

    def apply_command(self, v: float, omega: float) -> tuple[float, float]:
        """Set the body command (clamped to the robot's limits); returns what is applied."""
        rob = self.settings.vehicle
        if not (math.isfinite(v) and math.isfinite(omega)):
            v, omega = 0.0, 0.0
        v = max(-rob.max_speed, min(rob.max_speed, float(v)))
        omega = max(-rob.max_yaw_rate, min(rob.max_yaw_rate, float(omega)))
        self._command = (v, omega)
        half_track = rob.turn_track_factor * rob.track / 2
        left = (v - omega * half_track) / rob.wheel_radius
        right = (v + omega * half_track) / rob.wheel_radius
        self._wheel_target = np.array([left, right, left, right])
        return self._command

    @property
    def command(self) -> tuple[float, float]:
        return self._command

    def step(self, duration: float) -> None:
        """Advance the physics by `duration` sim seconds (whole timesteps) and update the episode."""
        self._advance(duration, track=True)
        self._update_stuck()
        self.episode.trapped |= self.trapped()

    def _advance(self, duration: float, track: bool = False) -> None:
        m, d = self.model, self.data
        dt = m.opt.timestep
        alpha = 1.0 - math.exp(-dt / self.settings.traction_filter)
        max_dw = self.settings.vehicle.max_acceleration / self.settings.vehicle.wheel_radius * dt
        for _ in range(max(0, int(round(duration / dt)))):
            d.ctrl[:4] += np.clip(self._wheel_target - d.ctrl[:4], -max_dw, max_dw)
            self._apply_terrain_forces()
            mujoco.mj_step(m, d)
            if track:
                self._track_contacts()
                mu, nu = self._instant_traction()
                self._mu += alpha * (mu - self._mu)
                self._nu += alpha * (nu - self._nu)

    def _ground_class(self, x: float, y: float) -> int:
        """Class-grid value under (x, y): the scalar fast path of Scenario.terrain_index."""
        sc, n = self.scenario, self._grid_n
        col = min(n - 1, max(0, int((x - sc.origin) // sc.cell)))
        row = min(n - 1, max(0, int((y - sc.origin) // sc.cell)))
        return self._grid_rows[row][col]

    def _ground_height(self, x: float, y: float) -> float:
        """Ground height under (x, y): the scalar fast path of Scenario.height_at."""
        rows = self._height_rows
        if rows is None:
            return 0.0
        last = len(rows) - 1
        u = min(float(last), max(0.0, (x - self.scenario.origin) / RELIEF_STEP))
        v = min(float(last), max(0.0, (y - self.scenario.origin) / RELIEF_STEP))
        c, r = min(int(u), last - 1), min(int(v), last - 1)
        fu, fv = u - c, v - r
        low, high = rows[r], rows[r + 1]
        return ((low[c] * (1 - fu) + low[c + 1] * fu) * (1 - fv)
                + (high[c] * (1 - fu) + high[c + 1] * fu) * fv)

    def _apply_terrain_forces(self) -> None:
        # Plain floats over four wheels: numpy's per-call overhead would dominate at this size.
        d = self.data
        R = d.xmat[self._chassis].tolist()
        qv = d.qvel[0:6].tolist()
        wx = R[0] * qv[3] + R[1] * qv[4] + R[2] * qv[5]
        wy = R[3] * qv[3] + R[4] * qv[4] + R[5] * qv[5]
        wz = R[6] * qv[3] + R[7] * qv[4] + R[8] * qv[5]
        hx, hy = R[0], R[3]
        norm = math.hypot(hx, hy) or 1e-9
        hx, hy = hx / norm, hy / norm
        cx, cy, cz = d.xpos[self._chassis].tolist()
        wheel_pos = d.xpos[self._wheel_bodies].tolist()
        spins = d.qvel[self._wheel_qvel].tolist()
        rob = self.settings.vehicle
        radius, dt = rob.wheel_radius, self.model.opt.timestep
        weight = self._robot_mass * abs(float(self.model.opt.gravity[2]))
        load = (weight - self._belly_load) / 4.0
        share = load / (weight / 4.0) if weight > 0 else 1.0
        friction = [0.0] * 4
        forces = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
        sinkage = self._sinkage
        for i, ((px, py, pz), spin) in enumerate(zip(wheel_pos, spins)):
            ax, ay, az = px - cx, py - cy, pz - cz
            vx = qv[0] + wy * az - wz * ay
            vy = qv[1] + wz * ax - wx * az
            surface = spin * radius
            slip_long = vx * hx + vy * hy - surface
            slip_lat = -vx * hy + vy * hx
            speed = math.hypot(vx, vy)
            slip = math.hypot(slip_long, slip_lat) / max(abs(surface), speed, SLIP_SPEED_FLOOR)
            cls = self._ground_class(px, py)
            phys = self._phys[cls]
            mobilized = MIN_MOBILIZATION + (1.0 - MIN_MOBILIZATION) * (1.0 - math.exp(-slip / phys[1]))
            friction[i] = phys[0] * mobilized * share
            if pz - self._ground_height(px, py) < radius + 0.02:  # in contact with the ground
                resistance = load * phys[2]
                deep = self._deep[cls]
                if deep is not None or sinkage[i] > 0.0:  # firm ground with no rut: nothing to integrate
                    sinkage[i], rut = self._sink(deep, sinkage[i], load, min(slip, 1.0), abs(surface), speed, dt)
                    resistance += rut
                scale = -resistance / (speed + ROLLING_SMOOTHING)
                forces[i] = [vx * scale, vy * scale]
        self.model.geom_friction[self._wheel_geoms, 0] = friction
        d.xfrc_applied[self._wheel_bodies, 0:2] = forces
        chassis_class = self._ground_class(cx, cy)
        drag = weight * self._phys[chassis_class][3] + self._belly(chassis_class, sum(sinkage) / 4.0, weight)
        if drag > 0:
            scale = -drag / (math.hypot(qv[0], qv[1]) + ROLLING_SMOOTHING)
            d.xfrc_applied[self._chassis, 0:2] = (qv[0] * scale, qv[1] * scale)
        else:
            d.xfrc_applied[self._chassis, 0:2] = 0.0

    def _sink(self, deep, z: float, load: float, slip: float, rim_speed: float, speed: float,
              dt: float) -> tuple[float, float]:
        """One wheel's next sinkage and its rut's compaction resistance (N): item 3 of the docstring."""
        rob = self.settings.vehicle
        diameter = 2.0 * rob.wheel_radius
        z_eq, bk = 0.0, 0.0
        if deep is not None:
            n_s = deep.n + deep.slip_exponent * slip
            bk = deep.k_c + rob.wheel_width * deep.k_phi
            z_eq = min(diameter, (3.0 * load / ((3.0 - n_s) * bk * math.sqrt(diameter))) ** (2.0 / (2.0 * n_s + 1.0)))
        chord = math.sqrt(diameter * max(z, z_eq, MIN_CHORD_SINKAGE))
        rate = rim_speed if z_eq > z else speed
        z += (z_eq - z) * min(1.0, rate * dt / chord)
        return z, 0.0 if deep is None else bk * z ** (deep.n + 1.0) / (deep.n + 1.0)

    def _belly(self, chassis_class: int, mean_sinkage: float, weight: float) -> float:
        """The drag (N) of a belly sunk into a deep layer; sets the share of the weight it carries."""
        deep, sunk = self._deep[chassis_class], mean_sinkage - self._clearance
        if deep is None or sunk <= 0.0:
            self._belly_load = 0.0
            return 0.0
        k = deep.k_c / self._belly_width + deep.k_phi
        self._belly_load = min(weight, self._belly_area * k * sunk ** deep.n)
        return self._phys[chassis_class][0] * self._belly_load + self._belly_width * k * sunk ** (deep.n + 1.0) / (deep.n + 1.0)

    def _track_contacts(self) -> None:
        d = self.data
        touching = False
        if d.ncon:
            geoms = d.contact.geom[: d.ncon]
            touching = bool(self._is_obstacle[geoms].any())
        ep = self.episode
        if touching and not ep.in_collision:
            ep.collisions += 1
        ep.in_collision = touching

    def _update_stuck(self) -> None:
        ep = self.episode
        x, y = float(self.data.qpos[0]), float(self.data.qpos[1])
        moving_asked = abs(self._command[0]) > MIN_COMMAND or abs(self._command[1]) > MIN_COMMAND
        if not moving_asked or math.hypot(x - ep.progress_xy[0], y - ep.progress_xy[1]) > self.settings.stuck_distance:
            ep.progress_xy, ep.progress_time = (x, y), self.time
        ep.stuck = self.time - ep.progress_time > self.settings.stuck_time

    # ------------------------------------------------------------------ truth
    def _rotation(self) -> np.ndarray:
        return self.data.xmat[self._chassis].reshape(3, 3)

    def body_velocity(self) -> tuple[float, float]:
        """(forward speed m/s, yaw rate rad/s) of the chassis."""
        R = self._rotation()
        v = float(R[:, 0] @ self.data.qvel[0:3])
        omega = float((R @ self.data.qvel[3:6])[2])
        return v, omega

    def _instant_traction(self) -> tuple[float, float]:
        v, omega = self.body_velocity()
        vc, wc = self._command
        mu = 1.0 if abs(vc) < MIN_COMMAND else min(1.0, max(0.0, v / vc))
        nu = 1.0 if abs(wc) < MIN_COMMAND else min(1.0, max(0.0, omega / wc))
        return mu, nu

    def traction(self) -> tuple[float, float]:
        """(mu, nu): actual over commanded forward speed and yaw rate, low-passed (traction_filter)."""
        return float(self._mu), float(self._nu)

    def pose(self) -> Pose3:
        """The base frame's pose: on the ground under the robot's centre (chassis origin is at axle height)."""
        d = self.data
        R = self._rotation()
        roll, pitch, yaw = rotation_to_rpy(R)
        base = d.xpos[self._chassis] - R[:, 2] * self.settings.vehicle.wheel_radius
        return Pose3(x=float(base[0]), y=float(base[1]), z=float(base[2]), roll=roll, pitch=pitch, yaw=yaw)

    def T_world_base(self) -> np.ndarray:
        p = self.pose()
        return pose_to_matrix(p.x, p.y, p.yaw, z=p.z, roll=p.roll, pitch=p.pitch)

    def sinkage(self) -> float:
        """Mean sinkage of the four wheels (m): 0 except in a deep layer (docstring, item 3)."""
        return sum(self._sinkage) / 4.0

    def trapped(self) -> bool:
        """High-centred: the belly bears on the ground and carries half the weight or more."""
        return self._belly_load >= TRAPPED_BELLY_SHARE * self._robot_mass * abs(float(self.model.opt.gravity[2]))

    def terrain_under(self) -> str:
        p = self.pose()
        return self.scenario.terrain_at(p.x, p.y)

    def truth_map(self) -> TraversabilityMap:
        res = self.settings.truth_map_resolution
        origin = self.scenario.origin + res / 2.0
        return TraversabilityMap(kind="bev", mu=self._truth_grid, origin_x=origin, origin_y=origin, resolution=res,
                                 max_range=self.scenario.size, model_id="truth", pose=self.pose())

    # ------------------------------------------------------------------ sensors
    def imu(self) -> Imu:
        s, d = self.settings, self.data
        gyro = d.sensordata[self._gyro_adr:self._gyro_adr + 3] + self._gyro_bias + self.rng.normal(0, s.gyro_noise, 3)
        accel = d.sensordata[self._accel_adr:self._accel_adr + 3] + self._accel_bias + self.rng.normal(0, s.accel_noise, 3)
        p = self.pose()
        return Imu(angular_velocity=np.asarray(gyro, np.float64), linear_acceleration=np.asarray(accel, np.float64),
                   roll=p.roll + self.rng.normal(0, s.attitude_noise), pitch=p.pitch + self.rng.normal(0, s.attitude_noise),
                   compass_yaw=float(wrap_angle(p.yaw + s.compass_offset + self.rng.normal(0, s.compass_noise))))

    def gnss(self) -> Optional[GnssFix]:
        """A fix, or None during a dropout (dropouts start at gnss_dropout_rate per second)."""
        s = self.settings
        elapsed = max(0.0, self.time - self._gnss_last)
        self._gnss_last = self.time
        if self.time < self._gnss_dropout_until:
            return None
        if s.gnss_dropout_rate > 0 and self.rng.random() < 1.0 - math.exp(-s.gnss_dropout_rate * elapsed):
            self._gnss_dropout_until = self.time + s.gnss_dropout_duration
            return None
        p = self.pose()
        position = np.array([p.x, p.y, p.z]) + self.rng.normal(0, s.gnss_sigma, 3)
        return GnssFix(position=position, covariance=np.eye(3) * max(s.gnss_sigma, 1e-3) ** 2, fix_quality=4)

    def wheels(self) -> WheelSpeeds:
        d = self.data
        measured = d.qvel[self._wheel_qvel] + self.rng.normal(0, self.settings.wheel_speed_noise, 4)
        return WheelSpeeds(commanded=self._wheel_target.copy(), measured=np.asarray(measured, np.float64),
                           wheel_radius=self.settings.vehicle.wheel_radius)

    def camera_info(self) -> CameraInfo:
        c = self.camera
        return CameraInfo(fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy, width=c.width, height=c.height)

    def _require_renderer(self) -> RenderWorker:
        if self._renderer is None:
            raise RuntimeError("this SimWorld was made with render=False")
        return self._renderer

    def render_rgb_depth(self) -> tuple[np.ndarray, np.ndarray]:
        """(RGB uint8 [H, W, 3], noiseless metric depth float32 [H, W] along the optical axis)."""
        return self._require_renderer().submit(OffscreenCamera.rgb_depth, self.data.qpos).result()

    def request_rgbd(self) -> "Future[RgbdFrame]":
        """Start rendering the camera at the current state; the frame comes on the returned future.

        Physics may go on stepping meanwhile (the node publishes the frame when it is ready, with
        the capture time as its stamp). The depth noise is drawn here, so results stay seeded.
        """
        cam = self.settings.camera
        noise = self.rng.standard_normal((cam.height, cam.width), dtype=np.float32)
        info, T_base_camera = self.camera_info(), self.T_base_camera.copy()

        def render(camera: OffscreenCamera, data: mujoco.MjData) -> RgbdFrame:
            rgb, depth = camera.rgb_depth(data)
            depth = depth + noise * (cam.depth_noise * depth * depth)
            valid = (depth >= cam.min_depth) & (depth <= cam.max_depth)
            depth_mm = np.where(valid, np.round(depth * 1000.0), 0).astype(np.uint16)
            return RgbdFrame(rgb=rgb, depth=depth_mm, depth_scale=0.001, camera=info, T_base_camera=T_base_camera)

        return self._require_renderer().submit(render, self.data.qpos)

    def rgbd(self) -> RgbdFrame:
        """The camera frame at the current state (blocks until rendered)."""
        return self.request_rgbd().result()

    def render_classes(self) -> np.ndarray:
        """Per-pixel class of the camera image: uint8 [H, W] of terrain.CLASS_NAMES ids, NO_CLASS for sky."""
        return self.geom_class[self._require_renderer().submit(OffscreenCamera.geom_ids, self.data.qpos).result()]
