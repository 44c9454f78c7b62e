"""Every tunable of the simulated robot, its world, its sensors and the sim service."""
from __future__ import annotations

from typing import Any, Optional

from pydantic import BaseModel, Field, field_validator, model_validator

from common.config import ServiceSettings
from services.sim.ros2_robot import SimRos2Settings
from services.sim.terrain import RELIEF_MAX_SLOPE_DEG


class DeepLayer(BaseModel):
    """A deformable layer deeper than the robot's ground clearance: Bekker pressure-sinkage
    p = (k_c / b + k_phi) z^n, with the exponent growing with slip as n + slip_exponent * s
    (Ding et al. 2011). SI units: k_c in N/m^(n+1), k_phi in N/m^(n+2)."""

    n: float = Field(gt=0, lt=3)
    k_c: float = Field(ge=0)
    k_phi: float = Field(ge=0)
    slip_exponent: float = Field(0.0, ge=0)

    @model_validator(mode="after")
    def _bounded_exponent(self) -> "DeepLayer":
        if self.n + self.slip_exponent >= 3.0:
            raise ValueError(f"n + slip_exponent must stay below 3 (Bekker's rigid-wheel sinkage), got {self.n + self.slip_exponent}")
        return self


class TerrainPhysics(BaseModel):
    """Wheel-ground interaction of one ground class (the model is in services/sim/world.py).

    friction: Coulomb coefficient once the soil's shear strength is fully mobilized;
    shear_slip: slip at which 63 % of it is mobilized (Janosi-Hanamoto, K / L); firm ground ~0.02;
    rolling_resistance: compaction/sinkage resistance per unit wheel load (dimensionless): a layer
        over firm ground, whose sinkage the firm base bounds, lumped into one steady coefficient;
    vegetation_resistance: drag of stems on the chassis per unit robot weight (dimensionless);
    deep: a layer with no firm base within reach, whose sinkage is a state of each wheel (world.py).
    """

    friction: float = Field(gt=0)
    shear_slip: float = Field(0.02, gt=0)
    rolling_resistance: float = Field(0.0, ge=0)
    vegetation_resistance: float = Field(0.0, ge=0)
    deep: Optional[DeepLayer] = None


def default_terrain() -> dict[str, TerrainPhysics]:
    return {
        "grass": TerrainPhysics(friction=0.9, shear_slip=0.02, rolling_resistance=0.04),
        "dirt": TerrainPhysics(friction=0.8, shear_slip=0.03, rolling_resistance=0.06),
        "snow": TerrainPhysics(friction=0.35, shear_slip=0.38, rolling_resistance=0.31),
        "mud": TerrainPhysics(friction=0.3, shear_slip=0.38, rolling_resistance=0.27),
        "sand": TerrainPhysics(friction=0.55, shear_slip=0.3, rolling_resistance=0.4),
        "tallgrass": TerrainPhysics(friction=0.6, shear_slip=0.2, rolling_resistance=0.05, vegetation_resistance=0.3),
        # Fresh deep snow: Bekker's parameters for snow (US) in Wong, Theory of Ground Vehicles, 4th ed.,
        # table 2.3 (n 1.6, k_c 4.37 kN/m^2.6, k_phi 196.72 kN/m^3.6); the surface shears as "snow".
        # Ding et al. (2011) give the slip exponent's form and fit it for lunar soil simulant; no value
        # measured on snow was found, so 0.5 is this model's assumption. Bekker's static sinkage for
        # this robot's wheels (~0.13 m) is already past its 0.06 m clearance: no slip is needed to trap it.
        "deepsnow": TerrainPhysics(friction=0.35, shear_slip=0.38,
                                   deep=DeepLayer(n=1.6, k_c=4370.0, k_phi=196720.0, slip_exponent=0.5)),
        # A dry crust a few millimetres thick over saturated mud: the wheels break through it at once and
        # work in the mud beneath, so its traction is mud's. Only its look differs (services/sim/model.py).
        "crustedmud": TerrainPhysics(friction=0.3, shear_slip=0.38, rolling_resistance=0.27),
    }


class RobotSettings(BaseModel):
    """A TerraSentia-class four-wheel skid-steer robot."""

    length: float = Field(0.54, gt=0)  # overall width is track + wheel_width (0.32 m)
    mass: float = Field(15.0, gt=0)  # total, wheels included
    wheel_mass: float = Field(0.6, gt=0)
    wheel_radius: float = Field(0.08, gt=0)
    wheel_width: float = Field(0.05, gt=0)
    wheelbase: float = Field(0.26, gt=0)  # front to rear axle
    track: float = Field(0.27, gt=0)  # left to right wheel centres
    wheel_torque_limit: float = Field(5.0, gt=0)  # N m per wheel
    wheel_velocity_gain: float = Field(10.0, gt=0)  # N m per rad/s (velocity actuator kv)
    # Skid-steer wheel speeds use an effective track wider than the geometric one, as skid-steer
    # kinematics do (the instantaneous centres of rotation lie outside the wheels).
    turn_track_factor: float = Field(2.0, ge=1)
    max_acceleration: float = Field(2.0, gt=0)  # m/s^2 at the wheel rims: the motor drivers' ramp
    max_speed: float = Field(1.5, gt=0)  # commands are clamped to these
    max_yaw_rate: float = Field(2.5, gt=0)


class CameraSettings(BaseModel):
    """An Intel RealSense D435-like RGB-D camera, mounted as on TerraSentia."""

    width: int = Field(424, gt=0)
    height: int = Field(240, gt=0)
    hfov_deg: float = Field(69.0, gt=0, lt=180)
    min_depth: float = Field(0.3, gt=0)
    max_depth: float = Field(5.0, gt=0)
    depth_noise: float = Field(0.002, ge=0)  # sigma = depth_noise * z^2 (m), as a stereo camera
    forward: float = 0.17
    up: float = 0.37
    pitch_down: float = 0.4  # rad: the ground from ~0.55 m to beyond 5 m fills the image below the horizon


class SimSettings(ServiceSettings):
    # world
    scenario: str = "mixed"
    seed: int = 0
    world_size: float = Field(40.0, ge=10)
    terrain_cell: float = Field(1.0, gt=0)
    max_slope_deg: float = Field(RELIEF_MAX_SLOPE_DEG, ge=0, le=30)  # relief of generated worlds; 0: flat
    terrain: dict[str, TerrainPhysics] = Field(default_factory=default_terrain)
    vehicle: RobotSettings = Field(default_factory=RobotSettings)
    camera: CameraSettings = Field(default_factory=CameraSettings)
    timestep: float = Field(0.005, gt=0, le=0.01)

    # pacing: sim seconds per wall second (1 = real time); fast = as fast as the machine allows
    ros2: SimRos2Settings = Field(default_factory=SimRos2Settings)  # play a ROS 2 robot (the sim-ros2 profile)
    realtime_factor: float = Field(1.0, gt=0)
    fast: bool = False
    render: bool = True  # False: no camera frames (physics-only runs)
    # sensor and publication rates, sim time
    clock_hz: float = Field(100.0, gt=0)
    imu_hz: float = Field(100.0, gt=0)
    gnss_hz: float = Field(10.0, gt=0)
    rgbd_hz: float = Field(15.0, gt=0)
    wheels_hz: float = Field(50.0, gt=0)
    truth_hz: float = Field(50.0, gt=0)
    truth_map_period: float = Field(10.0, gt=0)
    truth_map_resolution: float = Field(0.1, gt=0)
    # sensor noise (seeded from `seed`)
    gnss_sigma: float = Field(0.02, ge=0)
    gnss_dropout_rate: float = Field(0.0, ge=0)  # dropouts started per second
    gnss_dropout_duration: float = Field(2.0, ge=0)
    gyro_noise: float = Field(0.005, ge=0)  # rad/s per sample
    gyro_bias_sigma: float = Field(0.002, ge=0)  # rad/s, drawn once per episode
    accel_noise: float = Field(0.05, ge=0)  # m/s^2
    accel_bias_sigma: float = Field(0.05, ge=0)
    attitude_noise: float = Field(0.005, ge=0)  # rad, roll and pitch
    compass_offset: float = 0.2  # rad, constant: compass yaw = true yaw + offset (+ noise)
    compass_noise: float = Field(0.01, ge=0)
    wheel_speed_noise: float = Field(0.05, ge=0)  # rad/s
    # commands and episodes
    cmd_timeout: float = Field(0.5, gt=0)  # sim seconds without cmd_vel -> stop
    traction_filter: float = Field(0.3, gt=0)  # s, low-pass time constant of truth/traction
    stuck_time: float = Field(10.0, gt=0)
    stuck_distance: float = Field(0.3, gt=0)
    settle_time: float = Field(0.3, ge=0)  # physics run after a reset before time starts
    # memory: free heap pages given back every this many wall seconds (common/memory.py says why)
    trim_heap_period_s: float = Field(60.0, gt=0)

    @field_validator("terrain", mode="before")
    @classmethod
    def _complete_terrain(cls, value: Any) -> Any:
        """Overrides may name some classes and some fields (terrain.snow.friction=0.2): merge into the defaults."""
        if not isinstance(value, dict):
            return value
        merged = {name: phys.model_dump() for name, phys in default_terrain().items()}
        for name, phys in value.items():
            if name not in merged:
                raise ValueError(f"unknown ground class {name!r}; one of {sorted(merged)}")
            merged[name].update(phys.model_dump() if isinstance(phys, TerrainPhysics) else dict(phys))
        return merged
